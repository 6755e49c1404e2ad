"""The stall rule (n3dr/planning/stall.py): a cell flown without progress is given up, and only then.

The scene: one UAV, a synthetic cylinder whose regions 0–2 were photographed all around (36
images) and region 3 only at its start (3 images): regions 0–2 read covered, region 3 not
(f_3 = 0.52, a_3 = 0.41). The session-27 failure it stands for: tall, seed 0, f_3 = 0.941 for 40
decisions while UAV 1 slow-orbited region 3, mission to the time limit.
"""

from __future__ import annotations

import numpy as np
import pytest

from n3dr.planning import synthetic as syn
from n3dr.planning.adapter import CoverageManager
from n3dr.planning.assignment import UavState
from n3dr.planning.coverage import CoverageInput
from n3dr.planning.policies import decide
from n3dr.planning.rings import ring_cells
from n3dr.planning.stall import StallTracker, uav_cell

GEOM = {"mission__regions": 4, "mission__orbit_radius_m": 1.0, "mission__altitude_m": 0.3,
        "mission__object_centroid_m": [0.0, 0.0, 0.2]}


def _cams(a0: float, a1: float, n: int, z_m: float = 0.3) -> np.ndarray:
    a = np.linspace(a0 + 0.02, a1, n, endpoint=False)
    return np.stack([np.cos(a), np.sin(a), np.full(n, z_m)], axis=1)


@pytest.fixture(scope="module")
def scene():
    pts, nrm = syn.object_surface(12000, seed=3)
    cams = np.concatenate([_cams(0.0, 1.5 * np.pi, 36), _cams(1.5 * np.pi, 1.6 * np.pi, 3)])
    obs = syn.observed_points(pts, nrm, cams, max_incidence_deg=70.0)
    rng = np.random.default_rng(1)
    sel = obs & (rng.random(len(pts)) < 0.3)
    cloud = pts[sel] + rng.normal(0.0, 0.003, (int(sel.sum()), 3))
    return CoverageInput(cloud, camera_centers_m=cams, capture_centers_m=cams)


def _at(azimuth_rad: float) -> UavState:
    return UavState(0, (float(np.cos(azimuth_rad)), float(np.sin(azimuth_rad)), 0.3), azimuth_rad + np.pi)


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


IN_REGION_3 = 1.75 * np.pi


def test_the_scene_leaves_region_3_uncovered_and_given_up_counts_as_covered(make_settings, scene):
    s = make_settings(**GEOM)
    d = decide(scene, [_at(IN_REGION_3)], s)
    assert [r.covered for r in d.regions] == [True, True, True, False] and not d.terminate
    assert d.plans[0].region == 3 and 0.4 < d.regions[3].seen < 0.6
    g = decide(scene, [_at(IN_REGION_3)], s, given_up=frozenset({(3, 0)}))
    assert g.terminate and [r.given_up for r in g.regions] == [False, False, False, True]
    assert g.to_record()["given_up"] == [False, False, False, True]
    # the static orbit flies its laps whatever the stall rule says
    st = decide(scene, [_at(IN_REGION_3)], s, policy="static", given_up=frozenset({(3, 0)}))
    assert not st.regions[3].covered and not st.regions[3].given_up


async def test_a_region_flown_without_progress_is_given_up_after_k_decisions_and_t_seconds(make_settings, scene):
    s = make_settings(**GEOM)  # defaults: 8 decisions and 20 s
    assert (s.stall_decisions, s.stall_s) == (8, 20.0)
    clock, records = Clock(), []
    mgr = CoverageManager(s, record=records.append, clock=clock)
    mgr.update_uav(_at(IN_REGION_3))
    outcomes = []
    for _ in range(12):
        d = await mgr.decide_now(scene)
        outcomes.append((d.terminate, [p.region for p in d.plans], list(mgr.newly_given_up)))
        if d.terminate:
            break
        clock.t += 3.0  # a decision every 3 s (the stalled mission's pace)
    # decisions 1-8: flown 0, 3, ..., 21 s; the 8th has 8 decisions and 21 s >= 20 s: given up
    assert [o[0] for o in outcomes] == [False] * 7 + [True], outcomes
    assert all(o[1] == [3] for o in outcomes[:7])
    (g,) = outcomes[-1][2]
    assert (g.region, g.ring, g.decisions) == (3, 0, 8) and g.flown_s == pytest.approx(21.0)
    assert g.seen == pytest.approx(scene_seen(s, scene), abs=1e-9) and g.arc < 1.0 and g.ratio == 1.0
    assert records[-1]["given_up"] == [False, False, False, True] and records[-1]["terminate"]
    assert "region 3 ring 0 given up after 8 decisions, 21 s flown" in g.describe()


def scene_seen(s, scene) -> float:
    return decide(scene, [_at(IN_REGION_3)], s).regions[3].seen


