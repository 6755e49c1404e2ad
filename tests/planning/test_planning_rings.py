"""The (ring, region) cells of an orbit plan with several rings (``n3dr/planning/rings.py``).

A 0.9 m tall synthetic cylinder, an orbit plan with two rings (each looking at one half of it,
UAV i at +i·Δz), and capture positions placed by hand; an SfM stand-in triangulates what ≥ 2
cameras see. The geometry comes from an :class:`~n3dr.planning.orbit.OrbitPlan` through
``settings_from_config`` — the daemon's path — so "the commanded altitude" is
``OrbitPlan.altitude_m(uav, ring)`` itself."""

from __future__ import annotations

import asyncio
import dataclasses

import numpy as np
import pytest

from n3dr.config import load_config
from n3dr.planning import synthetic as syn
from n3dr.planning.coverage import CoverageInput
from n3dr.planning.orbit import OrbitPlan
from n3dr.planning.policies import decide, opposing_starts, settings_from_config
from n3dr.planning.view_coverage import capture_rings

RINGS = (0.225, 0.675)
CENTRE = (0.0, 0.0, 0.45)


def _plan(rings=RINGS) -> OrbitPlan:
    return OrbitPlan(center_m=CENTRE, radius_m=1.0, ring_altitudes_m=tuple(rings), object_radius_m=0.47,
                     object_size_m=(0.3, 0.3, 0.9), source="config", delta_z_m=0.1)


def _settings(rings=RINGS, **overrides):
    cfg = load_config(overrides={"mission.regions": 4, "mission.object_centroid_m": list(CENTRE), **overrides})
    return settings_from_config(cfg, _plan(rings))


@pytest.fixture(scope="module")
def tall():
    return syn.object_surface(16000, height_m=0.9, seed=5)


def _ring(z_m: float, step_deg: float = 6.0, phase_deg: float = 1.0) -> np.ndarray:
    a = np.deg2rad(np.arange(phase_deg, 360.0, step_deg))
    return np.stack([np.cos(a), np.sin(a), np.full(len(a), z_m)], axis=1)


def _sfm(surface, cams: np.ndarray, seed: int) -> np.ndarray:
    """Points ≥ 2 cameras see within 70°, 30 % of them, 3 mm noise."""
    pts, nrm = surface
    rng = np.random.default_rng(seed)
    sel = syn.observed_points(pts, nrm, cams, max_incidence_deg=70.0) & (rng.random(len(pts)) < 0.3)
    return pts[sel] + rng.normal(0.0, 0.003, (int(sel.sum()), 3))


def _flown(rings_flown: list[int], *, shift: float = 0.0) -> tuple[np.ndarray, tuple[int, ...]]:
    """Both UAVs all around the given rings (UAV 1 Δz higher), one image every 6 degrees each."""
    plan = _plan()
    cams, uavs = [], []
    for j in rings_flown:
        for u in (0, 1):
            c = _ring(plan.altitude_m(u, j), phase_deg=1.0 + 3.0 * u + shift)
            cams.append(c)
            uavs += [u] * len(c)
    return np.concatenate(cams), tuple(uavs)


def test_captures_belong_to_the_ring_of_their_uav_nearest_their_height() -> None:
    g = _settings().geom
    assert g.n_rings == 2 and [g.cell_altitude_m(1, j) for j in (0, 1)] == pytest.approx([0.325, 0.775])
    # UAV 1 on ring 0 (0.325 m) and UAV 0 on ring 1 (0.675 m): 0.33 and 0.66 m are 3 cm apart in
    # height but on different rings; without the UAVs, the heights' 1-D k-means from the ring altitudes
    cams = np.array([[1.0, 0.0, 0.33], [1.0, 0.0, 0.66], [1.0, 0.0, 0.76], [1.0, 0.0, 0.30]])
    assert capture_rings(cams, g, np.array([1, 0, 1, 0])).tolist() == [0, 1, 1, 0]
    assert capture_rings(cams[[0, 2, 3]], g).tolist() == [0, 1, 0]
    assert capture_rings(cams, _settings(rings=(0.225,)).geom, np.array([1, 0, 1, 0])).tolist() == [0, 0, 0, 0]
    assert [g.ring_of_altitude(1, z) for z in (0.33, 0.6, 0.8)] == [0, 1, 1]


