"""Pure flight geometry of the daemon: static-orbit legs, sections, the geofence clamp, capture spacing.

Moved here from the former ``n3dr/capture.py`` (the scripted static orbit is now the daemon's
``static`` policy). Positions are world-frame metres, yaw in radians about +z from +x.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from n3dr.geometry import yaw_towards
from n3dr.planning.orbit import static_spacing_rad  # noqa: F401  (the daemon's static capture spacing)

Waypoint4 = tuple[float, float, float, float]
"""``(x_m, y_m, z_m, yaw_rad)``."""


def section_of(position_m: tuple[float, float, float], center_m: tuple[float, float, float], sections: int,
               offset_rad: float = 0.0) -> int:
    """Index in [0, sections) of the angular section (azimuth about ``center_m``, from ``offset_rad``) holding ``position_m``."""
    az = (math.atan2(position_m[1] - center_m[1], position_m[0] - center_m[0]) - offset_rad) % (2 * math.pi)
    return min(int(az / (2 * math.pi / sections)), sections - 1)


def orbit_waypoints(center_m: tuple[float, float, float], radius_m: float, altitude_m: float, start_rad: float,
                    sweep_rad: float, step_rad: float) -> list[Waypoint4]:
    """Waypoints ``(x, y, z, yaw_rad)`` along an arc, each facing the centre. Returns ≥ 2 points."""
    n = max(2, int(math.ceil(abs(sweep_rad) / step_rad)) + 1)
    out = []
    for a in np.linspace(start_rad, start_rad + sweep_rad, n):
        p = (center_m[0] + radius_m * math.cos(a), center_m[1] + radius_m * math.sin(a), altitude_m)
        out.append((*p, yaw_towards(p, (center_m[0], center_m[1], altitude_m))))
    return out


def start_azimuth(start_m: tuple[float, float, float], center_m: tuple[float, float, float], uav: int) -> float:
    """Azimuth of a take-off spot about the orbit centre (UAV k at π·k when it sits on the axis)."""
    dx, dy = start_m[0] - center_m[0], start_m[1] - center_m[1]
    return math.atan2(dy, dx) if math.hypot(dx, dy) > 1e-6 else math.pi * uav


def clamp_to_fence(position_m: tuple[float, float, float], lo_m: tuple[float, float, float],
                   hi_m: tuple[float, float, float]) -> tuple[tuple[float, float, float], bool]:
    """``(clamped position, was_clamped)``: every setpoint is held inside the geofence box."""
    c = tuple(min(max(float(v), lo), hi) for v, lo, hi in zip(position_m, lo_m, hi_m, strict=True))
    return c, any(abs(a - b) > 1e-9 for a, b in zip(c, position_m, strict=True))  # type: ignore[return-value]


def moved_enough(last: tuple[tuple[float, float, float], float] | None, now: tuple[tuple[float, float, float], float],
                 radius_m: float, spacing_rad: float) -> bool:
    """Capture rule: true when the UAV moved ``radius·spacing`` or turned ``spacing`` since ``last`` (position, yaw)."""
    if last is None:
        return True
    (p0, y0), (p1, y1) = last, now
    if math.dist(p0, p1) >= radius_m * spacing_rad:
        return True
    return abs(math.atan2(math.sin(y1 - y0), math.cos(y1 - y0))) >= spacing_rad


def revisits(stored_m: list[tuple[float, float, float]], position_m: tuple[float, float, float], radius_m: float,
             spacing_rad: float) -> bool:
    """Novel-view rule: true when an image of ``stored_m`` (the recorder passes the UAV's own) lies
    closer than the capture arc ``radius·spacing`` (3D distance) to ``position_m``."""
    return any(math.dist(p, position_m) < radius_m * spacing_rad for p in stored_m)


def bootstrap_points(start_azimuth_rad: float, center_m: tuple[float, float, float], radius_m: float, altitude_m: float,
                     offset_m: float) -> list[Waypoint4]:
    """The two front-facing bootstrap poses: on the orbit at the start azimuth, then ``offset_m`` to the side (tangent)."""
    a = start_azimuth_rad
    p0 = (center_m[0] + radius_m * math.cos(a), center_m[1] + radius_m * math.sin(a), altitude_m)
    t = (-math.sin(a), math.cos(a))
    p1 = (p0[0] + offset_m * t[0], p0[1] + offset_m * t[1], altitude_m)
    c = (center_m[0], center_m[1], altitude_m)
    return [(*p0, yaw_towards(p0, c)), (*p1, yaw_towards(p1, c))]


def return_arc(position_m: tuple[float, float, float], center_m: tuple[float, float, float], radius_m: float,
               target_azimuth_rad: float, altitude_m: float, step_rad: float = math.radians(20)) -> list[Waypoint4]:
    """Waypoints from ``position_m`` onto the orbit and the shorter way along it to ``target_azimuth_rad``, facing the centre."""
    a0 = math.atan2(position_m[1] - center_m[1], position_m[0] - center_m[0])
    d = math.atan2(math.sin(target_azimuth_rad - a0), math.cos(target_azimuth_rad - a0))
    n = max(1, int(math.ceil(abs(d) / step_rad)))
    return orbit_waypoints(center_m, radius_m, altitude_m, a0, d, abs(d) / n if n else step_rad) if abs(d) > 1e-3 else \
        orbit_waypoints(center_m, radius_m, altitude_m, a0, 0.0, step_rad)[:1]


def next_capture_position(position_m: tuple[float, float, float], earlier_m: tuple[float, float, float],
                          center_m: tuple[float, float, float], radius_m: float, spacing_rad: float, *,
                          earlier_s: float | None = None, frame_interval_s: float | None = None,
                          min_move_m: float = 0.005) -> tuple[float, float, float] | None:
    """Where the capture rule (:func:`moved_enough`) stores the UAV's next image if it goes on along the
    orbit the way it came from ``earlier_m`` (``earlier_s`` seconds ago): at its distance from the
    centre and altitude, the azimuth advanced by the arc ``radius·spacing`` — or, when the camera's
    frames (one every ``frame_interval_s``) come further apart along the orbit, by the whole number
    of frame steps that first covers that arc. ``None`` when it hardly moved along the orbit since
    ``earlier_m`` (less than ``min_move_m`` of arc: hovering, climbing to the next ring)."""
    cx, cy = center_m[0], center_m[1]
    rho = math.hypot(position_m[0] - cx, position_m[1] - cy)
    if rho < 1e-6:
        return None
    a1 = math.atan2(position_m[1] - cy, position_m[0] - cx)
    a0 = math.atan2(earlier_m[1] - cy, earlier_m[0] - cx)
    d = math.atan2(math.sin(a1 - a0), math.cos(a1 - a0))
    if abs(d) * rho < min_move_m:
        return None
    arc = radius_m * spacing_rad
    if earlier_s and frame_interval_s:
        step = abs(d) * rho * frame_interval_s / earlier_s  # orbit arc between two frames
        arc = math.ceil(arc / step - 1e-9) * step
    a = a1 + math.copysign(arc / rho, d)
    return (cx + rho * math.cos(a), cy + rho * math.sin(a), position_m[2])


def run_ends(position_m: tuple[float, float, float], earlier_m: tuple[float, float, float] | None,
             center_m: tuple[float, float, float], radius_m: float, spacing_rad: float, *,
             stored_m: list[tuple[float, float, float]] | None = None,
             covered: Callable[[tuple[float, float, float]], bool] | None = None,
             earlier_s: float | None = None, frame_interval_s: float | None = None) -> bool:
    """The dynamic capture rule's *run end*, predicted: true when the UAV's next capture, if it goes
    on as it moved since ``earlier_m`` (:func:`next_capture_position`), would be skipped — it lands
    in a ``covered`` region or :func:`revisits` one of ``stored_m`` (the UAV's own images) — or when
    it hardly moves along the orbit (hovering, turning back): no new image is coming from it soon.
    ``earlier_m`` None (no motion known yet): false."""
    if earlier_m is None:
        return False
    nxt = next_capture_position(position_m, earlier_m, center_m, radius_m, spacing_rad, earlier_s=earlier_s,
                                frame_interval_s=frame_interval_s)
    if nxt is None:
        return True
    if covered is not None and covered(nxt):
        return True
    return stored_m is not None and revisits(stored_m, nxt, radius_m, spacing_rad)


def cloud_extent_xy(points_m: np.ndarray, center_m: tuple[float, float, float], r_m: float) -> tuple[tuple[float, float], tuple[float, float]] | None:
    """x/y extent (2nd–98th percentile) of the cloud's points within ``r_m`` of the orbit centre (the dashboard's map)."""
    p = np.asarray(points_m, float).reshape(-1, 3)
    p = p[np.linalg.norm(p - np.asarray(center_m), axis=1) < r_m]
    if len(p) < 10:
        return None
    lo, hi = np.percentile(p[:, :2], 2, axis=0), np.percentile(p[:, :2], 98, axis=0)
    return (float(lo[0]), float(lo[1])), (float(hi[0]), float(hi[1]))


def as_points(positions: list[tuple[float, float, float]]) -> np.ndarray:
    """(N, 3) float array of positions (N may be 0)."""
    return np.asarray(positions, dtype=float).reshape(-1, 3)