async def test_progress_or_flying_elsewhere_does_not_count(make_settings, scene):
    s = make_settings(**GEOM)
    # in transit (region 2) while sent to region 3: never flown there, never given up
    clock = Clock()
    mgr = CoverageManager(s, clock=clock)
    mgr.update_uav(_at(1.25 * np.pi))
    for _ in range(12):
        d = await mgr.decide_now(scene)
        assert not d.terminate and d.plans[0].region == 3
        clock.t += 3.0
    assert not mgr.stall.cells()
    # in region 3, and every decision's captures add a view of it: f_3 / a_3 rise, never given up
    clock = Clock()
    mgr = CoverageManager(s, clock=clock)
    mgr.update_uav(_at(IN_REGION_3))
    cams = scene.capture_centers_m
    for i in range(12):
        cams = np.concatenate([cams, _cams(1.6 * np.pi + 0.035 * i, 1.6 * np.pi + 0.035 * i + 0.01, 1)])
        d = await mgr.decide_now(CoverageInput(scene.points_m, camera_centers_m=scene.camera_centers_m, capture_centers_m=cams))
        assert not mgr.newly_given_up, i
        clock.t += 3.0
    assert not mgr.stall.cells()
    # turned off: the same stalled input flies on
    s0 = make_settings(**GEOM, planning__stall_decisions=0)
    clock = Clock()
    mgr = CoverageManager(s0, clock=clock)
    mgr.update_uav(_at(IN_REGION_3))
    for _ in range(12):
        assert not (await mgr.decide_now(scene)).terminate
        clock.t += 3.0


def test_seconds_count_only_while_flown_and_progress_restarts_the_streak(make_settings, scene):
    """The tracker on hand-made decisions: a pause outside the cell adds no seconds; a rise of f
    by one sample in 500 (0.002) restarts the count."""
    s = make_settings(**GEOM)
    base = decide(scene, [_at(IN_REGION_3)], s)
    tr = StallTracker(s.geom, min_decisions=3, min_s=10.0)
    inside, outside = {0: _at(IN_REGION_3).position_m}, {0: _at(1.25 * np.pi).position_m}
    assert tr.observe(base, inside, 0.0) == [] and tr.observe(base, inside, 4.0) == []
    assert tr.observe(base, outside, 60.0) == []  # away: the 56 s do not count
    assert tr.observe(base, inside, 64.0) == []  # 3 decisions, 4 s
    assert tr.observe(base, inside, 69.0) == []  # 4 decisions, 9 s
    import dataclasses

    better = dataclasses.replace(base, regions=tuple(dataclasses.replace(r, seen=r.seen + 0.003) if r.index == 3 else r
                                                     for r in base.regions))
    assert tr.observe(better, inside, 75.0) == []  # progress: a new streak (1 decision, 0 s)
    assert tr.observe(better, inside, 81.0) == []
    (g,) = tr.observe(better, inside, 86.0)  # 3 decisions, 11 s
    assert (g.region, g.decisions, g.flown_s) == (3, 3, pytest.approx(11.0))
    assert tr.cells() == frozenset({(3, 0)}) and tr.observe(better, inside, 90.0) == []
    # a cell without a single SfM point (S_3 = 0) is waiting for the SfM: never given up, and its
    # first points are progress (measured: gain gave a region up at score 0, 10 s before its points came)
    empty = dataclasses.replace(base, regions=tuple(dataclasses.replace(r, score=0.0) if r.index == 3 else r
                                                    for r in base.regions))
    tr = StallTracker(s.geom, min_decisions=3, min_s=10.0)
    assert all(tr.observe(empty, inside, t) == [] for t in (0.0, 10.0, 20.0, 30.0, 40.0))
    assert tr.observe(base, inside, 45.0) == [] and tr.observe(base, inside, 50.0) == []  # points came: a new streak
    (g,) = tr.observe(base, inside, 56.0)
    assert g.decisions == 3 and g.flown_s == pytest.approx(11.0) and g.ratio == 1.0


def test_cells_with_rings_given_up_are_covered_and_ranked_last(make_settings):
    from dataclasses import replace

    g = replace(make_settings(**GEOM).geom, ring_altitudes_m=(0.3, 0.7))  # two rings
    gone = np.zeros((2, 4), bool)
    gone[1, 2] = True
    cells = ring_cells(g, 1, np.full(4, 0.5), np.full(4, 0.5), None, None, np.array([0.0, 0.0, 0.2]),
                       view_min_fraction=0.95, view_max_gap_deg=24.0, given_up=gone)
    assert cells.covered[1, 2] and cells.covered.sum() == 1
    need = cells.need[0]  # (R, J) for the one UAV
    assert need[2, 1] >= 2.0 and (np.delete(need.ravel(), 2 * 2 + 1) < 1.0).all()
    assert [(c.ring, c.region) for c in cells.scores() if c.given_up] == [(1, 2)]
    # a UAV's cell: its azimuth's region, the ring nearest its altitude
    assert uav_cell((np.cos(IN_REGION_3), np.sin(IN_REGION_3), 0.68), 0, g) == (3, 1)
    assert uav_cell((np.cos(IN_REGION_3), np.sin(IN_REGION_3), 0.35), 0, g) == (3, 0)
