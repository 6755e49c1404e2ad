"""The gain policy's coverage (pure numpy): surface directions seen by well-triangulated points.

:func:`direction_coverage` bins the directions from C_obj to the points on a Fibonacci sphere and
counts, per bin, the points that are well triangulated (:func:`well_triangulated`; when camera
centres are given: ≥ ``gain_min_track`` facing cameras whose rays spread ≥
``gain_min_triangulation_deg``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from n3dr.planning.coverage import OrbitGeometry, PreparedCloud, visibility


def fibonacci_directions(n: int) -> np.ndarray:
    """(n, 3) near-uniform unit directions on the sphere (Fibonacci lattice), deterministic."""
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    phi = np.pi * (3.0 - np.sqrt(5.0)) * i
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def well_triangulated(points_m: np.ndarray, normals: np.ndarray, camera_centers_m: np.ndarray | None, *, max_incidence_deg: float, min_track: int, min_triangulation_deg: float, chunk: int = 4096) -> np.ndarray:
    """(N,) bool: the point is seen well enough to count for the gain policy.

    Without cameras every point counts. With camera centres (M, 3): the cameras that face the
    point (angle between its normal and the ray below ``max_incidence_deg``) must number at
    least ``min_track`` (track-length proxy), and the spread of their viewing rays — the largest
    angle between the ray farthest from the mean ray and any other — must reach
    ``min_triangulation_deg`` (triangulation-angle proxy).
    """
    p = np.asarray(points_m, dtype=float)
    if camera_centers_m is None:
        return np.ones(len(p), dtype=bool)
    cams = np.asarray(camera_centers_m, dtype=float).reshape(-1, 3)
    cams = cams[np.isfinite(cams).all(axis=1)]
    out = np.zeros(len(p), dtype=bool)
    if len(cams) < min_track or len(p) == 0:
        return out
    cos_max = np.cos(np.deg2rad(max_incidence_deg))
    cos_tri = np.cos(np.deg2rad(min_triangulation_deg))
    for s in range(0, len(p), chunk):
        pp, nn = p[s : s + chunk], np.asarray(normals, dtype=float)[s : s + chunk]
        rays = cams[None, :, :] - pp[:, None, :]  # (n, M, 3)
        rays /= np.linalg.norm(rays, axis=2, keepdims=True) + 1e-12
        facing = np.einsum("nmk,nk->nm", rays, nn) > cos_max  # (n, M)
        track = facing.sum(axis=1)
        w = facing[..., None] * rays
        mean = w.sum(axis=1)
        mean /= np.linalg.norm(mean, axis=1, keepdims=True) + 1e-12
        dev = np.where(facing, np.einsum("nmk,nk->nm", rays, mean), 2.0)
        far = np.argmin(dev, axis=1)  # the facing ray farthest from the mean
        r_far = rays[np.arange(len(pp)), far]  # (n, 3)
        c = np.where(facing, np.einsum("nmk,nk->nm", rays, r_far), 2.0)
        spread_ok = c.min(axis=1) <= cos_tri
        out[s : s + chunk] = (track >= min_track) & spread_ok
    return out


@dataclass(frozen=True)
class DirectionCoverage:
    """Per direction bin: how many good points it has and which regions observe it.

    Attributes:
        directions: (D, 3) bin directions. counts: (D,) good points per bin.
        observable: (R, D) bool, bin d is seen from region k (the visibility rule on the bin
            direction at C_obj). deficit: (D,) in [0, 1], 1 − min(count / need, 1).
        fraction: (R,) covered fraction of each region's observable bins (1 where none).
    """

    directions: np.ndarray
    counts: np.ndarray
    observable: np.ndarray
    deficit: np.ndarray
    fraction: np.ndarray


def direction_coverage(prepared: PreparedCloud, geom: OrbitGeometry, good: np.ndarray, *, n_bins: int, min_points_per_bin: int, max_incidence_deg: float) -> DirectionCoverage:
    """Coverage as the fraction of object-surface directions seen by enough good points.

    A surface direction is the unit vector from C_obj to a surface point (the object is taken
    as star-shaped about C_obj, so every direction has surface), binned on a Fibonacci sphere
    of ``n_bins`` directions. Bin d is observable from region k by the visibility rule applied
    to a point at C_obj with normal d, and only if it is not lower than the lowest direction
    of the object's points (below that the object meets the floor, nothing can be seen).
    """
    dirs = fibonacci_directions(n_bins)
    counts = np.zeros(n_bins, dtype=int)
    c = prepared.centroid_m
    observable = visibility(c + 1e-3 * dirs, dirs, c, geom, max_incidence_deg)
    if len(prepared.points_m):
        u = prepared.points_m - c
        u /= np.linalg.norm(u, axis=1, keepdims=True) + 1e-12
        b = np.argmax(u @ dirs.T, axis=1)
        counts = np.bincount(b[np.asarray(good, dtype=bool)], minlength=n_bins)
        half_bin = np.sqrt(4.0 / n_bins)  # ~ angular radius of a bin (rad)
        lowest = float(np.arcsin(np.clip(u[:, 2].min(), -1.0, 1.0)))
        observable &= (np.arcsin(np.clip(dirs[:, 2], -1.0, 1.0)) >= lowest - half_bin)[None, :]
    deficit = 1.0 - np.minimum(counts / float(min_points_per_bin), 1.0)
    covered = counts >= min_points_per_bin
    n_obs = observable.sum(axis=1)
    frac = np.where(n_obs > 0, (observable & covered[None, :]).sum(axis=1) / np.maximum(n_obs, 1), 1.0)
    return DirectionCoverage(directions=dirs, counts=counts, observable=observable, deficit=deficit, fraction=frac)
