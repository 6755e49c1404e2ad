"""The static baseline, the gain policy and its triangulation proxy."""

from __future__ import annotations

import numpy as np
import pytest

from n3dr.planning import synthetic as syn
from n3dr.planning.assignment import UavState
from n3dr.planning.coverage import CoverageInput
from n3dr.planning.direction_coverage import well_triangulated
from n3dr.planning.errors import PlanningError
from n3dr.planning.policies import decide, opposing_starts


def _state(g, i, az):
    p = g.orbit_point(az, g.uav_altitude_m(i))
    return UavState(i, tuple(p), float(np.arctan2(-p[1], -p[0])))


def test_static_advances_one_region_ccw_and_stops_after_a_lap(make_settings, cylinder):
    pts, nrm = cylinder
    p, _ = syn.remove_sector(pts, nrm, (0, 0, 0), 0.0, 1.0)
    s = make_settings(mission__regions=4, planning__policy="static")
    states = opposing_starts(s.geom, 2)  # UAV 0 in region 2, UAV 1 in region 0
    d = decide(CoverageInput(p), states, s)
    assert [wp.region for wp in d.plans] == [3, 1]  # ignores the scores: one region on, CCW
    assert not d.terminate
    # 1 lap shared by 2 UAVs over 4 regions = 2 steps each
    assert decide(CoverageInput(p), states, s, static_steps_done=1).terminate is False
    done = decide(CoverageInput(p), states, s, static_steps_done=2)
    assert done.terminate and done.plans == ()
    # two UAVs in one region would both step to the same next one: they get distinct regions
    g = s.geom
    same = [_state(g, 0, 0.2), _state(g, 1, 1.3)]  # both in region 0, 0.9 m apart
    d2 = decide(CoverageInput(p), same, s)
    assert len({wp.region for wp in d2.plans}) == 2


def test_unknown_policy_and_bad_states(make_settings, cylinder):
    pts, _ = cylinder
    s = make_settings(mission__regions=4)
    with pytest.raises(PlanningError, match="unknown policy"):
        decide(CoverageInput(pts), opposing_starts(s.geom, 1), s, policy="best")
    with pytest.raises(PlanningError, match="share"):
        decide(CoverageInput(pts), [UavState(0, (1, 0, 1)), UavState(0, (-1, 0, 1))], s)
    with pytest.raises(PlanningError, match="not a finite pose"):
        decide(CoverageInput(pts), [UavState(0, (np.nan, 0, 1))], s)
    s2 = make_settings(mission__regions=1)
    with pytest.raises(PlanningError, match="at least 2 regions"):
        decide(CoverageInput(pts), opposing_starts(s2.geom, 2), s2)


def test_triangulation_proxy_hand_checked():
    p = np.zeros((1, 3))
    n = np.array([[1.0, 0.0, 0.0]])
    kw = dict(max_incidence_deg=80.0, min_track=2, min_triangulation_deg=5.0)
    spread = np.array([[1.0, 0.2, 0.0], [1.0, -0.2, 0.0]])  # rays 2·atan(0.2) = 22.6 deg apart
    collinear = np.array([[1.0, 0.0, 0.0], [2.0, 0.0, 0.0]])  # 0 deg apart
    narrow = np.array([[1.0, 0.02, 0.0], [1.0, -0.02, 0.0]])  # 2.3 deg apart, below 5
    behind = np.array([[-1.0, 0.2, 0.0], [-1.0, -0.2, 0.0]])  # the surface faces away
    assert well_triangulated(p, n, spread, **kw).tolist() == [True]
    assert well_triangulated(p, n, collinear, **kw).tolist() == [False]
    assert well_triangulated(p, n, narrow, **kw).tolist() == [False]
    assert well_triangulated(p, n, behind, **kw).tolist() == [False]
    assert well_triangulated(p, n, spread, **{**kw, "min_track": 3}).tolist() == [False]  # track too short
    assert well_triangulated(p, n, None, **kw).tolist() == [True]  # no cameras: every point counts


def test_gain_finds_the_missing_sector_and_terminates_when_complete(make_settings, cylinder):
    pts, nrm = cylinder
    s = make_settings(mission__regions=6, planning__policy="gain")
    g = s.geom
    p, _ = syn.remove_sector(pts, nrm, (0, 0, 0), 4 * g.sector_rad, 5 * g.sector_rad)
    d = decide(CoverageInput(p), [_state(g, 0, 1.5 * g.sector_rad)], s)
    frac = [r.score for r in d.regions]
    assert not d.terminate and d.plans[0].region == 4
    # the complete regions have every observable direction bin covered; region 4 only the
    # bins near the pole that the remaining cap points reach
    assert min(frac[k] for k in (0, 1, 2, 3, 5)) >= 0.9 and frac[4] < 0.5
    full = decide(CoverageInput(pts), [_state(g, 0, 0.1)], s)
    assert full.terminate and full.plans == ()


def test_gain_prefers_the_nearer_of_two_equal_gaps_algorithm1_ties_the_same(make_settings, cylinder):
    pts, nrm = cylinder
    for policy in ("gain", "algorithm1"):
        s = make_settings(mission__regions=8, planning__policy=policy)
        g = s.geom
        p, n = syn.remove_sector(pts, nrm, (0, 0, 0), 1 * g.sector_rad, 2 * g.sector_rad)
        p, _ = syn.remove_sector(p, n, (0, 0, 0), 5 * g.sector_rad, 6 * g.sector_rad)
        d = decide(CoverageInput(p), [_state(g, 0, 4.2 * g.sector_rad)], s)
        assert d.plans[0].region == 5, policy  # 0.7 sectors away vs 3.3


def test_gain_with_cameras_counts_only_well_triangulated_points(make_settings, cylinder):
    pts, _ = cylinder
    s = make_settings(mission__regions=4, planning__policy="gain")
    g = s.geom
    # a dense fan of cameras over region 0's arc only: points elsewhere are not triangulated
    az = np.linspace(0.05, g.sector_rad - 0.05, 12)
    cams = np.stack([np.cos(az), np.sin(az), np.full(12, 1.0)], axis=1)
    d = decide(CoverageInput(pts, camera_centers_m=cams), [_state(g, 0, 2.5 * g.sector_rad)], s)
    frac = [r.score for r in d.regions]
    # regions 1 and 3 are partly seen at grazing angles (up to 80 deg incidence); the far side is not
    assert frac[0] >= 0.9 and frac[2] < 0.3 and max(frac[1], frac[3]) < 0.9
    assert d.plans[0].region == 2 and not d.terminate
    no_cams = decide(CoverageInput(pts), [_state(g, 0, 2.5 * g.sector_rad)], s)
    assert no_cams.terminate  # the same cloud without cameras counts as complete
