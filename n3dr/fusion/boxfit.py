"""Re-centre the mission's object box on the fused cloud: the positioning bias moves the whole world frame.

The operator measures the object's box in the lab's frame, but the fused frame is the SfM model
aligned to the UAVs' *estimated* positions: with Loco UWB those carry a slowly drifting bias of
several centimetres (the mean of two UAVs' biases: 5–9 cm in docs/fusion.md), and the object's
reconstruction sits shifted by it. Cropping the NeRF's samples and exported cloud to the measured
box then cuts away the side of the object that sticks out (an experiment cell's NeRF cloud lost a
long side of the printed block: completeness 0.41 at 1 cm). :func:`fit_box_offset` finds the
translation that puts the box's surface on the fused sparse cloud's points; the box's size stays
the operator's. Pure numpy.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["BoxFit", "box_surface_distance", "fit_box_offset"]


@dataclass(frozen=True)
class BoxFit:
    offset_m: np.ndarray
    """(3,) translation of the box centre (zero when the fit was not trusted)."""
    points_on_surface: int
    """Sparse points within the band of the moved box's surface."""
    points_on_surface_before: int
    """The same count for the box where the mission put it."""
    applied: bool
    reason: str


def box_surface_distance(points_m: np.ndarray, center_m: np.ndarray, half_m: np.ndarray) -> np.ndarray:
    """Signed distance (N,) of ``points_m`` (N, 3) to the surface of the axis-aligned box
    (``center_m`` (3,), half extents ``half_m`` (3,)): positive outside, negative inside."""
    q = np.abs(np.asarray(points_m, float) - center_m) - half_m
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=-1)
    inside = np.minimum(q.max(axis=-1), 0.0)
    return outside + inside


def _count(p: np.ndarray, center: np.ndarray, half: np.ndarray, band_m: float) -> int:
    """Points within ``band_m`` of the box's surface."""
    return int(np.count_nonzero(np.abs(box_surface_distance(p, center, half)) <= band_m))


def _score(p: np.ndarray, center: np.ndarray, half: np.ndarray, offsets: np.ndarray, band_m: float) -> np.ndarray:
    """Σ max(0, 1 − (d / band)²) over the points' surface distances d, for the box moved by each of
    ``offsets`` (K, 3) → (K,): a count of the points in the band that peaks where they are centred
    on the surface (a plain count is flat while every point stays inside the band)."""
    out = np.empty(len(offsets))
    for k, t in enumerate(offsets):
        d = box_surface_distance(p, center + t, half) / band_m
        out[k] = float(np.sum(np.maximum(0.0, 1.0 - d * d)))
    return out


def _grid(step: float, reach: float) -> np.ndarray:
    a = np.arange(-reach, reach + 1e-9, step)
    return np.stack(np.meshgrid(a, a, a, indexing="ij"), axis=-1).reshape(-1, 3)


def fit_box_offset(points_m: np.ndarray, center_m: np.ndarray, half_m: np.ndarray, *, search_m: float = 0.15,
                   band_m: float = 0.01, min_points: int = 50, min_gain: float = 1.2, max_points: int = 6000,
                   seed: int = 0) -> BoxFit:
    """The translation (within ±``search_m`` per axis) that puts most of ``points_m`` (N, 3) on the
    surface of the box (``center_m`` (3,), ``half_m`` (3,)): the maximum of :func:`_score`, a
    kernel count of the points within ``band_m`` of it.

    Coarse-to-fine grid search (2 cm, then 0.5 cm, then 1 mm steps) on at most ``max_points``
    points of the search region (a seeded subsample). The offset is applied only when at least
    ``min_points`` points lie on the moved surface and ``min_gain`` times as many as on the box
    where it was; otherwise the box stays (``applied`` False, ``reason`` says why).
    """
    c = np.asarray(center_m, float)
    h = np.asarray(half_m, float)
    p = np.asarray(points_m, float)
    p = p[np.isfinite(p).all(axis=1)] if p.size else np.zeros((0, 3))
    zero = np.zeros(3)
    if len(p):
        p = p[np.all(np.abs(p - c) <= h + search_m + band_m, axis=1)]
    if len(p) > max_points:
        p = p[np.sort(np.random.default_rng(seed).choice(len(p), max_points, replace=False))]
    before = _count(p, c, h, band_m) if len(p) else 0
    if len(p) < min_points:
        return BoxFit(zero, before, before, False, f"only {len(p)} sparse points near the box")
    best = zero
    for step, reach in ((0.02, search_m), (0.005, 0.02), (0.001, 0.005)):
        cand = np.clip(best + _grid(step, reach), -search_m, search_m)
        s = _score(p, c, h, cand, band_m)
        best = cand[int(np.argmax(s))]
    after = _count(p, c + best, h, band_m)
    if after < min_points:
        return BoxFit(zero, after, before, False, f"only {after} sparse points on the best box's surface")
    if after < min_gain * max(before, 1):
        return BoxFit(zero, after, before, False, f"moving the box gains too little ({after} vs {before} points on its surface)")
    return BoxFit(best, after, before, True, "re-centred on the sparse cloud")
