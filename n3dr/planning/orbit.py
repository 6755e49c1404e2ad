"""Orbit geometry from the object and the camera (interface 1 of the cross-issue contract).

:func:`plan_orbit` turns the mission configuration (and, optionally, the first near-RT cloud)
into an :class:`OrbitPlan`: the object's centre and bounding sphere, the orbit radius and the
altitude(s) of UAV 0's ring(s) (UAV i flies every ring ``i·Δz`` higher). Pure functions only.

Rules (``mission.*`` fields in brackets):

* **Object.** Its box is the operator's measurement (``object_size_m``; centre
  ``object_centroid_m``, or the orbit centre's x, y with the box standing on
  ``orbit_center_m`` z) — ``source = "config"``; else the object cluster of ``cloud_m``
  (:func:`object_box_from_cloud`) — ``"cloud"``; else nothing is known and the fallback
  radius/altitude are flown — ``"fixed"``.
* **Rings** (``rings``): ``auto`` = ``ceil(height / (ring_max_aspect · width))``, 1–3, so only
  objects much taller than wide get more than one; ring j looks at the j-th horizontal slab
  of the box (equal heights).
* **Radius** (``orbit_radius_m = "auto"``): the distance D at which one slab's bounding sphere
  (radius r) fills ``object_fill_fraction`` φ of the image's shorter side,
  ``tan(asin(r / D)) = φ · tan(half field of view of the shorter side)``, projected on the
  horizontal for the ring's viewing elevation; never less than the box's horizontal
  half-diagonal plus ``min_clearance_m``.
* **Altitudes** (``altitude_m = "auto"``): every ring looks at its slab centre along the camera's
  optical axis (altitude = slab centre + R·tan(mount pitch)); the top ring is then raised, up to
  ``max_view_elevation_deg`` above its slab centre, as long as the projected box of its slab
  stays 4 % of the shorter side inside every image edge for every UAV (i·Δz included) at
  every azimuth — so the top face is seen as well as the camera allows (with a level camera
  and a large fill that is hardly at all: the object already fills the frame).
* **Top ring** (``top_ring``): when the highest ring still looks at the object's top face from
  below ``top_view_elevation_deg`` (its centre seen from UAV 0's ring) and there are fewer than
  three rings, one more ring is added at the same radius, as high as the top face (a thin slab)
  still fits every image with the margin above for every UAV, between ``top_view_elevation_deg``
  and ``max_view_elevation_deg`` above the face's centre. Its images see the top face and the
  upper sides; the lower rings keep the sides. The UAVs share it (:func:`ring_turns`). ``on``:
  for any plan; ``auto`` (default): only for an object that ``rings = "auto"`` gives one ring —
  no taller than ``ring_max_aspect`` × its width — whose top face is a large part of its surface (printed: 21 %
  of its box), while a tall object's top is a small part (tall: 7 %) and another ring there cost
  its live model's shape in the lab (``docs/scan.md``) — and only when the image budget leaves
  the static orbit's side ring images at most ``top_ring_max_spacing_deg`` (12°) apart
  (:func:`side_spacing_deg`: 2 UAVs need a budget of 90 or more), since a sparse capture needs
  every image on the sides for SfM to link them; ``off``: never. Not added when no elevation in
  that range fits or when the altitude is fixed.

The offline captures (:func:`n3dr.sim.dataset.render_orbit_capture`), ``n3dr plan`` and the
mission daemon all call :func:`plan_orbit`; sessions store the result as ``orbit.json``
(:meth:`OrbitPlan.to_dict`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from n3dr.errors import InputError
from n3dr.geometry import (
    CameraIntrinsics,
    body_to_camera_mount,
    pose_from_position_yaw,
    project_points,
    yaw_towards,
)

OrbitSource = Literal["config", "cloud", "fixed"]
MAX_RINGS = 3
MIN_ALTITUDE_M = 0.2
MAX_ALTITUDE_M = 3.0
BOX_MARGIN_FRACTION = 0.04
"""Raising the top ring keeps the projected slab box this fraction of the shorter side from every edge."""


@dataclass(frozen=True)
class OrbitPlan:
    """Where the UAVs orbit (world frame, metres).

    Attributes:
        center_m: (3,) object centre (the orbit's axis passes through its x, y).
        radius_m: orbit radius (horizontal distance from the axis).
        ring_altitudes_m: 1–3 altitudes of UAV 0's rings, lowest first; UAV i adds i·delta_z_m.
        object_radius_m: bounding-sphere radius of the object (with ``source = "fixed"``: of the
            object that would fill ``fill_fraction`` at this radius — a prior, not a measurement).
        object_size_m: (3,) box size, or None when unknown (``source = "fixed"``).
        source: where the object's box came from: ``config``, ``cloud`` or ``fixed`` (unknown).
        delta_z_m: altitude offset between UAVs.
        fill_fraction: fraction of the shorter image side one ring's slab sphere fills at
            ``radius_m`` (what the auto radius aimed for, or what a fixed radius gives).
        view_elevation_deg: elevation of the top ring above its slab centre, seen from the object
            (of the top ring's view of the top face's centre when ``top_ring``).
        top_ring: whether the last ring is the one added to see the top face (``mission.top_ring``).
    """

    center_m: tuple[float, float, float]
    radius_m: float
    ring_altitudes_m: tuple[float, ...]
    object_radius_m: float
    object_size_m: tuple[float, float, float] | None
    source: OrbitSource
    delta_z_m: float = 0.1
    fill_fraction: float = 0.0
    view_elevation_deg: float = 0.0
    top_ring: bool = False

    @property
    def n_rings(self) -> int:
        return len(self.ring_altitudes_m)

    def altitude_m(self, uav: int, ring: int = 0) -> float:
        """Altitude of UAV ``uav`` on ring ``ring``."""
        return float(self.ring_altitudes_m[ring] + uav * self.delta_z_m)

    def object_box_m(self) -> tuple[np.ndarray, np.ndarray] | None:
        """``(centre (3,), half extent (3,))`` of the object's box, or None when its size is unknown."""
        if self.object_size_m is None:
            return None
        return np.asarray(self.center_m, float), 0.5 * np.asarray(self.object_size_m, float)

    def position_m(self, uav: int, ring: int, azimuth_rad: float) -> np.ndarray:
        """(3,) point of ring ``ring`` of UAV ``uav`` at ``azimuth_rad`` about the object axis."""
        c = self.center_m
        return np.array([c[0] + self.radius_m * math.cos(azimuth_rad), c[1] + self.radius_m * math.sin(azimuth_rad),
                         self.altitude_m(uav, ring)])

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (``SESSION/orbit.json``)."""
        return {
            "center_m": [float(v) for v in self.center_m],
            "radius_m": float(self.radius_m),
            "ring_altitudes_m": [float(v) for v in self.ring_altitudes_m],
            "object_radius_m": float(self.object_radius_m),
            "object_size_m": None if self.object_size_m is None else [float(v) for v in self.object_size_m],
            "source": self.source,
            "delta_z_m": float(self.delta_z_m),
            "fill_fraction": float(self.fill_fraction),
            "view_elevation_deg": float(self.view_elevation_deg),
            "top_ring": bool(self.top_ring),
        }

    @staticmethod
    def from_dict(d: dict[str, Any]) -> OrbitPlan:
        """Inverse of :meth:`to_dict`; :class:`InputError` naming the first bad field."""
        try:
            c = tuple(float(v) for v in d["center_m"])
            rings = tuple(float(v) for v in d["ring_altitudes_m"])
            size = d.get("object_size_m")
            plan = OrbitPlan(
                center_m=c,  # type: ignore[arg-type]
                radius_m=float(d["radius_m"]),
                ring_altitudes_m=rings,
                object_radius_m=float(d["object_radius_m"]),
                object_size_m=None if size is None else tuple(float(v) for v in size),  # type: ignore[arg-type]
                source=str(d.get("source", "fixed")),  # type: ignore[arg-type]
                delta_z_m=float(d.get("delta_z_m", 0.1)),
                fill_fraction=float(d.get("fill_fraction", 0.0)),
                view_elevation_deg=float(d.get("view_elevation_deg", 0.0)),
                top_ring=bool(d.get("top_ring", False)),
            )
        except (KeyError, TypeError, ValueError) as e:
            raise InputError(f"orbit plan: missing or invalid field ({type(e).__name__}: {e})") from None
        bad = [k for k, ok in (("center_m", len(c) == 3), ("ring_altitudes_m", 1 <= len(rings) <= MAX_RINGS),
                               ("radius_m", plan.radius_m > 0), ("source", plan.source in ("config", "cloud", "fixed")))
               if not ok]
        vals = [*c, *rings, plan.radius_m, plan.object_radius_m, plan.delta_z_m]
        if bad or not all(math.isfinite(v) for v in vals):
            raise InputError(f"orbit plan: invalid {', '.join(bad) or 'non-finite value'}")
        return plan


@dataclass(frozen=True)
class OrbitView:
    """One image position of a static orbit: UAV, its image counter, ring, azimuth, pose."""

    uav: int
    index: int
    ring: int
    azimuth_rad: float
    position_m: tuple[float, float, float]
    yaw_rad: float


# ----------------------------------------------------------------------------- camera math


def shorter_side_half_tan(K: CameraIntrinsics) -> float:
    """tan of the half field of view across the image's shorter side (the nearer edge to the principal point)."""
    if K.height <= K.width:
        return min(K.cy, K.height - K.cy) / K.fy
    return min(K.cx, K.width - K.cx) / K.fx


def fill_distance_m(sphere_radius_m: float, fill_fraction: float, K: CameraIntrinsics) -> float:
    """Distance at which a sphere of ``sphere_radius_m`` fills ``fill_fraction`` of the shorter image side.

    The sphere's silhouette (half-angle α = asin(r / D)) spans ``2 f tan α`` pixels when it is
    centred, so ``tan α = φ · tan(half field of view)``.
    """
    if not 0 < fill_fraction < 1:
        raise InputError(f"fill fraction must be in (0, 1), got {fill_fraction}")
    alpha = math.atan(fill_fraction * shorter_side_half_tan(K))
    return float(sphere_radius_m / math.sin(alpha))


def fill_fraction_at(distance_m: float, sphere_radius_m: float, K: CameraIntrinsics) -> float:
    """Fraction of the shorter image side a centred sphere fills from ``distance_m`` (inverse of :func:`fill_distance_m`)."""
    if distance_m <= sphere_radius_m:
        return float("inf")
    return float(math.tan(math.asin(sphere_radius_m / distance_m)) / shorter_side_half_tan(K))


def ring_count(size_m: np.ndarray, max_aspect: float, max_rings: int = MAX_RINGS) -> int:
    """Rings for a box of ``size_m`` (3,): ``ceil(height / (max_aspect · width))`` in [1, max_rings]."""
    sx, sy, sz = (float(v) for v in size_m)
    width = max(sx, sy, 1e-6)
    return int(min(max_rings, max(1, math.ceil(sz / (max_aspect * width) - 1e-9))))


def box_corners(center_m: np.ndarray, half_m: np.ndarray) -> np.ndarray:
    """(8, 3) corners of the axis-aligned box ``center ± half``."""
    s = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
    return np.asarray(center_m, float) + s * np.asarray(half_m, float)


def box_fits(center_m: np.ndarray, half_m: np.ndarray, radius_m: float, altitudes_m: list[float], K: CameraIntrinsics,
             pitch_down_rad: float, margin_px: float, n_azimuths: int = 24) -> bool:
    """Whether the box projects inside the image, ``margin_px`` from every edge, from every
    azimuth of the ring of ``radius_m`` at each of ``altitudes_m`` (yaw locked on the centre)."""
    corners = box_corners(center_m, half_m)
    T_body_cam = body_to_camera_mount(pitch_down_rad)
    c = np.asarray(center_m, float)
    for a in np.linspace(0.0, 2 * math.pi, n_azimuths, endpoint=False):
        for z in altitudes_m:
            pos = np.array([c[0] + radius_m * math.cos(a), c[1] + radius_m * math.sin(a), z])
            T = pose_from_position_yaw(pos, yaw_towards(pos, c)) @ T_body_cam
            uv, depth = project_points(K.K, T, corners)
            if (depth <= 0.01).any():
                return False
            if (uv[:, 0] < margin_px).any() or (uv[:, 0] > K.width - margin_px).any():
                return False
            if (uv[:, 1] < margin_px).any() or (uv[:, 1] > K.height - margin_px).any():
                return False
    return True


# ----------------------------------------------------------------------------- the object


def object_box_from_cloud(points_m: np.ndarray, *, orbit_center_m: np.ndarray, search_radius_m: float, r_filter_m: float,
                          centroid_m: np.ndarray | None = None, eps_m: float = 0.03, min_points: int = 10,
                          trim_pct: float = 2.0) -> tuple[np.ndarray, np.ndarray] | None:
    """The object's box ``(centre (3,), size (3,))`` from a world-frame sparse cloud (N, 3), or None.

    The object cluster as the coverage manager finds it (robust centre, R_filter, DBSCAN), then
    the trimmed (``trim_pct``) extent of its points. With a known ``centroid_m`` the box is made
    symmetric about it (a first cloud that misses the far side then does not halve the box).
    A pedestal or table under the object that the cluster reaches is counted as object.
    """
    from n3dr.planning.coverage import as_cloud, estimate_centroid, object_cluster_mask, radius_mask

    p, _ = as_cloud(points_m)
    if len(p) < min_points:
        return None
    c = np.asarray(centroid_m, float) if centroid_m is not None else estimate_centroid(
        p, np.asarray(orbit_center_m, float), search_radius_m, r_filter_m)
    p = p[radius_mask(p, c, r_filter_m)]
    if len(p) < min_points:
        return None
    p = p[object_cluster_mask(p, c, eps_m, min_points)]
    if len(p) < min_points:
        return None
    lo = np.percentile(p, trim_pct, axis=0)
    hi = np.percentile(p, 100.0 - trim_pct, axis=0)
    if centroid_m is not None:
        half = np.maximum(np.abs(hi - c), np.abs(c - lo))
        lo, hi = c - half, c + half
    size = np.maximum(hi - lo, 0.01)
    return 0.5 * (lo + hi), size


# ----------------------------------------------------------------------------- the plan


def plan_orbit(mission: Any, *, cloud_m: np.ndarray | None = None) -> OrbitPlan:
    """The orbit for ``mission`` (a :class:`~n3dr.config.MissionConfig`); see the module docstring.

    ``cloud_m`` (N, 3), world frame: the first near-RT cloud, used for the object's box when
    the operator has not measured it (``mission.object_size_m`` is None).
    """
    K = mission.camera.intrinsics()
    pitch = float(mission.camera.mount_pitch_down_rad)
    dz = float(mission.delta_z_m)
    n_uavs = int(mission.n_uavs)
    phi = float(mission.object_fill_fraction)
    oc = np.asarray(mission.orbit_center_m, float)
    centroid = None if mission.object_centroid_m == "auto" else np.asarray(mission.object_centroid_m, float)
    fixed_radius = None if mission.orbit_radius_m == "auto" else float(mission.orbit_radius_m)
    fixed_alt = None if mission.altitude_m == "auto" else float(mission.altitude_m)

    source: OrbitSource
    if mission.object_size_m is not None:
        size = np.asarray(mission.object_size_m, float)
        center = centroid if centroid is not None else np.array([oc[0], oc[1], oc[2] + 0.5 * size[2]])
        source = "config"
    else:
        box = None
        if cloud_m is not None and np.asarray(cloud_m).size:
            box = object_box_from_cloud(
                np.asarray(cloud_m, float), orbit_center_m=oc,
                search_radius_m=fixed_radius or float(mission.fallback_orbit_radius_m),
                r_filter_m=float(mission.r_filter_m), centroid_m=centroid,
            )
        if box is None:
            return _fallback_plan(mission, K, centroid, oc, fixed_radius, fixed_alt)
        center, size = box
        source = "cloud"

    half = 0.5 * size
    n_rings = ring_count(size, mission.ring_max_aspect) if mission.rings == "auto" else int(mission.rings)
    slab_h = size[2] / n_rings
    slab_half = np.array([half[0], half[1], 0.5 * slab_h])
    slab_r = float(np.linalg.norm(slab_half))
    z_lo = center[2] - half[2]
    slab_z = [z_lo + (j + 0.5) * slab_h for j in range(n_rings)]
    r_min = float(math.hypot(half[0], half[1]) + mission.min_clearance_m)
    D = fill_distance_m(slab_r, phi, K)
    margin_px = BOX_MARGIN_FRACTION * min(K.width, K.height)
    uav_dz = [i * dz for i in range(n_uavs)]

    def radius_for(elev: float) -> float:
        return fixed_radius if fixed_radius is not None else max(r_min, D * math.cos(elev))

    # the top ring: the highest elevation (in 1-degree steps) whose slab box still fits
    top_c = np.array([center[0], center[1], slab_z[-1]])
    elev = pitch
    if fixed_alt is None:
        for e_deg in np.arange(math.degrees(pitch) + float(mission.max_view_elevation_deg), math.degrees(pitch) - 1e-9, -1.0):
            e = math.radians(float(e_deg))
            R = radius_for(e)
            z = top_c[2] + R * math.tan(e)
            if z + uav_dz[-1] > MAX_ALTITUDE_M:
                continue
            if box_fits(top_c, slab_half, R, [z + d for d in uav_dz], K, pitch, margin_px):
                elev = e
                break
    R = radius_for(elev)
    if fixed_alt is None:
        alts = [zc + R * math.tan(pitch) for zc in slab_z[:-1]] + [slab_z[-1] + R * math.tan(elev)]
    else:
        alts = [fixed_alt + j * slab_h for j in range(n_rings)]
    alts = [float(min(MAX_ALTITUDE_M, max(MIN_ALTITUDE_M, a))) for a in alts]
    view_elev = math.degrees(math.atan2(alts[-1] - slab_z[-1], R))
    fill = fill_fraction_at(math.hypot(R, alts[-1] - slab_z[-1]), slab_r, K)  # the slabs' rings, not the top ring
    top = None
    wants_top = mission.top_ring == "on" or (
        mission.top_ring == "auto" and ring_count(size, mission.ring_max_aspect) == 1
        and side_spacing_deg(n_rings, n_uavs, float(mission.flight.static_revolutions), int(mission.image_budget))
        <= float(mission.top_ring_max_spacing_deg))
    if wants_top and fixed_alt is None and n_rings < MAX_RINGS:
        top = top_ring_altitude_m(center, half, R, alts[-1], uav_dz, K, pitch, margin_px,
                                  float(mission.top_view_elevation_deg), float(mission.max_view_elevation_deg))
    if top is not None:
        alts.append(top)
        view_elev = math.degrees(math.atan2(top - (center[2] + half[2]), R))
    return OrbitPlan(
        center_m=tuple(float(v) for v in center),  # type: ignore[arg-type]
        radius_m=float(R),
        ring_altitudes_m=tuple(alts),
        object_radius_m=float(np.linalg.norm(half)),
        object_size_m=tuple(float(v) for v in size),  # type: ignore[arg-type]
        source=source,
        delta_z_m=dz,
        fill_fraction=float(fill),
        view_elevation_deg=float(view_elev),
        top_ring=top is not None,
    )


def static_spacing_rad(n_uavs: int, turns: float, revolutions: float, image_budget: int) -> float:
    """Arc between two stored images of the static orbit: the UAVs' whole orbit spread over the budget.

    ``turns``: the turns one UAV flies per revolution, all rings together
    (``sum(ring_turns(plan, n_uavs))``; the number of rings without a top ring). At least 1°.
    """
    total = 2 * math.pi * revolutions * turns * n_uavs
    return max(math.radians(1.0), total / max(image_budget, 1))


def side_spacing_deg(n_rings: int, n_uavs: int, revolutions: float, image_budget: int) -> float:
    """Azimuth (degrees) between a static orbit's images on its ``n_rings`` rings once a shared top ring is added.

    Each UAV flies ``revolutions`` × (``n_rings`` + 1/``n_uavs``) turns (:func:`ring_turns`) with
    ``image_budget / n_uavs`` images spread evenly along them (:func:`static_spacing_rad`).
    """
    turns = n_rings + (1.0 / n_uavs if n_uavs > 1 else 1.0)
    return math.degrees(static_spacing_rad(n_uavs, turns, revolutions, image_budget))


def top_ring_altitude_m(center_m: np.ndarray, half_m: np.ndarray, radius_m: float, highest_ring_m: float,
                        uav_dz_m: list[float], K: CameraIntrinsics, pitch_down_rad: float, margin_px: float,
                        min_elevation_deg: float, max_elevation_deg: float) -> float | None:
    """Altitude (UAV 0) of a ring that sees the top face of the box ``center ± half``, or None.

    None when the ring at ``highest_ring_m`` already sees the face's centre from
    ``min_elevation_deg`` or more, or when no elevation in ``[min, max]`` (1-degree steps, the
    highest first) keeps the face — a 1 cm slab — ``margin_px`` inside every image of every UAV
    (``uav_dz_m`` offsets) at every azimuth of the ring of ``radius_m``.
    """
    z_top = float(center_m[2] + half_m[2])
    if math.degrees(math.atan2(highest_ring_m - z_top, radius_m)) >= min_elevation_deg:
        return None
    face_c = np.array([center_m[0], center_m[1], z_top])
    face_half = np.array([half_m[0], half_m[1], 0.005])
    lo = max(min_elevation_deg, 1.0)
    for e_deg in np.arange(max_elevation_deg, lo - 1e-9, -1.0):
        z = z_top + radius_m * math.tan(math.radians(float(e_deg)))
        if z + uav_dz_m[-1] > MAX_ALTITUDE_M or z < highest_ring_m:
            continue
        if box_fits(face_c, face_half, radius_m, [z + d for d in uav_dz_m], K, pitch_down_rad, margin_px):
            return float(z)
    return None


def _fallback_plan(mission: Any, K: CameraIntrinsics, centroid: np.ndarray | None, oc: np.ndarray,
                   fixed_radius: float | None, fixed_alt: float | None) -> OrbitPlan:
    R = fixed_radius if fixed_radius is not None else float(mission.fallback_orbit_radius_m)
    alt = fixed_alt if fixed_alt is not None else float(mission.fallback_altitude_m)
    center = centroid if centroid is not None else np.array([oc[0], oc[1], alt])
    phi = float(mission.object_fill_fraction)
    r_obj = R * math.sin(math.atan(phi * shorter_side_half_tan(K)))
    return OrbitPlan(
        center_m=tuple(float(v) for v in center),  # type: ignore[arg-type]
        radius_m=float(R),
        ring_altitudes_m=(float(alt),),
        object_radius_m=float(r_obj),
        object_size_m=None,
        source="fixed",
        delta_z_m=float(mission.delta_z_m),
        fill_fraction=phi,
        view_elevation_deg=float(math.degrees(math.atan2(alt - center[2], R))),
    )


def read_orbit_plan(path: Any) -> OrbitPlan:
    """:class:`OrbitPlan` from an ``orbit.json`` file; :class:`InputError` (one line) when unreadable."""
    import json
    from pathlib import Path

    p = Path(path)
    try:
        d = json.loads(p.read_text())
    except FileNotFoundError:
        raise InputError(f"orbit plan {p} does not exist") from None
    except (OSError, ValueError) as e:
        raise InputError(f"orbit plan {p} is not readable JSON: {e}") from None
    if not isinstance(d, dict):
        raise InputError(f"orbit plan {p}: expected a JSON object")
    return OrbitPlan.from_dict(d)


def write_orbit_plan(plan: OrbitPlan, path: Any) -> None:
    """Write ``plan`` as ``orbit.json`` (atomically)."""
    from n3dr.session import atomic_write_json

    atomic_write_json(path, plan.to_dict())


# ----------------------------------------------------------------------------- the static orbit


def ring_turns(plan: OrbitPlan, n_uavs: int) -> list[float]:
    """Turns of each ring a UAV of an ``n_uavs`` fleet flies, per revolution of the static orbit.

    1 for every ring but the top ring (``plan.top_ring``), which the UAVs share: each flies
    1/``n_uavs`` of it from its own start, so the fleet goes once around above the object and
    the sides' rings keep most of the images.
    """
    turns = [1.0] * plan.n_rings
    if plan.top_ring and n_uavs > 1:
        turns[-1] = 1.0 / n_uavs
    return turns


def static_orbit_views(plan: OrbitPlan, n_uavs: int, n_images: int, *, revolutions: float = 1.0,
                       start_azimuths_rad: list[float] | None = None) -> list[OrbitView]:
    """The images of the static baseline orbit in capture order (UAVs interleaved).

    UAV k starts at ``start_azimuths_rad[k]`` (default π·k: the two UAVs opposite each other)
    and flies ``revolutions × ring_turns`` counter-clockwise turns on each ring, lowest ring
    first, yaw locked on the object centre; its images are spread evenly along its whole path
    (so a ring gets images in proportion to its turns). Image i belongs to UAV ``i % n_uavs``.
    """
    if n_uavs < 1 or n_images < 1:
        raise InputError("a static orbit needs at least one UAV and one image")
    starts = start_azimuths_rad or [math.pi * k for k in range(n_uavs)]
    per_uav = [len(range(k, n_images, n_uavs)) for k in range(n_uavs)]
    turns = ring_turns(plan, n_uavs)
    ends = np.cumsum(turns)
    c = np.asarray(plan.center_m, float)
    out = []
    for i in range(n_images):
        k, j = i % n_uavs, i // n_uavs
        n_k = max(1, per_uav[k])
        s = (j + 0.5) * float(ends[-1]) / n_k  # position along the UAV's path, in turns
        ring = min(plan.n_rings - 1, int(np.searchsorted(ends, s, side="right")))
        s_ring = s - (float(ends[ring - 1]) if ring else 0.0)
        theta = starts[k] + 2 * math.pi * revolutions * (s_ring - 0.5 * float(ends[-1]) / n_k)
        pos = plan.position_m(k, ring, theta)
        out.append(OrbitView(k, j, ring, float(theta % (2 * math.pi)), tuple(float(v) for v in pos),  # type: ignore[arg-type]
                             yaw_towards(pos, c)))
    return out
