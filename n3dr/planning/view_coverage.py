"""Has each region's surface been *seen*? The view half of Algorithm 1's stop rule (pure numpy).

S_k (:func:`~n3dr.planning.policies.region_scores`) counts SfM points, and a point counts for
region k once one camera of region k faces it. That is met too early: points of a region that
neighbouring cameras glimpsed obliquely, or that one camera on the region's edge faced, fill
S_k while the region's surface has not been imaged from its own arc (measured on the lab:
the demo's mission stopped with one quadrant never flown, 29 of 100 images; algorithm1 in
``scripts/bench_mission.py`` stopped at 0.69–0.81 geometric coverage where the static orbit
reaches 0.83).

What a photogrammetrist asks of a region is that its surface has been photographed well enough
to triangulate it. This module measures that on the object's **visible hull** — the object's box
(the operator's measurement, else the cloud's extent) about C_obj, sampled on a grid with outward
normals — independent of how many points the live SfM has triangulated so far:

* the samples of region k are the hull points in region k's azimuth sector that face its orbit
  arc within ``max_incidence_deg`` (the visibility rule of :mod:`~n3dr.planning.coverage`, every
  ring): what could be seen well from there;
* a sample is **seen** when at least ``min_cameras`` registered cameras face it within
  ``max_incidence_deg`` (the angle between its normal and the ray to the camera), their rays
  spread at least ``min_spread_deg`` (triangulable; the same spread as the evaluation's
  geometric coverage, :func:`n3dr.mission.metrics.geometric_coverage`), and at least
  ``own_cameras`` of them lie in region k's own sector (azimuth about C_obj): a region whose own
  arc was never flown is not seen, however much of it the neighbours saw at grazing angles;
* f_k = seen samples / samples of region k (1 where the region has no samples).

Even arc sampling (:func:`arc_coverage`, ``planning.view_max_gap_deg``): the hull is a box, so
a region's f_k reaches 1 with views 10–20° apart, or with a dense cluster plus a 50° hole (measured:
algorithm1 stopped at 54 images and 0.77 geometric coverage with a 51° gap between two capture
azimuths, while the same planner reached 0.82 with 47 images and no gap above 14°). The real
surface has relief that only even sampling images everywhere, so a region's arc also has to be
sampled without holes: a_k is the fraction of region k's arc within half ``max_gap_deg`` of some
capture azimuth about C_obj (captures just beyond the region's edge count for its edge); a_k = 1
means no gap between neighbouring capture azimuths on the arc exceeds ``max_gap_deg``. The
largest hole is also where the planner sends the UAV (:func:`arc_hold_azimuths`).

Per ring (``planning.view_max_ring_gap_deg``): with two UAVs each flies its own altitude (Δz
apart), and surfaces that face down or up — the engraved letters' ceilings and floors — are seen
from one altitude only (measured on the printed block: the static orbit's lower-ring images alone
see 28 % of the down-facing surface, the upper ones 7 %; algorithm1, each UAV flying two of the
four quadrants, reached 0.20 where static's 0.29). So each ring's captures on the region's arc must
also leave no gap above the ring gap, and the UAV of the ring with the hole is sent there.

Algorithm 1 then terminates when every S_k ≥ τ_k, every f_k ≥ ``planning.view_min_fraction`` and
every a_k = 1; the worst region (smallest min(S_k/τ_k, f_k/f_min, a_k)) is flown first.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from n3dr.planning.coverage import (
    TWO_PI,
    OrbitGeometry,
    azimuths,
    box_surface_samples,
    region_of_azimuth,
    visibility,
)

ARC_SLACK_DEG = 1.5
"""A gap between capture azimuths up to this much wider than the arc rule's allows still counts as
closed. The novel-view capture rule skips frames within ``capture_spacing_deg`` (16°) of the UAV's
own images, so a hole just over the per-UAV gap (32° = 2 × 16°) has a window of (gap − 32°) where a
frame may be stored — narrower than one frame step of the slow orbit (8 cm/s at 5 fps: 1.4° on the
0.66 m orbit). Measured (session 23, printed, seed 0, budget 100): a 32.25° hole in region 1 was
never filled; algorithm1 waited there from 57 s to the 150 s time limit, 18 images more."""


@dataclass(frozen=True)
class ViewCoverage:
    """Per region: the seen fraction of its hull samples.

    Attributes:
        fraction: (R,) f_k in [0, 1] (1 where a region has no hull samples).
        samples: (R,) hull samples of each region. seen: (R,) of them seen.
    """

    fraction: np.ndarray
    samples: np.ndarray
    seen: np.ndarray


def ray_spread_deg(rays: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(N,) spread of the masked unit rays ``rays`` (K, N, 3) per point (``mask`` (K, N) bool), degrees.

    The ray farthest from the mean ray, then the largest angle from it to another ray: a lower
    bound of the largest pairwise angle, exact for rays in a plane (the definition of
    :func:`n3dr.mission.metrics.geometric_coverage`). 0 where fewer than two rays are masked.
    """
    mean = (rays * mask[..., None]).sum(axis=0)
    mean /= np.maximum(np.linalg.norm(mean, axis=1, keepdims=True), 1e-12)
    dev = np.where(mask, np.einsum("kij,ij->ki", rays, mean), 2.0)
    far = rays[np.argmin(dev, axis=0), np.arange(rays.shape[1])]
    cos = np.where(mask, np.einsum("kij,ij->ki", rays, far), 1.0)
    return np.degrees(np.arccos(np.clip(cos.min(axis=0), -1.0, 1.0)))