def test_an_unflown_upper_ring_is_flagged_and_chosen(tall) -> None:
    """Both UAVs flew ring 0 all around. The one-ring rule (the planner before rings) sees the whole
    hull faced from below and stops "covered"; with the plan's two rings every ring-1 cell's arc is
    unflown, so it is still to photograph, both UAVs are sent there (distinct regions) and each plan's goal is at
    ``OrbitPlan.altitude_m(uav, 1)``, reached by a climb at the UAV's own azimuth first."""
    cams, uavs = _flown([0])
    inp = CoverageInput(_sfm(tall, cams, 3), capture_centers_m=cams, capture_uavs=uavs)
    one = _settings(rings=(0.225,))
    states = opposing_starts(one.geom, 2)
    blind = decide(inp, states, one)
    assert blind.terminate and blind.n_rings == 1 and not blind.cells, [(r.points, r.tau, r.seen, r.arc) for r in blind.regions]
    s = _settings()
    d = decide(inp, states, s)
    assert not d.terminate and d.n_rings == 2
    cells = {(c.ring, c.region): c for c in d.cells}
    assert all(cells[(0, k)].photographed and cells[(0, k)].arc == 1.0 for k in range(4)), d.cells
    assert all(not cells[(1, k)].photographed and cells[(1, k)].arc == 0.0 for k in range(4)), d.cells
    assert all(c.seen >= 0.95 for c in d.cells)  # the hull faced from ring 0: the view rule alone would pass
    assert not any(r.covered or r.photographed for r in d.regions)
    plan = _plan()
    assert len(d.plans) == 2 and len({p.region for p in d.plans}) == 2
    for p, st in zip(d.plans, states, strict=True):
        assert p.ring == 1 and p.position_m[2] == pytest.approx(plan.altitude_m(p.uav, 1))
        first = p.path[0].position_m  # straight up at its own azimuth, onto ring 1
        assert first[:2] == pytest.approx(st.position_m[:2], abs=1e-6) and first[2] == pytest.approx(plan.altitude_m(p.uav, 1))
        assert all(w.position_m[2] == pytest.approx(plan.altitude_m(p.uav, 1)) for w in p.path + p.slow_orbit)
    assert d.min_separation_m >= s.limits.min_separation_m
    rec = d.to_record()
    assert [w["ring"] for w in rec["waypoints"]] == [1, 1] and len(rec["cells"]) == 8
    assert "cells" not in blind.to_record()
    # flying ring 1 all around as well covers the object
    both, uavs2 = _flown([0, 1])
    done = decide(CoverageInput(_sfm(tall, both, 4), capture_centers_m=both, capture_uavs=uavs2), states, s)
    assert done.terminate and all(c.covered for c in done.cells), [(c.ring, c.region, c.seen, c.arc) for c in done.cells]


def test_a_hole_in_one_rings_arc_sends_a_uav_to_that_cell(tall) -> None:
    """Ring 0 flown all around, ring 1 all around but for 60 degrees of region 2 (180-270 deg): only
    cell (ring 1, region 2) is to photograph; one UAV goes there, on ring 1, to the hole."""
    cams, uavs = _flown([0, 1])
    az = np.degrees(np.arctan2(cams[:, 1], cams[:, 0])) % 360.0
    keep = ~((cams[:, 2] > 0.5) & (az > 200.0) & (az < 260.0))
    cams, uavs = cams[keep], tuple(np.asarray(uavs)[keep])
    s = _settings()
    d = decide(CoverageInput(_sfm(tall, cams, 5), capture_centers_m=cams, capture_uavs=uavs), opposing_starts(s.geom, 2), s)
    todo = [(c.ring, c.region) for c in d.cells if not c.photographed]
    assert todo == [(1, 2)], [(c.ring, c.region, c.seen, c.arc) for c in d.cells]
    assert not d.terminate
    sent = [p for p in d.plans if p.region == 2]
    assert len(sent) == 1 and sent[0].ring == 1
    hold = np.degrees(np.arctan2(sent[0].position_m[1], sent[0].position_m[0])) % 360.0
    assert hold == pytest.approx(230.0, abs=2.0)  # the middle of the hole


