"""Synthetic object clouds for tests and the planning benchmark (clearly synthetic; seeded).

An upright cylinder with a domed top stands on the floor at the orbit centre. Points are
sampled uniformly on its side and cap with exact outward normals; sectors can be removed, and
floor clutter and floaters added, to imitate a partial sparse SfM cloud.
"""

from __future__ import annotations

import numpy as np


def object_surface(
    n_points: int,
    *,
    center_m: tuple[float, float, float] = (0.0, 0.0, 0.0),
    radius_m: float = 0.15,
    height_m: float = 0.4,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """Points (N, 3) and outward unit normals (N, 3) on a cylinder side (80 %) and a flat top (20 %)."""
    rng = np.random.default_rng(seed)
    n_side = int(round(0.8 * n_points))
    n_top = n_points - n_side
    a = rng.uniform(0.0, 2.0 * np.pi, n_side)
    z = rng.uniform(0.0, height_m, n_side)
    side = np.stack([radius_m * np.cos(a), radius_m * np.sin(a), z], axis=1)
    side_n = np.stack([np.cos(a), np.sin(a), np.zeros(n_side)], axis=1)
    r = radius_m * np.sqrt(rng.uniform(0.0, 1.0, n_top))
    b = rng.uniform(0.0, 2.0 * np.pi, n_top)
    top = np.stack([r * np.cos(b), r * np.sin(b), np.full(n_top, height_m)], axis=1)
    top_n = np.tile([0.0, 0.0, 1.0], (n_top, 1))
    p = np.concatenate([side, top]) + np.asarray(center_m, dtype=float)
    return p, np.concatenate([side_n, top_n])


def remove_sector(points_m: np.ndarray, normals: np.ndarray, center_m, a_from_rad: float, a_to_rad: float) -> tuple[np.ndarray, np.ndarray]:
    """Drop the points whose azimuth about ``center_m`` lies in [a_from, a_to) (mod 2π)."""
    d = np.asarray(points_m)[:, :2] - np.asarray(center_m, dtype=float)[:2]
    az = np.mod(np.arctan2(d[:, 1], d[:, 0]) - a_from_rad, 2.0 * np.pi)
    keep = az >= np.mod(a_to_rad - a_from_rad, 2.0 * np.pi)
    return points_m[keep], normals[keep]


def clutter(n_floor: int, n_floaters: int, *, seed: int = 1, floor_ring_m: tuple[float, float] = (0.9, 1.8), float_ring_m: tuple[float, float] = (0.3, 0.55)) -> np.ndarray:
    """Far floor clutter (on z ≈ 0 between ``floor_ring_m`` radii) and sparse floaters near the object. (n, 3)."""
    rng = np.random.default_rng(seed)
    r = rng.uniform(*floor_ring_m, n_floor)
    a = rng.uniform(0, 2 * np.pi, n_floor)
    floor = np.stack([r * np.cos(a), r * np.sin(a), rng.normal(0.0, 0.005, n_floor)], axis=1)
    r2 = rng.uniform(*float_ring_m, n_floaters)
    a2 = rng.uniform(0, 2 * np.pi, n_floaters)
    floaters = np.stack([r2 * np.cos(a2), r2 * np.sin(a2), rng.uniform(0.05, 0.6, n_floaters)], axis=1)
    return np.concatenate([floor, floaters])


def observed_points(points_m: np.ndarray, normals: np.ndarray, cameras_m: np.ndarray, *, max_incidence_deg: float = 70.0, min_views: int | np.ndarray = 2, min_spread_deg: float = 4.0) -> np.ndarray:
    """(N,) bool: surface points an SfM run would triangulate from cameras at ``cameras_m`` (M, 3).

    A camera sees a point when the point's normal is within ``max_incidence_deg`` of the ray
    (convex object: no other occlusion); a point is triangulated when ≥ ``min_views`` cameras
    see it and the azimuths of their rays span ≥ ``min_spread_deg``. ``min_views`` may be an
    (N,) array (texture-poor surface needs more views, see :func:`texture_min_views`). A crude, deterministic stand-in for
    sparse SfM used only by the synthetic benchmark.
    """
    cams = np.asarray(cameras_m, dtype=float).reshape(-1, 3)
    if len(cams) < np.min(min_views):
        return np.zeros(len(points_m), dtype=bool)
    rays = cams[None, :, :] - points_m[:, None, :]
    rays /= np.linalg.norm(rays, axis=2, keepdims=True)
    facing = np.einsum("nmk,nk->nm", rays, normals) > np.cos(np.deg2rad(max_incidence_deg))
    enough = facing.sum(axis=1) >= min_views
    # spread: azimuth range of the facing rays (the orbit is one ring, so azimuth is what varies)
    az = np.arctan2(rays[..., 1], rays[..., 0])  # (n, M)
    ref = np.where(facing, az, 0.0)[np.arange(len(az)), np.argmax(facing, axis=1)]  # one facing ray per point
    rel = (az - ref[:, None] + np.pi) % (2 * np.pi) - np.pi  # relative to it, in (-pi, pi]
    hi = np.where(facing, rel, -np.inf).max(axis=1)
    lo = np.where(facing, rel, np.inf).min(axis=1)
    spread = np.where(enough, hi - lo, 0.0)
    return enough & (spread >= np.deg2rad(min_spread_deg))


def texture_min_views(points_m: np.ndarray, center_m, poor_azimuth_rad: float, *, best: int = 3, worst: int = 9) -> np.ndarray:
    """(N,) views a point needs to be triangulated: ``best`` on the textured side, ``worst`` on the
    texture-poor side facing ``poor_azimuth_rad`` (a raised-cosine blend in between)."""
    d = np.asarray(points_m)[:, :2] - np.asarray(center_m, dtype=float)[:2]
    t = 0.5 * (1.0 + np.cos(np.arctan2(d[:, 1], d[:, 0]) - poor_azimuth_rad))
    return np.round(best + (worst - best) * t).astype(int)
