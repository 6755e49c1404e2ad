"""Descriptor matching: a pure-numpy mutual-nearest-neighbour SIFT matcher.

Why not pycolmap's CPU ``FeatureMatcher``: at 1024 SIFT features per image it takes
90-160 ms per pair on this 2-core machine, whereas one float32 GEMM of the normalised
descriptors plus the same tests (angular distance, Lowe ratio, cross check; COLMAP's
defaults) takes ~5-10 ms. Geometric verification stays with pycolmap.
"""

from __future__ import annotations

import numpy as np


def match_descriptors(
    desc1: np.ndarray,
    desc2: np.ndarray,
    *,
    max_ratio: float = 0.8,
    max_distance_rad: float = 0.7,
    cross_check: bool = True,
) -> np.ndarray:
    """Match SIFT descriptors by angle between L2-normalised vectors.

    Args:
        desc1: (N1, D) descriptors (uint8 or float).
        desc2: (N2, D) descriptors.
        max_ratio: Lowe ratio on the angles of the best and second-best neighbour.
        max_distance_rad: largest accepted angle of the best neighbour.
        cross_check: keep only mutual nearest neighbours.

    Returns:
        (M, 2) uint32 array of (index in desc1, index in desc2), sorted by the first column.
    """
    if desc1.ndim != 2 or desc2.ndim != 2 or desc1.shape[1] != desc2.shape[1]:
        raise ValueError(f"match_descriptors: shapes {desc1.shape} and {desc2.shape} do not match")
    n1, n2 = len(desc1), len(desc2)
    if n1 == 0 or n2 == 0:
        return np.zeros((0, 2), np.uint32)
    a = desc1.astype(np.float32)
    b = desc2.astype(np.float32)
    a /= np.maximum(np.linalg.norm(a, axis=1, keepdims=True), 1e-12)
    b /= np.maximum(np.linalg.norm(b, axis=1, keepdims=True), 1e-12)
    sim = a @ b.T  # (N1, N2) cosine similarity
    rows = np.arange(n1)
    if n2 >= 2:
        top2 = np.argpartition(-sim, 1, axis=1)[:, :2]
        s2 = np.take_along_axis(sim, top2, axis=1)
        swap = s2[:, 1] > s2[:, 0]
        best = np.where(swap, top2[:, 1], top2[:, 0])
        s_best = np.where(swap, s2[:, 1], s2[:, 0])
        s_second = np.where(swap, s2[:, 0], s2[:, 1])
        ang_second = np.arccos(np.clip(s_second, -1.0, 1.0))
    else:
        best = np.zeros(n1, dtype=np.int64)
        s_best = sim[:, 0]
        ang_second = np.full(n1, np.pi)
    ang_best = np.arccos(np.clip(s_best, -1.0, 1.0))
    ok = (ang_best <= max_distance_rad) & (ang_best < max_ratio * ang_second)
    if cross_check:
        back = np.argmax(sim, axis=0)  # (N2,)
        ok &= back[best] == rows
    return np.stack([rows[ok], best[ok]], axis=1).astype(np.uint32)
