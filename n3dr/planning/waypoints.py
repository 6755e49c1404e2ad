"""Waypoints and sampled trajectories on the orbit: yaw lock, Δz, feasibility, geofence, separation.

A UAV moves to its region *along the orbit circle* (never across it, over the object), at its
own altitude (UAV i flies at ``altitude_m + i·Δz``), with its yaw locked on the object
centroid. The path is a list of go-to :class:`Waypoint` s, each with a duration chosen so that
neither the speed limit nor the yaw-rate limit is exceeded (straight segments between
consecutive waypoints at most ``waypoint_spacing_rad`` apart in azimuth). While it waits for the
next decision a UAV slow-orbits inside its region (:func:`slow_orbit_waypoints`).

Trajectories are modelled as piecewise-linear in time between waypoints (the high-level
commander's go-to follows the same straight segments), followed by the slow orbit; the
separation check samples them on a common time grid (:func:`sample_trajectory`).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from n3dr.geometry import wrap_angle
from n3dr.planning.coverage import TWO_PI, OrbitGeometry

_MIN_SEGMENT_S = 0.1


@dataclass(frozen=True)
class Limits:
    """Kinematic limits and the flight volume."""

    max_speed_mps: float
    max_yaw_rate_radps: float
    geofence_min_m: tuple[float, float, float]
    geofence_max_m: tuple[float, float, float]
    min_separation_m: float
    waypoint_spacing_rad: float = 0.26
    sample_dt_s: float = 0.05
    slow_orbit_speed_mps: float = 0.08
    slow_orbit_fraction: float = 0.6


@dataclass(frozen=True)
class Waypoint:
    """One go-to: reach ``position_m`` with ``yaw_rad`` in ``duration_s`` from the previous one."""

    position_m: tuple[float, float, float]
    yaw_rad: float
    duration_s: float


@dataclass(frozen=True)
class Trajectory:
    """A UAV's planned motion: start pose, go-to waypoints, then a slow orbit about ``hold_azimuth_rad``.

    ``delay_s`` is a hold at the start before the first waypoint (used to sequence two UAVs).
    ``slow_amplitude_rad`` is the slow orbit's half-amplitude (0: hover).
    """

    start_m: tuple[float, float, float]
    start_yaw_rad: float
    waypoints: tuple[Waypoint, ...]
    delay_s: float
    hold_azimuth_rad: float
    hold_z_m: float
    slow_amplitude_rad: float

    @property
    def duration_s(self) -> float:
        return self.delay_s + sum(w.duration_s for w in self.waypoints)

    @property
    def length_m(self) -> float:
        pts = np.array([self.start_m] + [w.position_m for w in self.waypoints])
        return float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum()) if len(pts) > 1 else 0.0

    @property
    def goal(self) -> Waypoint:
        return self.waypoints[-1] if self.waypoints else Waypoint(self.start_m, self.start_yaw_rad, 0.0)


def yaw_facing(position_m: np.ndarray, centroid_m: np.ndarray) -> float:
    """ψ = atan2(y_obj − y_uav, x_obj − x_uav) (the paper's yaw lock)."""
    return float(np.arctan2(centroid_m[1] - position_m[1], centroid_m[0] - position_m[0]))


def segment_duration_s(p0: np.ndarray, yaw0: float, p1: np.ndarray, yaw1: float, limits: Limits) -> float:
    """Shortest duration of a straight go-to that respects the speed and yaw-rate limits."""
    dist = float(np.linalg.norm(np.asarray(p1, dtype=float) - np.asarray(p0, dtype=float)))
    dyaw = abs(float(wrap_angle(yaw1 - yaw0)))
    return max(dist / limits.max_speed_mps, dyaw / limits.max_yaw_rate_radps, _MIN_SEGMENT_S)


def orbit_azimuth(position_m: np.ndarray, geom: OrbitGeometry) -> float:
    """Azimuth (rad, [0, 2π)) of a position about the orbit centre."""
    d = np.asarray(position_m, dtype=float)[:2] - np.asarray(geom.center_m, dtype=float)[:2]
    return float(np.mod(np.arctan2(d[1], d[0]), TWO_PI))


def arc_delta(a_from: float, a_to: float, direction: int) -> float:
    """Signed azimuth change (rad) going from ``a_from`` to ``a_to`` counter-clockwise (+1) or clockwise (−1)."""
    ccw = float(np.mod(a_to - a_from, TWO_PI))
    if direction > 0:
        return ccw
    return -float(np.mod(TWO_PI - ccw, TWO_PI))


def _waypoints_along(points: list[np.ndarray], yaw0: float, start: np.ndarray, centroid_m: np.ndarray, limits: Limits) -> list[Waypoint]:
    out: list[Waypoint] = []
    prev, prev_yaw = start, yaw0
    for q in points:
        yaw = yaw_facing(q, centroid_m)
        dur = segment_duration_s(prev, prev_yaw, q, yaw, limits)
        out.append(Waypoint((float(q[0]), float(q[1]), float(q[2])), yaw, dur))
        prev, prev_yaw = q, yaw
    return out


def path_to_azimuth(
    start_m: np.ndarray,
    start_yaw_rad: float,
    target_azimuth_rad: float,
    z_m: float,
    direction: int,
    geom: OrbitGeometry,
    centroid_m: np.ndarray,
    limits: Limits,
) -> list[Waypoint]:
    """Go-to waypoints from a pose to the orbit point at ``target_azimuth_rad``, height ``z_m``.

    First (if the UAV is off the circle or at another height) a straight move to the orbit
    point at its own azimuth, then steps along the arc in ``direction`` (+1 CCW, −1 CW), each at
    most ``waypoint_spacing_rad``. Every waypoint's yaw faces the centroid. A UAV already at
    the target gets one in-place yaw alignment (when needed) and nothing else.
    """
    start = np.asarray(start_m, dtype=float)
    a0 = orbit_azimuth(start, geom)
    pts: list[np.ndarray] = []
    entry = geom.orbit_point(a0, z_m)
    if np.linalg.norm(entry - start) > 1e-3:
        pts.append(entry)
    delta = arc_delta(a0, target_azimuth_rad, direction)
    if abs(delta) > 1e-6:
        n = max(1, int(np.ceil(abs(delta) / limits.waypoint_spacing_rad)))
        pts.extend(geom.orbit_point(a0 + delta * (i + 1) / n, z_m) for i in range(n))
    if not pts:
        yaw = yaw_facing(start, centroid_m)
        if abs(float(wrap_angle(yaw - start_yaw_rad))) > 1e-3:
            pts.append(start.copy())
    return _waypoints_along(pts, start_yaw_rad, start, centroid_m, limits)


def slow_orbit_amplitude(geom: OrbitGeometry, hold_azimuths_rad: list[float], z_m: list[float], limits: Limits) -> list[float]:
    """Half-amplitude (rad) of each waiting UAV's slow orbit about its region centre.

    At most ``slow_orbit_fraction`` of the half-sector, and small enough that two UAVs at the
    extremes of their slow orbits still keep ``min_separation_m`` (with a 5 % margin).
    """
    half = 0.5 * geom.sector_rad * limits.slow_orbit_fraction
    amps = [half] * len(hold_azimuths_rad)
    sep = 1.05 * limits.min_separation_m
    for i in range(len(hold_azimuths_rad)):
        for j in range(len(hold_azimuths_rad)):
            if i == j:
                continue
            dz = abs(z_m[i] - z_m[j])
            chord = np.sqrt(max(sep * sep - dz * dz, 0.0))
            need = 2.0 * np.arcsin(min(chord / (2.0 * geom.radius_m), 1.0))
            gap = abs(float(wrap_angle(hold_azimuths_rad[i] - hold_azimuths_rad[j])))
            amps[i] = min(amps[i], max(0.0, 0.5 * (gap - need)))
    return amps


def slow_orbit_waypoints(geom: OrbitGeometry, azimuth_rad: float, amplitude_rad: float, z_m: float, centroid_m: np.ndarray, limits: Limits) -> list[Waypoint]:
    """One slow-orbit cycle inside a region: centre → +A → −A → centre, yaw on the centroid.

    Durations follow ``slow_orbit_speed_mps`` (and the yaw-rate limit). Empty when A = 0.
    """
    if amplitude_rad <= 1e-6:
        return []
    slow = replace(limits, max_speed_mps=min(limits.slow_orbit_speed_mps, limits.max_speed_mps))
    n = max(1, int(np.ceil(amplitude_rad / limits.waypoint_spacing_rad)))
    steps = [amplitude_rad * (i + 1) / n for i in range(n)]
    az = steps + [amplitude_rad - s for s in steps] + [-s for s in steps] + [-amplitude_rad + s for s in steps]
    pts = [geom.orbit_point(azimuth_rad + a, z_m) for a in az]
    start = geom.orbit_point(azimuth_rad, z_m)
    return _waypoints_along(pts, yaw_facing(start, centroid_m), start, centroid_m, slow)


def sample_trajectory(traj: Trajectory, times_s: np.ndarray, geom: OrbitGeometry, centroid_m: np.ndarray, limits: Limits) -> tuple[np.ndarray, np.ndarray]:
    """Positions (T, 3) and yaws (T,) of ``traj`` at ``times_s`` (T,).

    Linear interpolation between waypoints (yaw along the shorter way); after the last one a
    sinusoidal slow orbit of half-amplitude ``slow_amplitude_rad`` whose peak speed is
    ``slow_orbit_speed_mps``.
    """
    t = np.asarray(times_s, dtype=float)
    knots_t = [0.0, traj.delay_s]
    knots_p = [np.asarray(traj.start_m, dtype=float)] * 2
    knots_y = [traj.start_yaw_rad] * 2
    for w in traj.waypoints:
        knots_t.append(knots_t[-1] + w.duration_s)
        knots_p.append(np.asarray(w.position_m, dtype=float))
        knots_y.append(knots_y[-1] + float(wrap_angle(w.yaw_rad - knots_y[-1])))
    kt, kp, ky = np.array(knots_t), np.array(knots_p), np.array(knots_y)
    pos = np.stack([np.interp(t, kt, kp[:, i]) for i in range(3)], axis=1)
    yaw = np.interp(t, kt, ky)
    after = t > kt[-1]
    if after.any() and traj.slow_amplitude_rad > 1e-6:
        omega = limits.slow_orbit_speed_mps / (geom.radius_m * traj.slow_amplitude_rad)
        omega = min(omega, limits.max_yaw_rate_radps / traj.slow_amplitude_rad)
        az = traj.hold_azimuth_rad + traj.slow_amplitude_rad * np.sin(omega * (t[after] - kt[-1]))
        c = geom.center_m
        pos[after] = np.stack([c[0] + geom.radius_m * np.cos(az), c[1] + geom.radius_m * np.sin(az), np.full(len(az), traj.hold_z_m)], axis=1)
        yaw[after] = np.arctan2(centroid_m[1] - pos[after, 1], centroid_m[0] - pos[after, 0])
    return pos, yaw


def time_grid(trajs: list[Trajectory], limits: Limits, tail_s: float = 0.0) -> np.ndarray:
    """Common sample times (T,) covering every trajectory plus ``tail_s`` of waiting."""
    horizon = max((tr.duration_s for tr in trajs), default=0.0) + tail_s
    n = int(np.ceil(horizon / limits.sample_dt_s)) + 1
    return np.linspace(0.0, max(horizon, limits.sample_dt_s), max(n, 2))


def min_pairwise_distance(positions: list[np.ndarray]) -> np.ndarray:
    """(T,) smallest distance between any two of the sampled paths [(T, 3), ...] (inf with < 2)."""
    if len(positions) < 2:
        return np.full(len(positions[0]) if positions else 0, np.inf)
    d = np.full(len(positions[0]), np.inf)
    for i in range(len(positions)):
        for j in range(i + 1, len(positions)):
            d = np.minimum(d, np.linalg.norm(positions[i] - positions[j], axis=1))
    return d


def inside_geofence(positions_m: np.ndarray, limits: Limits, tol_m: float = 1e-9) -> np.ndarray:
    """(T,) bool: the samples (T, 3) lie inside the geofence box."""
    lo = np.asarray(limits.geofence_min_m) - tol_m
    hi = np.asarray(limits.geofence_max_m) + tol_m
    p = np.asarray(positions_m, dtype=float)
    return ((p >= lo) & (p <= hi)).all(axis=1)


def max_rates(positions_m: np.ndarray, yaws_rad: np.ndarray, times_s: np.ndarray) -> tuple[float, float]:
    """Largest finite-difference speed (m/s) and yaw rate (rad/s) of a sampled path."""
    dt = np.diff(times_s)
    if len(dt) == 0:
        return 0.0, 0.0
    v = np.linalg.norm(np.diff(positions_m, axis=0), axis=1) / dt
    w = np.abs(np.asarray(wrap_angle(np.diff(yaws_rad)))) / dt
    return float(v.max()), float(w.max())