def test_the_top_ring_has_its_own_arc_gap(tall) -> None:
    """``planning.view_top_ring_max_gap_deg`` on a plan whose last ring is the top ring: the same
    60-degree hole in ring 1's arc as above is a hole with the general gap (24 degrees), and none
    when the top ring's gap is 90 degrees (and the plan has a top ring); ring 0 keeps the general gap."""
    from n3dr.planning.policies import ring_gaps_deg

    cams, uavs = _flown([0, 1])
    az = np.degrees(np.arctan2(cams[:, 1], cams[:, 0])) % 360.0
    keep = ~((cams[:, 2] > 0.5) & (az > 200.0) & (az < 260.0))
    cams, uavs = cams[keep], tuple(np.asarray(uavs)[keep])
    cfg = load_config(overrides={"mission.regions": 4, "mission.object_centroid_m": list(CENTRE),
                                 "planning.view_top_ring_max_gap_deg": 90.0})
    top = dataclasses.replace(_plan(), top_ring=True)
    inp = CoverageInput(_sfm(tall, cams, 5), capture_centers_m=cams, capture_uavs=uavs)
    for plan, todo_expected in ((_plan(), [(1, 2)]), (top, [])):
        s = settings_from_config(cfg, plan)
        assert ring_gaps_deg(s.geom, s) == ((24.0, 90.0) if plan.top_ring else (24.0, 24.0))
        d = decide(inp, opposing_starts(s.geom, 2), s)
        todo = [(c.ring, c.region) for c in d.cells if not c.photographed]
        assert todo == todo_expected, [(c.ring, c.region, c.seen, c.arc) for c in d.cells]
    # a hole of 60 degrees in ring 0 is one whatever the top ring's gap
    cams0, uavs0 = _flown([0, 1])
    az0 = np.degrees(np.arctan2(cams0[:, 1], cams0[:, 0])) % 360.0
    keep0 = ~((cams0[:, 2] < 0.5) & (az0 > 200.0) & (az0 < 260.0))
    s = settings_from_config(cfg, top)
    d = decide(CoverageInput(_sfm(tall, cams0[keep0], 5), capture_centers_m=cams0[keep0],
                             capture_uavs=tuple(np.asarray(uavs0)[keep0])), opposing_starts(s.geom, 2), s)
    assert (0, 2) in [(c.ring, c.region) for c in d.cells if not c.photographed]


def test_the_lowest_rings_arc_counts_the_lowest_altitude_only(tall) -> None:
    """Both UAVs all around ring 1 and UAV 1 all around ring 0 (0.325 m), UAV 0 (0.225 m) all around
    ring 0 but for 60 degrees of region 2. Every UAV's captures together close ring 0's arc, but
    surfaces that face down are seen from the lowest altitude alone (printed with its top ring,
    session 24: 80 % of what static saw and algorithm1 missed faced down, all of it seen from UAV 0's
    ring-0 images), so only there ring 0's arc counts: cell (ring 0, region 2) is to photograph and
    UAV 0 — not UAV 1, whose images there add nothing to it — goes to the hole. With UAV 0 no longer
    flying, UAV 1's ring 0 is the lowest altitude left and the object is covered."""
    cams, uavs = _flown([0, 1])
    az = np.degrees(np.arctan2(cams[:, 1], cams[:, 0])) % 360.0
    keep = ~((np.asarray(uavs) == 0) & (cams[:, 2] < 0.3) & (az > 200.0) & (az < 260.0))
    cams, uavs = cams[keep], tuple(np.asarray(uavs)[keep])
    inp = CoverageInput(_sfm(tall, cams, 7), capture_centers_m=cams, capture_uavs=uavs)
    s = _settings()
    states = opposing_starts(s.geom, 2)
    d = decide(inp, states, s)
    todo = [(c.ring, c.region) for c in d.cells if not c.photographed]
    assert todo == [(0, 2)] and not d.terminate, [(c.ring, c.region, c.seen, c.arc) for c in d.cells]
    sent = [p for p in d.plans if p.region == 2]
    assert len(sent) == 1 and sent[0].uav == 0 and sent[0].ring == 0
    assert sent[0].position_m[2] == pytest.approx(_plan().altitude_m(0, 0))
    hold = np.degrees(np.arctan2(sent[0].position_m[1], sent[0].position_m[0])) % 360.0
    assert hold == pytest.approx(232.0, abs=2.0)  # the middle of UAV 0's hole, 199-265 degrees
    alone = decide(inp, [states[1]], s)  # UAV 0 lost: the lowest altitude left is UAV 1's
    assert alone.terminate, [(c.ring, c.region, c.seen, c.arc) for c in alone.cells]


