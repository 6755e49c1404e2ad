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
    # desc2 padded with 16 zero rows: a power-of-two row stride of the (N1, N2) block
    # (1024 features = 4 KiB rows) makes the GEMM and the column argmax 2-7x slower
    # (cache-set aliasing); the pad columns are sliced off before any test.
    b = np.zeros((n2 + 16, desc2.shape[1]), np.float32)
    b[:n2] = desc2
    a /= np.maximum(np.linalg.norm(a, axis=1, keepdims=True), 1e-12)
    b /= np.maximum(np.linalg.norm(b, axis=1, keepdims=True), 1e-12)
    sim = (a @ b.T)[:, :n2]  # (N1, N2) cosine similarity (a view with a padded stride)
    rows = np.arange(n1)
    # cross check by value: row i is the best of its best column when it attains that column's
    # maximum (a max along axis 0 is ~8x cheaper than an argmax there: 0.15 vs 1.3 ms at 1024²)
    col_best = sim.max(axis=0) if cross_check else None  # (N2,)
    best = np.argmax(sim, axis=1)  # (N1,)
    s_best = sim[rows, best]
    if n2 >= 2:
        # second best: mask the best in place (argmax + max on rows is ~5x cheaper than
        # argpartition on a 1024x1024 block, and sim is not needed afterwards)
        sim[rows, best] = -np.inf
        s_second = sim.max(axis=1)
        ang_second = np.arccos(np.clip(s_second, -1.0, 1.0))
    else:
        ang_second = np.full(n1, np.pi)
    ang_best = np.arccos(np.clip(s_best, -1.0, 1.0))
    ok = (ang_best <= max_distance_rad) & (ang_best < max_ratio * ang_second)
    if col_best is not None:
        ok &= s_best >= col_best[best]
        # ties: argmax's rule, the first row of a column only
        i = np.flatnonzero(ok)
        _, first = np.unique(best[i], return_index=True)
        ok[:] = False
        ok[i[first]] = True
    return np.stack([rows[ok], best[ok]], axis=1).astype(np.uint32)
