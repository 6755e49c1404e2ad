"""Multi-UAV region assignment with paths that stay separated all the way.

Each UAV gets a distinct region. Candidate assignments (ordered tuples, one region per UAV)
come ranked from the policy; for each, :func:`plan_paths` tries both directions around the
circle for every UAV and three timings (all at once, or one UAV holding until the other has
arrived), samples the resulting trajectories — including the slow orbits that follow — on a
common time grid, and keeps the shortest one that (a) keeps every pair of UAVs at least
``min_separation_m`` apart at every sample (or, when they start closer, never closer than at
the start and apart at the end), (b) stays inside the geofence (a UAV starting below it, on the floor, may climb in to its
first waypoint), and (c) respects the speed and
yaw-rate limits (true by construction of the waypoint durations, re-checked on the samples).
The first candidate with such a plan wins (:func:`assign`).
"""

from __future__ import annotations

import itertools
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np

from n3dr.planning.coverage import OrbitGeometry, region_of_azimuth
from n3dr.planning.errors import PlanningError
from n3dr.planning.waypoints import (
    Limits,
    Trajectory,
    Waypoint,
    arc_delta,
    inside_geofence,
    max_rates,
    min_pairwise_distance,
    orbit_azimuth,
    path_to_azimuth,
    sample_trajectory,
    slow_orbit_amplitude,
    slow_orbit_waypoints,
    time_grid,
)

_TAIL_S = 6.0  # waiting time simulated after the last arrival (covers slow-orbit extremes)


@dataclass(frozen=True)
class UavState:
    """Where a UAV is now. ``uav`` is its index (UAV i flies at altitude_m + i·Δz)."""

    uav: int
    position_m: tuple[float, float, float]
    yaw_rad: float = 0.0


@dataclass(frozen=True)
class SafePlan:
    """A checked plan: per UAV (in ``states`` order) its region, trajectory and slow orbit."""

    regions: tuple[int, ...]
    trajectories: tuple[Trajectory, ...]
    slow_orbits: tuple[tuple[Waypoint, ...], ...]
    min_separation_m: float
    max_speed_mps: float
    max_yaw_rate_radps: float
    rings: tuple[int, ...] = ()
    """The ring of the orbit plan each UAV flies to (empty: ring 0 for all)."""


def current_region(state: UavState, geom: OrbitGeometry) -> int:
    """Region the UAV is in now (by its azimuth about the orbit centre)."""
    return int(region_of_azimuth(orbit_azimuth(np.asarray(state.position_m), geom), geom.regions, geom.offset_rad))


def travel_m(state: UavState, k: int, geom: OrbitGeometry, ring: int | None = None) -> float:
    """Distance (m) flown to region ``k``: onto the orbit (on ring ``ring``: up or down to it; None:
    the UAV's first altitude), then the shorter way along the arc."""
    p = np.asarray(state.position_m, dtype=float)
    a0 = orbit_azimuth(p, geom)
    z = geom.uav_altitude_m(state.uav) if ring is None else geom.cell_altitude_m(state.uav, ring)
    entry = geom.orbit_point(a0, z)
    a1 = float(geom.region_center_azimuth(k))
    arc = min(abs(arc_delta(a0, a1, +1)), abs(arc_delta(a0, a1, -1))) * geom.radius_m
    return float(np.linalg.norm(entry - p)) + arc


def _fence_ok(tr: Trajectory, pos: np.ndarray, times: np.ndarray, limits: Limits) -> bool:
    """Every sample inside the geofence — except, for a UAV that starts outside it (on the
    floor below the fence), the climb to its first waypoint."""
    inside = inside_geofence(pos, limits)
    if not inside_geofence(np.asarray([tr.start_m]), limits)[0] and tr.waypoints:
        if not inside_geofence(np.asarray([tr.waypoints[0].position_m]), limits)[0]:
            return False
        inside |= times <= tr.delay_s + tr.waypoints[0].duration_s
    return bool(inside.all())


