"""Two UAVs: distinct regions, Δz, separation along the sampled paths, feasibility, geofence, slow orbit."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as hs

from n3dr.planning import synthetic as syn
from n3dr.planning.assignment import UavState, plan_paths
from n3dr.planning.coverage import CoverageInput
from n3dr.planning.errors import PlanningError
from n3dr.planning.policies import decide, opposing_starts
from n3dr.planning.waypoints import (
    Trajectory,
    max_rates,
    min_pairwise_distance,
    path_to_azimuth,
    sample_trajectory,
    time_grid,
)

FINE_DT_S = 0.01  # 5x finer than the planner's own check, so the test re-checks independently


def _resample(plan, settings, centroid):
    """Sample a plan's trajectories at FINE_DT_S (plus 20 s of slow orbit)."""
    lim = settings.limits
    fine = type(lim)(**{**lim.__dict__, "sample_dt_s": FINE_DT_S})
    times = time_grid(list(plan.trajectories), fine, tail_s=20.0)
    return times, [sample_trajectory(tr, times, settings.geom, centroid, fine) for tr in plan.trajectories]


def _state(g, i, az):
    p = g.orbit_point(az, g.uav_altitude_m(i))
    return UavState(i, tuple(p), float(np.arctan2(-p[1], -p[0])))


def test_crossing_paths_are_avoided_along_the_whole_path(make_settings):
    s = make_settings(mission__regions=8)
    g, lim, c = s.geom, s.limits, np.array([0.0, 0.0, 0.2])
    w = g.sector_rad
    # UAV 0 in region 0 must reach region 3, UAV 1 in region 2 must reach region 1: the shorter
    # ways cross, although both endpoints are > 0.7 m apart
    states = [_state(g, 0, 0.5 * w), _state(g, 1, 2.5 * w)]
    naive = [
        Trajectory(st.position_m, st.yaw_rad, tuple(path_to_azimuth(np.asarray(st.position_m), st.yaw_rad, float(g.region_center_azimuth(k)), g.uav_altitude_m(st.uav), d, g, c, lim)), 0.0, 0.0, 0.0, 0.0)
        for st, k, d in zip(states, (3, 1), (+1, -1), strict=True)
    ]
    times = time_grid(naive, lim)
    d_naive = min_pairwise_distance([sample_trajectory(t, times, g, c, lim)[0] for t in naive])
    assert d_naive.min() < 0.2  # they would collide (Δz = 0.1 m only)
    plan = plan_paths(states, (3, 1), g, c, lim)
    assert plan is not None
    times, sampled = _resample(plan, s, c)
    d = min_pairwise_distance([p for p, _ in sampled])
    assert d.min() >= lim.min_separation_m - 1e-3  # 1 mm: linear interpolation between 10 ms samples
    # the goals are the regions' centres, at each UAV's own altitude
    for st, k, tr in zip(states, (3, 1), plan.trajectories, strict=True):
        goal = np.asarray(tr.goal.position_m)
        assert np.mod(np.arctan2(goal[1], goal[0]), 2 * np.pi) == pytest.approx(float(g.region_center_azimuth(k)) % (2 * np.pi), abs=1e-9)
        assert goal[2] == pytest.approx(1.0 + 0.1 * st.uav, abs=1e-12)


@pytest.mark.parametrize("regions", [2, 4, 6, 8])
def test_two_uavs_get_distinct_regions_and_keep_separation(make_settings, cylinder, regions):
    pts, nrm = cylinder
    rng = np.random.default_rng(regions)
    # τ at 90 % of a complete region (~4000/R points): any removed sector >= 0.5 rad leaves a region short
    s = make_settings(mission__regions=regions, mission__tau_coverage=int(0.9 * 4000 / regions))
    g, lim = s.geom, s.limits
    planned = 0
    for trial in range(6):
        # a random missing sector and random (but separated) start azimuths
        a = rng.uniform(0, 2 * np.pi)
        p, _ = syn.remove_sector(pts, nrm, (0, 0, 0), a, a + rng.uniform(0.5, 2.0))
        a0 = rng.uniform(0, 2 * np.pi)
        a1 = a0 + rng.uniform(0.8, 2 * np.pi - 0.8)
        states = [_state(g, 0, a0), _state(g, 1, a1)]
        d = decide(CoverageInput(p), states, s)
        if d.terminate:
            continue
        regions_chosen = [wp.region for wp in d.plans]
        assert len(set(regions_chosen)) == 2, (trial, regions_chosen)
        assert regions_chosen[0] == int(np.argmin([r.score for r in d.regions])) or regions_chosen[1] == int(np.argmin([r.score for r in d.regions]))
        planned += 1
        plan = plan_paths(states, tuple(regions_chosen), g, np.asarray(d.centroid_m), lim)
        times, sampled = _resample(plan, s, np.asarray(d.centroid_m))
        dist = min_pairwise_distance([q for q, _ in sampled])
        assert dist.min() >= lim.min_separation_m - 1e-3
        for q, yaw in sampled:
            v, wr = max_rates(q, yaw, times)
            assert v <= lim.max_speed_mps * 1.001 and wr <= lim.max_yaw_rate_radps * 1.001  # feasible
            assert (q >= np.asarray(lim.geofence_min_m)).all() and (q <= np.asarray(lim.geofence_max_m)).all()
        for wp in d.plans:  # Δz: UAV 1 flies 10 cm above UAV 0
            assert wp.position_m[2] == pytest.approx(1.0 + 0.1 * wp.uav, abs=1e-12)
    assert planned == 6  # every trial leaves a region below τ, so the checks above did run