def seen_mask(points_m: np.ndarray, normals: np.ndarray, own_region: np.ndarray, camera_centers_m: np.ndarray,
              camera_region: np.ndarray, *, max_incidence_deg: float, min_cameras: int, own_cameras: int,
              min_spread_deg: float, chunk: int = 1024) -> np.ndarray:
    """(N,) bool: each surface point (N, 3) with normal (N, 3) is seen (rule of the module docstring).

    ``own_region`` (N,) is the region of each point, ``camera_region`` (M,) that of each camera
    centre (M, 3).
    """
    p = np.asarray(points_m, dtype=float)
    n = np.asarray(normals, dtype=float)
    cams = np.asarray(camera_centers_m, dtype=float).reshape(-1, 3)
    out = np.zeros(len(p), dtype=bool)
    if len(cams) < max(min_cameras, own_cameras) or len(p) == 0:
        return out
    cos_max = np.cos(np.deg2rad(max_incidence_deg))
    for s in range(0, len(p), chunk):
        pp, nn, rr = p[s : s + chunk], n[s : s + chunk], own_region[s : s + chunk]
        rays = cams[:, None, :] - pp[None, :, :]  # (M, n, 3)
        rays /= np.linalg.norm(rays, axis=2, keepdims=True) + 1e-12
        facing = np.einsum("kij,ij->ki", rays, nn) > cos_max  # (M, n)
        own = (facing & (camera_region[:, None] == rr[None, :])).sum(axis=0)
        ok = (facing.sum(axis=0) >= min_cameras) & (own >= own_cameras)
        if ok.any():
            ok &= ray_spread_deg(rays, facing) >= min_spread_deg
        out[s : s + chunk] = ok
    return out


def capture_rings(capture_centers_m: np.ndarray, geom: OrbitGeometry, uavs: np.ndarray | None = None) -> np.ndarray:
    """(C,) the ring of the orbit plan each capture position (C, 3) was taken on: the ring of its UAV
    (``uavs`` (C,)) whose altitude (Δz included) is nearest its height; without the UAVs a 1-D k-means
    of the heights from the ring altitudes (:func:`ring_of`). All 0 with one ring."""
    cams = np.asarray(capture_centers_m, dtype=float).reshape(-1, 3)
    if geom.n_rings == 1 or not len(cams):
        return np.zeros(len(cams), dtype=int)
    if uavs is None or len(uavs) != len(cams):
        return ring_of(cams, list(geom.rings_m))
    alt = np.array([[geom.cell_altitude_m(int(u), j) for j in range(geom.n_rings)] for u in uavs])
    return np.argmin(np.abs(cams[:, 2:3] - alt), axis=1)


def hull_view_coverage(box_center_m: np.ndarray, half_m: np.ndarray, centroid_m: np.ndarray, geom: OrbitGeometry,
                       camera_centers_m: np.ndarray, *, max_incidence_deg: float, min_cameras: int, own_cameras: int,
                       min_spread_deg: float, spacing_m: float = 0.015, max_points: int = 4000) -> ViewCoverage:
    """f_k of every region on the box hull ``box_center_m ± half_m`` (module docstring).

    ``max_incidence_deg`` bounds both which hull samples region k's arc can see (the denominator)
    and which cameras count as having seen one, so f_k = 1 is reachable by flying the arc.
    """
    c = np.asarray(centroid_m, dtype=float)
    p, n, _ = box_surface_samples(np.asarray(box_center_m, dtype=float), np.asarray(half_m, dtype=float),
                                  spacing_m, max_points)
    vis = visibility(p, n, c, geom, max_incidence_deg)  # (R, N): sample j belongs to region k's arc
    region = np.argmax(vis, axis=0)
    any_vis = vis.any(axis=0)
    p, n, region = p[any_vis], n[any_vis], region[any_vis]
    cams = np.asarray(camera_centers_m, dtype=float).reshape(-1, 3)
    cams = cams[np.isfinite(cams).all(axis=1)]
    cam_region = region_of_azimuth(azimuths(cams, c), geom.regions, geom.offset_rad) if len(cams) else np.zeros(0, int)
    ok = seen_mask(p, n, region, cams, cam_region, max_incidence_deg=max_incidence_deg, min_cameras=min_cameras,
                   own_cameras=own_cameras, min_spread_deg=min_spread_deg)
    samples = np.bincount(region, minlength=geom.regions)
    seen = np.bincount(region[ok], minlength=geom.regions)
    frac = np.where(samples > 0, seen / np.maximum(samples, 1), 1.0)
    return ViewCoverage(fraction=frac, samples=samples, seen=seen)