def _separation_ok(d: np.ndarray, sep: float) -> bool:
    if not np.isfinite(d).any():
        return True
    floor = min(sep, float(d[0])) - 1e-9
    return bool((d >= floor).all() and d[-1] >= sep - 1e-9)


def plan_paths(states: list[UavState], regions: tuple[int, ...], geom: OrbitGeometry, centroid_m: np.ndarray, limits: Limits,
               holds: np.ndarray | None = None, rings: tuple[int, ...] | None = None) -> SafePlan | None:
    """The shortest safe plan that sends UAV ``states[i]`` to region ``regions[i]``, or None.

    Each UAV holds (and slow-orbits) at its region's centre, or at ``holds[i, k]`` ((U, R)
    azimuth, rad, UAV ``states[i]``; (U, R, J) with ``rings``: ``holds[i, k, rings[i]]``) where that
    is finite (the middle of the region's largest hole between captures). With ``rings`` UAV
    ``states[i]`` flies to ring ``rings[i]`` of the orbit plan (its first move climbs or descends
    to it at its own azimuth); without, every UAV stays at its first altitude."""
    u = len(states)

    def hold_at(i: int, k: int) -> float:
        h = np.nan if holds is None else (holds[i, k] if rings is None else holds[i, k, rings[i]])
        return float(h) if np.isfinite(h) else float(geom.region_center_azimuth(k))

    hold = [hold_at(i, k) for i, k in enumerate(regions)]
    zs = [geom.uav_altitude_m(s.uav) if rings is None else geom.cell_altitude_m(s.uav, rings[i]) for i, s in enumerate(states)]
    amps = slow_orbit_amplitude(geom, hold, zs, limits)
    timings: list[tuple[int, ...] | None] = [None] + list(itertools.permutations(range(u))) if u > 1 else [None]
    best: tuple[tuple[float, float, int], SafePlan] | None = None
    option = 0
    for dirs in itertools.product((1, -1), repeat=u):
        paths = [
            path_to_azimuth(np.asarray(s.position_m), s.yaw_rad, hold[i], zs[i], dirs[i], geom, centroid_m, limits)
            for i, s in enumerate(states)
        ]
        for order in timings:
            option += 1
            delays = [0.0] * u
            if order is not None:
                t = 0.0
                for i in order:
                    delays[i] = t
                    t += sum(w.duration_s for w in paths[i])
            trajs = [
                Trajectory(tuple(map(float, s.position_m)), float(s.yaw_rad), tuple(paths[i]), delays[i], hold[i], zs[i], amps[i])
                for i, s in enumerate(states)
            ]
            times = time_grid(trajs, limits, tail_s=_TAIL_S)
            sampled = [sample_trajectory(tr, times, geom, centroid_m, limits) for tr in trajs]
            pos = [p for p, _ in sampled]
            if not all(_fence_ok(tr, p, times, limits) for tr, p in zip(trajs, pos, strict=True)):
                continue
            d = min_pairwise_distance(pos)
            if u > 1 and not _separation_ok(d, limits.min_separation_m):
                continue
            rates = [max_rates(p, y, times) for p, y in sampled]
            v_max = max(r[0] for r in rates)
            w_max = max(r[1] for r in rates)
            if v_max > limits.max_speed_mps * (1 + 1e-6) or w_max > limits.max_yaw_rate_radps * (1 + 1e-6):
                continue
            key = (sum(tr.length_m for tr in trajs), max(tr.duration_s for tr in trajs), option)
            if best is None or key < best[0]:
                slow = tuple(tuple(slow_orbit_waypoints(geom, hold[i], amps[i], zs[i], centroid_m, limits)) for i in range(u))
                best = (
                    key,
                    SafePlan(tuple(regions), tuple(trajs), slow, float(d.min()) if u > 1 else float("inf"), v_max, w_max,
                             tuple(rings) if rings is not None else ()),
                )
    return best[1] if best else None