def test_while_the_model_lags_each_uav_goes_where_its_images_still_count_for_an_arc() -> None:
    """No SfM points yet (S_k = 0, f_k = 0: every cell's ratio is 0) and UAV 0 has flown ring 0's arc
    of region 2, where it is. Before, the tie went to the shortest travel: UAV 0 stayed and slow-orbited
    its flown arc, and UAV 1 stayed on ring 0, where its images add nothing to the arc (measured,
    printed, session 24: both waited 16 s on stall-valve images). Now a cell whose arc the UAV can
    still fill ranks first, by ``ARC_OPEN_FIRST``: UAV 0 leaves region 2's ring 0, UAV 1 climbs to ring 1."""
    from n3dr.planning.assignment import UavState, ranked_cells
    from n3dr.planning.rings import ARC_OPEN_FIRST, lowest_altitude, ring_cells

    g = _settings().geom
    plan = _plan()
    a = np.deg2rad(np.arange(181.0, 270.0, 6.0))
    cams = np.stack([np.cos(a), np.sin(a), np.full(len(a), plan.altitude_m(0, 0))], axis=1)
    lowest, fills = lowest_altitude(g, [0, 1], cams)
    assert lowest.all() and fills.tolist() == [True, False]
    cells = ring_cells(g, 2, np.zeros(4), np.zeros(4), cams, np.zeros(len(cams), int), np.array(CENTRE),
                       view_min_fraction=0.95, view_max_gap_deg=24.0, lowest=lowest, fills_lowest=fills)
    assert cells.arc[0, 2] == 1.0 and cells.need[0, 2, 0] == pytest.approx(ARC_OPEN_FIRST)
    assert np.count_nonzero(cells.need[0]) == 1  # every other cell is open for UAV 0
    assert cells.need[1, :, 0] == pytest.approx([ARC_OPEN_FIRST] * 4) and not cells.need[1, :, 1].any()
    states = [UavState(0, tuple(cams[7]), 0.0), UavState(1, (0.0, 1.0, plan.altitude_m(1, 0)), 0.0)]
    best = ranked_cells(np.round(cells.need, 9), states, g)[0]
    assert best[0] != (2, 0) and best[1][1] == 1, best


def test_one_ring_decisions_are_unchanged_in_kind(tall) -> None:
    """With one ring the decision has no cells, its JSON no ring, and every plan is on ring 0."""
    cams, uavs = _flown([0])
    s = _settings(rings=(0.225,))
    half = cams[np.degrees(np.arctan2(cams[:, 1], cams[:, 0])) % 360.0 < 180.0]
    d = decide(CoverageInput(_sfm(tall, half, 6), capture_centers_m=half, capture_uavs=uavs[: len(half)]), opposing_starts(s.geom, 2), s)
    assert not d.terminate and d.cells == () and all(p.ring == 0 for p in d.plans)
    assert all("ring" not in w for w in d.to_json()["waypoints"]) and "cells" not in d.to_record()


def test_the_pilot_climbs_to_the_decisions_ring(tall) -> None:
    """DynamicScan flies a decision's plan: its first go-to is the climb to ring 1 at
    ``OrbitPlan.altitude_m(uav, 1)``, every later set-point stays there (path and slow orbit)."""
    from n3dr.mission.strategies import DynamicScan

    cams, uavs = _flown([0])
    s = _settings()
    states = opposing_starts(s.geom, 2)
    d = decide(CoverageInput(_sfm(tall, cams, 3), capture_centers_m=cams, capture_uavs=uavs), states, s)
    plan = next(p for p in d.plans if p.uav == 1)

    class Journal:
        def __init__(self) -> None:
            self.events: list[tuple[str, dict]] = []

        def journal_event(self, event: str, **fields) -> None:
            self.events.append((event, fields))

    class Pilot:  # what DynamicScan uses of n3dr.mission.pilot.Pilot
        index = 1

        def __init__(self) -> None:
            self.s = dataclasses.make_dataclass("S", [("altitude_m", float)])(_plan().altitude_m(1, 0))
            self.targets: list[tuple[float, ...]] = []

        def position(self):
            return states[1].position_m

        async def go_to(self, wp, duration_s=None, *, wake_on=None) -> bool:
            self.targets.append(tuple(wp))
            await asyncio.sleep(0)
            return False

        async def wait(self, seconds, *, wake_on=None) -> bool:
            await asyncio.sleep(0)
            return False

        def _check_airworthy(self) -> None:
            return None

    async def fly() -> tuple[Pilot, Journal]:
        j, pilot = Journal(), Pilot()
        scan = DynamicScan(s.geom, s.limits, tuple(d.centroid_m), 2, journal=j)
        scan.set_plan(1, plan)
        task = asyncio.create_task(scan.scan(pilot))
        while len(pilot.targets) < len(plan.path) + 2 * len(plan.slow_orbit):
            await asyncio.sleep(0)
        task.cancel()
        return pilot, j

    pilot, journal = asyncio.run(fly())
    z1 = _plan().altitude_m(1, 1)
    assert pilot.targets[0][:2] == pytest.approx(states[1].position_m[:2], abs=1e-6) and pilot.targets[0][2] == pytest.approx(z1)
    assert all(t[2] == pytest.approx(z1) for t in pilot.targets)
    wp = [f for e, f in journal.events if e == "waypoint"]
    assert wp and wp[0]["ring"] == 1 and wp[0]["position_m"][2] == pytest.approx(z1, abs=1e-3)
