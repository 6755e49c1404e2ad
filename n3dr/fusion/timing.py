"""Temporal calibration of the camera stamps against the positioning system (pure math).

An image is stamped on the host (header arrival minus ``camera.capture_latency_s``); if that
stamp is late by ``δ`` seconds, the UAV position recorded with it is where the UAV was ``δ``
after the exposure: ``p_recorded ≈ p(t_exposure) + v δ``. SfM's aligned camera centre is where the
camera really was, so the alignment residual of a moving image is ``r = c_sfm − p_recorded ≈ −v δ``,
and the least-squares lag over the registered images of one UAV is

    δ = −Σ v_i·r_i / Σ |v_i|²

with ``v_i`` the UAV's velocity at image ``i``, taken from the recorded positions themselves
(central differences over neighbouring images). A hovering fleet carries no information about
``δ`` (Σ |v|² ≈ 0): then no estimate is given.
"""

from __future__ import annotations

import numpy as np

MIN_SPEED_MPS = 0.03
"""Images slower than this say nothing about the lag (hover wobble, noise)."""


def velocities_mps(times_s: np.ndarray, positions_m: np.ndarray, *, max_gap_s: float = 1.0) -> np.ndarray:
    """Velocity at each sample of one track by central differences. ``times_s`` (N,) ascending,
    ``positions_m`` (N, 3) → (N, 3); NaN rows where a neighbour is missing or further than ``max_gap_s``."""
    t = np.asarray(times_s, float)
    p = np.asarray(positions_m, float)
    v = np.full(p.shape, np.nan)
    for i in range(len(t)):
        a, b = max(i - 1, 0), min(i + 1, len(t) - 1)
        if b == a:
            continue
        dt = t[b] - t[a]
        if dt <= 0.0 or t[i] - t[a] > max_gap_s or t[b] - t[i] > max_gap_s:
            continue
        v[i] = (p[b] - p[a]) / dt
    return v


def stamp_lag_s(residuals_m: np.ndarray, velocities: np.ndarray, *, min_speed_mps: float = MIN_SPEED_MPS,
                min_images: int = 5) -> float | None:
    """Least-squares stamp lag ``δ`` (s; positive: the stamps are late) from the aligned residuals
    ``c_sfm − p_recorded`` (N, 3) and the velocities (N, 3) of the same images; None when fewer than
    ``min_images`` images moved faster than ``min_speed_mps``."""
    r = np.asarray(residuals_m, float)
    v = np.asarray(velocities, float)
    ok = np.all(np.isfinite(v), axis=1) & np.all(np.isfinite(r), axis=1)
    ok &= np.linalg.norm(np.where(np.isfinite(v), v, 0.0), axis=1) >= min_speed_mps
    if ok.sum() < min_images:
        return None
    vv = float(np.sum(v[ok] * v[ok]))
    return float(-np.sum(v[ok] * r[ok]) / vv)