def assign(states: list[UavState], candidates: Iterable[tuple[Any, ...]], geom: OrbitGeometry, centroid_m: np.ndarray, limits: Limits,
           max_candidates: int = 400, holds: np.ndarray | None = None) -> SafePlan:
    """The first candidate assignment (in the given order) that has a safe plan (``holds``: :func:`plan_paths`).

    A candidate is a tuple of regions (one per UAV, every UAV at its first altitude) or of
    ``(region, ring)`` cells (:func:`ranked_cells`; ``holds`` then (U, R, J)); regions are distinct.

    Raises :class:`PlanningError` when none of the first ``max_candidates`` has one (e.g. the
    orbit is outside the geofence, or too small for the separation).
    """
    for n, cand in enumerate(candidates):
        if n >= max_candidates:
            break
        if cand and isinstance(cand[0], tuple):  # (region, ring) cells
            regions, rings = tuple(int(c[0]) for c in cand), tuple(int(c[1]) for c in cand)
        else:
            regions, rings = tuple(int(c) for c in cand), None
        if len(set(regions)) != len(regions):
            continue
        plan = plan_paths(states, regions, geom, centroid_m, limits, holds, rings)
        if plan is not None:
            return plan
    fence_ok = all(
        inside_geofence(np.stack([geom.orbit_point(a, geom.uav_altitude_m(s.uav)) for a in np.linspace(0, 2 * np.pi, 73)]), limits).all()
        for s in states
    )
    if not fence_ok:
        raise PlanningError(
            f"the orbit (radius {geom.radius_m} m at {geom.altitude_m} m) leaves the geofence {limits.geofence_min_m}..{limits.geofence_max_m}",
            hint="shrink mission.orbit_radius_m or widen planning.geofence_*",
        )
    raise PlanningError(
        f"no safe assignment of {len(states)} UAV(s) to {geom.regions} regions keeps {limits.min_separation_m} m separation within the limits",
        hint="use fewer regions, a larger orbit radius or a smaller planning.min_separation_m",
    )


def ranked_tuples(priority: np.ndarray, states: list[UavState], geom: OrbitGeometry) -> list[tuple[int, ...]]:
    """Ordered region tuples (one distinct region per UAV), best first.

    ``priority`` (R,) ranks regions (lower is more urgent, e.g. the score S_k), or (U, R) ranks
    each UAV in each region (what that UAV can add there). Tuples are ordered by the sorted
    priorities of their (UAV, region) pairs (the U most urgent first; equal scores tie), then by
    total travel, then lexicographically — so the result is deterministic.
    """
    r = geom.regions
    u = len(states)
    pr = np.broadcast_to(np.asarray(priority, dtype=float), (u, r))
    tuples = list(itertools.permutations(range(r), u))
    trav = {(i, k): travel_m(s, k, geom) for i, s in enumerate(states) for k in range(r)}
    return sorted(tuples, key=lambda t: (sorted(float(pr[i, k]) for i, k in enumerate(t)),
                                         round(sum(trav[(i, k)] for i, k in enumerate(t)), 9), t))


def ranked_cells(priority: np.ndarray, states: list[UavState], geom: OrbitGeometry) -> list[tuple[tuple[int, int], ...]]:
    """Ordered ``(region, ring)`` cell tuples for an orbit plan with J rings, best first.

    ``priority`` (U, R, J) ranks each UAV in each cell (lower is more urgent). Every UAV gets a
    distinct region (two UAVs never share an azimuth sector, whatever their rings: the upper one's
    downwash and the lower one's view); the rings are free. Ordered as :func:`ranked_tuples`: by the
    sorted priorities, then the total travel (climbs and descents to the rings included), then
    lexicographically.
    """
    pr = np.asarray(priority, dtype=float)
    u, r, rings = pr.shape
    trav = {(i, k, j): travel_m(s, k, geom, j) for i, s in enumerate(states) for k in range(r) for j in range(rings)}
    tuples = [tuple(zip(ks, js, strict=True)) for ks in itertools.permutations(range(r), u)
              for js in itertools.product(range(rings), repeat=u)]
    return sorted(tuples, key=lambda t: (sorted(float(pr[i, k, j]) for i, (k, j) in enumerate(t)),
                                         round(sum(trav[(i, k, j)] for i, (k, j) in enumerate(t)), 9), t))