def _arc_distance_deg(arc_az_rad: np.ndarray, capture_az_rad: np.ndarray) -> np.ndarray:
    """(A,) circular distance from each arc azimuth to the nearest capture azimuth, degrees (inf: none)."""
    if len(capture_az_rad) == 0:
        return np.full(len(arc_az_rad), np.inf)
    d = np.abs(np.mod(arc_az_rad[:, None] - capture_az_rad[None, :] + np.pi, TWO_PI) - np.pi)
    return np.degrees(d.min(axis=1))


def _region_arc(geom: OrbitGeometry, k: int, step_deg: float) -> np.ndarray:
    """Azimuths (rad) sampling region ``k``'s sector every ``step_deg`` (both edges included)."""
    n = max(2, int(np.ceil(np.degrees(geom.sector_rad) / step_deg)) + 1)
    return geom.offset_rad + k * geom.sector_rad + np.linspace(0.0, geom.sector_rad, n)


def arc_coverage(capture_centers_m: np.ndarray, centroid_m: np.ndarray, geom: OrbitGeometry, max_gap_deg: float,
                 step_deg: float = 0.25) -> np.ndarray:
    """(R,) a_k: the fraction of region k's arc within ``max_gap_deg`` / 2 of a capture azimuth
    about ``centroid_m`` (module docstring); every ring and UAV together. 1 everywhere when
    ``max_gap_deg`` <= 0 (the rule off)."""
    if max_gap_deg <= 0:
        return np.ones(geom.regions)
    cams = np.asarray(capture_centers_m, dtype=float).reshape(-1, 3)
    cams = cams[np.isfinite(cams).all(axis=1)]
    az = azimuths(cams, centroid_m) if len(cams) else np.zeros(0)
    out = np.empty(geom.regions)
    for k in range(geom.regions):
        d = _arc_distance_deg(_region_arc(geom, k, step_deg), az)
        out[k] = float(np.mean(d <= 0.5 * (max_gap_deg + ARC_SLACK_DEG) + 1e-9))
    return out


def ring_of(capture_centers_m: np.ndarray, ring_altitudes_m: list[float], iterations: int = 10) -> np.ndarray:
    """(C,) ring (index into ``ring_altitudes_m``, the UAVs' altitudes) of each capture by its height:
    1-D k-means started at the ring altitudes, so a common bias of the heights (Loco: several cm,
    as much as half of Δz) does not move captures to the other ring."""
    cams = np.asarray(capture_centers_m, dtype=float).reshape(-1, 3)
    mid = np.asarray(ring_altitudes_m, dtype=float).copy()
    if not len(cams):
        return np.zeros(0, int)
    z = cams[:, 2]
    ring = np.argmin(np.abs(z[:, None] - mid[None, :]), axis=1)
    for _ in range(iterations):
        for i in range(len(mid)):
            if (ring == i).any():
                mid[i] = z[ring == i].mean()
        new = np.argmin(np.abs(z[:, None] - mid[None, :]), axis=1)
        if np.array_equal(new, ring):
            break
        ring = new
    return ring


def arc_hold_azimuths(groups: list[tuple[np.ndarray, float]], centroid_m: np.ndarray, geom: OrbitGeometry,
                      step_deg: float = 0.25) -> np.ndarray:
    """(R,) where a UAV sent to each region holds and slow-orbits, over every ``(capture centres
    (C, 3), max gap deg)`` of ``groups``: in a region mostly sampled (a_k ≥ 0.5 for that group), the
    point of its arc farthest beyond half the allowed gap from the captures (the middle of its
    largest hole); in a region mostly unsampled, its centre (as without the arc rule: it is flown
    from the middle; a thin start, e.g. 8 images, keeps its overlap); NaN where no group has a
    hole there (the centre is used as well)."""
    centres = np.asarray(geom.region_center_azimuth(np.arange(geom.regions)), dtype=float)
    out = np.full(geom.regions, np.nan)
    for k in range(geom.regions):
        arc = _region_arc(geom, k, step_deg)
        excess = np.full(len(arc), -np.inf)
        empty = False
        for cams, gap in groups:
            cams = np.asarray(cams, dtype=float).reshape(-1, 3)
            cams = cams[np.isfinite(cams).all(axis=1)]
            if gap <= 0:
                continue
            e = _arc_distance_deg(arc, azimuths(cams, centroid_m) if len(cams) else np.zeros(0)) - 0.5 * (gap + ARC_SLACK_DEG)
            if np.mean(e <= 1e-9) < 0.5:  # most of the arc unsampled by this group: fly it from the middle
                empty = True
            else:
                excess = np.maximum(excess, e)
        if excess.max() > 1e-9:
            out[k] = arc[int(np.argmax(excess))]
        elif empty:
            out[k] = centres[k]
    return out