def test_opposing_starts(make_settings):
    s = make_settings(mission__regions=4)
    a, b = opposing_starts(s.geom, 2)
    az = [np.arctan2(p.position_m[1], p.position_m[0]) for p in (a, b)]
    assert abs(abs(np.mod(az[1] - az[0], 2 * np.pi)) - np.pi) < 1e-12
    assert b.position_m[2] - a.position_m[2] == pytest.approx(0.1)


def test_slow_orbit_stays_in_the_region_and_separated(make_settings, cylinder):
    pts, nrm = cylinder
    s = make_settings(mission__regions=8)
    g = s.geom
    p, _ = syn.remove_sector(pts, nrm, (0, 0, 0), 0.0, 2 * g.sector_rad)  # regions 0 and 1 missing
    states = [_state(g, 0, 4.5 * g.sector_rad), _state(g, 1, 6.5 * g.sector_rad)]
    d = decide(CoverageInput(p), states, s)
    assert sorted(wp.region for wp in d.plans) == [0, 1]  # adjacent regions, 45 deg apart
    for wp in d.plans:
        assert wp.slow_orbit, "a waiting UAV slow-orbits"
        centre = float(g.region_center_azimuth(wp.region))
        for w in wp.slow_orbit:
            az = np.arctan2(w.position_m[1], w.position_m[0])
            off = (az - centre + np.pi) % (2 * np.pi) - np.pi
            assert abs(off) < 0.5 * g.sector_rad  # inside its own region
            assert np.hypot(*w.position_m[:2]) == pytest.approx(g.radius_m, abs=1e-9)  # on the orbit
    # extremes of the two slow orbits facing each other keep the separation
    a, b = d.plans
    closest = min(np.linalg.norm(np.subtract(u.position_m, v.position_m)) for u in a.slow_orbit for v in b.slow_orbit)
    assert closest >= s.limits.min_separation_m


def test_orbit_outside_the_geofence_is_a_planning_error(make_settings, cylinder):
    pts, _ = cylinder
    s = make_settings(mission__regions=4, mission__orbit_radius_m=2.5)
    with pytest.raises(PlanningError, match="geofence"):
        decide(CoverageInput(pts[:100]), opposing_starts(s.geom, 2), s)


def test_too_small_an_orbit_for_the_separation_is_a_planning_error(make_settings, cylinder):
    pts, _ = cylinder
    s = make_settings(mission__regions=4, mission__orbit_radius_m=0.2, planning__min_separation_m=0.5)
    with pytest.raises(PlanningError, match="separation"):
        decide(CoverageInput(pts[:100]), opposing_starts(s.geom, 2), s)


def test_uavs_on_the_floor_climb_into_the_fence_then_stay_inside(make_settings, cylinder):
    pts, nrm = cylinder
    s = make_settings(mission__regions=4)
    p, _ = syn.remove_sector(pts, nrm, (0, 0, 0), 0.0, np.pi / 2)
    floor = [UavState(0, (-1.0, 0.0, 0.0), 0.0), UavState(1, (1.0, 0.0, 0.0), np.pi)]  # the default take-off spots
    d = decide(CoverageInput(p), floor, s)
    assert 0 in [wp.region for wp in d.plans]
    lo, hi = np.asarray(s.limits.geofence_min_m), np.asarray(s.limits.geofence_max_m)
    for wp in d.plans:
        first = np.asarray(wp.path[0].position_m)
        assert first[2] == pytest.approx(1.0 + 0.1 * wp.uav)  # straight up/over onto the orbit first
        for w in wp.path:
            assert (np.asarray(w.position_m) >= lo).all() and (np.asarray(w.position_m) <= hi).all()


@settings(max_examples=30, deadline=None, derandomize=True)
@given(
    regions=hs.sampled_from([2, 4, 6, 8]),
    a0=hs.floats(0.0, 2 * np.pi),
    gap=hs.floats(0.6, 2 * np.pi - 0.6),
    t0=hs.integers(0, 7),
    t1=hs.integers(0, 7),
)
def test_any_returned_plan_is_separated_feasible_and_fenced(regions, a0, gap, t0, t1):
    from n3dr.config import load_config
    from n3dr.planning.policies import settings_from_config

    s = settings_from_config(load_config(overrides={"mission.regions": regions}))
    g, lim, c = s.geom, s.limits, np.array([0.0, 0.0, 0.2])
    k0, k1 = t0 % regions, t1 % regions
    if k0 == k1:
        k1 = (k1 + 1) % regions
    states = [_state(g, 0, a0), _state(g, 1, a0 + gap)]
    plan = plan_paths(states, (k0, k1), g, c, lim)
    # with a 1 m orbit, 0.5 m separation and distinct regions a safe plan always exists
    assert plan is not None
    times, sampled = _resample(plan, s, c)
    d0 = np.linalg.norm(np.subtract(states[0].position_m, states[1].position_m))
    d = min_pairwise_distance([q for q, _ in sampled])
    assert d.min() >= min(lim.min_separation_m, d0) - 1e-3
    for q, yaw in sampled:
        v, w = max_rates(q, yaw, times)
        assert v <= lim.max_speed_mps * 1.001 and w <= lim.max_yaw_rate_radps * 1.001
