"""The view half of the stop rule: a region is covered only when its visible hull has been seen
from its own arc (``n3dr/planning/view_coverage.py``). Synthetic: an SfM stand-in on a cylinder,
noisy points, normals estimated by the planner, registered cameras placed by hand."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from n3dr.planning import synthetic as syn
from n3dr.planning.coverage import CoverageInput, OrbitGeometry
from n3dr.planning.policies import decide, opposing_starts
from n3dr.planning.view_coverage import (
    ARC_SLACK_DEG,
    arc_coverage,
    arc_hold_azimuths,
    hull_view_coverage,
    ray_spread_deg,
    ring_of,
    seen_mask,
)

GEOM = {"mission__regions": 4, "mission__orbit_radius_m": 1.0, "mission__altitude_m": 0.3,
        "mission__object_centroid_m": [0.0, 0.0, 0.2]}


@pytest.fixture(scope="module")
def surface():
    return syn.object_surface(12000, seed=3)


def _cams(az_from: float, az_to: float, n: int, z_m: float = 0.3) -> np.ndarray:
    a = np.linspace(az_from, az_to, n)
    return np.stack([np.cos(a), np.sin(a), np.full(n, z_m)], axis=1)


def _sfm(surface, cams: np.ndarray, seed: int) -> np.ndarray:
    """What an SfM run of ``cams`` triangulates: points ≥ 2 cameras see within 70°, 30 % of them, 3 mm noise."""
    pts, nrm = surface
    rng = np.random.default_rng(seed)
    sel = syn.observed_points(pts, nrm, cams, max_incidence_deg=70.0) & (rng.random(len(pts)) < 0.3)
    return pts[sel] + rng.normal(0.0, 0.003, (int(sel.sum()), 3))


def test_seen_needs_enough_facing_cameras_of_its_own_region_with_spread() -> None:
    p, n = np.array([[0.1, 0.0, 0.0]]), np.array([[1.0, 0.0, 0.0]])  # faces +x, region 0 of 4 (azimuth 0 ... 90 deg)
    kw = {"max_incidence_deg": 70.0, "min_cameras": 3, "own_cameras": 2, "min_spread_deg": 5.0}
    own = np.zeros(1, int)

    def seen(cams: np.ndarray, regions: list[int]) -> bool:
        return bool(seen_mask(p, n, own, cams, np.array(regions), **kw)[0])

    fan = np.array([[1.0, 0.05, 0.0], [1.0, 0.2, 0.0], [1.0, 0.4, 0.0]])  # rays 3 ... 24 deg off the normal
    assert seen(fan, [0, 0, 0])
    assert seen(fan, [0, 0, 3])  # two own cameras are enough
    assert not seen(fan, [0, 3, 3])  # one own camera: the neighbours' views alone do not cover it
    assert not seen(fan[:2], [0, 0])  # two cameras < 3
    assert not seen(np.repeat(fan[:1], 3, axis=0), [0, 0, 0])  # no ray spread: not triangulable
    grazing = np.array([[0.1 + np.cos(a), np.sin(a), 0.0] for a in np.deg2rad([72.0, 75.0, 78.0])])
    assert not seen(grazing, [0, 0, 0])  # beyond 70 deg of the normal
    # spread: the rays to (1, 0.05) and (1, 0.4) from (0.1, 0) differ by atan(0.4/0.9) - atan(0.05/0.9) = 20.8 deg
    rays = fan[:, None, :] - p[None]
    rays /= np.linalg.norm(rays, axis=2, keepdims=True)
    assert ray_spread_deg(rays, np.ones((3, 1), bool))[0] == pytest.approx(20.8, abs=0.1)


@pytest.mark.parametrize("regions", [2, 4, 8])
def test_a_complete_orbit_sees_every_region_and_a_half_orbit_exactly_its_own(regions) -> None:
    g = OrbitGeometry(center_m=(0.0, 0.0, 0.2), radius_m=1.0, altitude_m=0.3, delta_z_m=0.1, regions=regions, slices=24)
    kw = {"max_incidence_deg": 55.0, "min_cameras": 5, "own_cameras": 3, "min_spread_deg": 10.0}
    c, half = np.array([0.0, 0.0, 0.2]), np.array([0.15, 0.15, 0.2])
    full = hull_view_coverage(c, half, c, g, np.concatenate([_cams(0, 2 * np.pi, 60), _cams(0.05, 2 * np.pi + 0.05, 60, 0.4)]), **kw)
    assert full.fraction.min() == 1.0 and full.samples.min() > 100, (full.fraction, full.samples)
    half_orbit = hull_view_coverage(c, half, c, g, _cams(0.01, np.pi - 0.01, 40), **kw)
    first, second = half_orbit.fraction[: regions // 2], half_orbit.fraction[regions // 2 :]
    assert first.min() >= 0.95 and second.max() == 0.0, half_orbit.fraction


def test_a_quadrant_its_neighbours_saw_obliquely_is_not_covered(make_settings, surface) -> None:
    """Regions 0-2 flown densely; region 3 only crossed at its two ends (one camera just inside
    each edge, in transit). Its surface is triangulated from the neighbours' oblique views and
    the density rule alone (S_3 ≥ τ_3) calls it covered; the view rule does not."""
    cams = np.concatenate([_cams(0.02, 1.5 * np.pi - 0.02, 60), _cams(0.04, 1.5 * np.pi - 0.04, 60, z_m=0.4),
                           _cams(1.5 * np.pi + 0.03, 1.5 * np.pi + 0.03, 1), _cams(2 * np.pi - 0.03, 2 * np.pi - 0.03, 1)])
    inp = CoverageInput(_sfm(surface, cams, 11), camera_centers_m=cams)
    states = opposing_starts(make_settings(**GEOM).geom, 1)
    density_only = decide(inp, states, make_settings(**GEOM, planning__view_min_fraction=0.0))
    assert density_only.terminate, [(r.points, r.tau) for r in density_only.regions]
    assert density_only.regions[3].points >= 1.5 * density_only.regions[3].tau  # not by a hair
    d = decide(inp, states, make_settings(**GEOM))
    seen = [r.seen for r in d.regions]
    assert min(seen[:3]) >= 0.95 and seen[3] < 0.3, seen
    assert [r.covered for r in d.regions] == [True, True, True, False]
    assert not d.terminate and d.plans[0].region == 3
    # three transit images near one end of region 3 see the hull part that faces that end (the +x
    # side, about half of it), not the rest: still not covered
    one_end = np.concatenate([cams[:120], _cams(2 * np.pi - 0.15, 2 * np.pi - 0.03, 3)])
    d_end = decide(CoverageInput(_sfm(surface, one_end, 13), camera_centers_m=one_end), states, make_settings(**GEOM))
    assert 0.3 < d_end.regions[3].seen < 0.7 and not d_end.regions[3].covered, [r.seen for r in d_end.regions]
    # flying region 3's arc (12 more images) covers it
    more = np.concatenate([cams, _cams(1.5 * np.pi + 0.1, 2 * np.pi - 0.1, 12, z_m=0.35)])
    done = decide(CoverageInput(_sfm(surface, more, 12), camera_centers_m=more), states, make_settings(**GEOM))
    assert done.terminate and min(r.seen for r in done.regions) >= 0.95, [(r.points, r.tau, r.seen) for r in done.regions]


def test_without_cameras_the_view_rule_stays_out_of_the_decision(make_settings, surface) -> None:
    pts, nrm = surface
    d = decide(CoverageInput(pts[::4], nrm[::4]), opposing_starts(make_settings(**GEOM).geom, 1), make_settings(**GEOM))
    assert all(r.seen is None for r in d.regions) and d.terminate == all(r.points >= r.tau for r in d.regions)
    assert d.to_record()["seen"] is None


def test_capture_positions_say_what_was_photographed_before_the_sfm_registers_it(make_settings, surface) -> None:
    """The live SfM registers a new region's images late: regions 0-2 registered, region 3 photographed
    (its images stored) but not registered yet. The view rule counts the capture positions, so
    region 3 is photographed (no more images are needed there) but not covered until its points
    arrive; and the UAV is sent to a region still to photograph rather than to wait there."""
    s = make_settings(**GEOM)
    registered = np.concatenate([_cams(0.02, np.pi - 0.02, 40), _cams(0.04, np.pi - 0.04, 40, z_m=0.4)])
    photographed = np.concatenate([registered, _cams(1.5 * np.pi + 0.05, 2 * np.pi - 0.05, 15, z_m=0.35)])
    cloud = _sfm(surface, registered, 21)
    states = opposing_starts(s.geom, 1)
    by_sfm = decide(CoverageInput(cloud, camera_centers_m=registered), states, s)
    assert [r.photographed for r in by_sfm.regions] == [True, True, False, False]
    d = decide(CoverageInput(cloud, camera_centers_m=registered, capture_centers_m=photographed), states, s)
    assert [r.photographed for r in d.regions] == [True, True, False, True], [r.seen for r in d.regions]
    assert [r.covered for r in d.regions] == [True, True, False, False]  # region 3: no SfM points yet
    assert d.regions[3].points < d.regions[3].tau
    assert not d.terminate and d.plans[0].region == 2
    assert d.to_record()["photographed"] == [True, True, False, True]


def test_arc_coverage_is_the_arc_within_half_the_largest_gap_of_a_capture() -> None:
    g = OrbitGeometry(center_m=(0.0, 0.0, 0.2), radius_m=1.0, altitude_m=0.3, delta_z_m=0.1, regions=4, slices=24)
    c = np.array([0.0, 0.0, 0.2])

    def at(deg) -> np.ndarray:
        return np.stack([np.cos(np.deg2rad(deg)), np.sin(np.deg2rad(deg)), np.full(len(deg), 0.3)], axis=1)

    even = at(np.arange(0.0, 360.0, 10.0))  # 10-degree steps everywhere
    np.testing.assert_allclose(arc_coverage(even, c, g, 12.0), 1.0)
    assert ARC_SLACK_DEG == 1.5
    assert arc_coverage(even, c, g, 6.0).max() < 0.85  # 10 > 6 + 1.5: holes of 2.5 degrees in every step
    np.testing.assert_allclose(arc_coverage(even, c, g, 9.0), 1.0)  # 10 ≤ 9 + 1.5: within the slack
    # region 0 (0-90 deg) with a 40-degree hole from 30 to 70: 40 - 12 - 1.5 = 26.5 of its 90 degrees are uncovered
    holed = at(np.array([0.0, 10.0, 20.0, 30.0, 70.0, 80.0, 90.0]))
    a = arc_coverage(holed, c, g, 12.0)
    assert a[0] == pytest.approx(1 - 26.5 / 90, abs=0.01) and a[2] == 0.0
    hold = np.degrees(arc_hold_azimuths([(holed, 12.0)], c, g))
    assert hold[0] == pytest.approx(50.0, abs=0.3)  # the middle of the hole
    assert hold[2] == pytest.approx(225.0, abs=0.3)  # no capture reaches region 2: its centre
    assert hold[1] == pytest.approx(135.0, abs=0.3)  # region 1: the capture at 90 deg reaches 6 of its 90: the centre
    assert np.isnan(arc_hold_azimuths([(even, 12.0)], c, g)).all()  # no hole anywhere: the centres
    # a capture just beyond the region's edge covers that edge; none at all: 0; the rule off: 1
    edge = at(np.array([-5.0, 5.0, 15.0, 25.0, 35.0, 45.0, 55.0, 65.0, 75.0, 85.0, 95.0]))
    assert arc_coverage(edge, c, g, 12.0)[0] == 1.0
    assert arc_coverage(np.zeros((0, 3)), c, g, 12.0).max() == 0.0
    np.testing.assert_allclose(arc_coverage(holed, c, g, 0.0), 1.0)


def test_a_region_with_a_hole_in_its_arc_is_not_photographed_and_the_uav_is_sent_to_the_hole(make_settings, surface) -> None:
    """Region 0 photographed from 0-25 and 65-90 degrees (both UAV heights): its box hull is seen
    (f_0 ≥ 0.95, the hull has no relief), but 40 degrees of its arc were never flown. With the arc
    rule it is not photographed, the planner flies it first and holds in the middle of the hole."""
    arcs = [(0.0, 25.0), (65.0, 360.0)]
    cams = np.concatenate([_cams(np.deg2rad(a), np.deg2rad(b), int((b - a) / 4) + 1, z) for a, b in arcs for z in (0.3, 0.4)])
    inp = CoverageInput(_sfm(surface, cams, 31), camera_centers_m=cams)
    states = opposing_starts(make_settings(**GEOM).geom, 1)
    no_arc = decide(inp, states, make_settings(**GEOM, planning__view_max_gap_deg=0.0))
    assert no_arc.regions[0].seen >= 0.95 and no_arc.regions[0].arc is None
    s = make_settings(**GEOM)
    gap = s.view_max_gap_deg  # the default, 24 degrees
    d = decide(inp, states, s)
    arc = [r.arc for r in d.regions]
    assert arc[0] == pytest.approx(1 - (40 - gap) / 90, abs=0.02) and min(arc[1:]) == 1.0, arc
    assert [r.photographed for r in d.regions] == [False, True, True, True]
    assert not d.regions[0].covered and not d.terminate and d.plans[0].region == 0
    hold = np.degrees(np.arctan2(d.plans[0].position_m[1], d.plans[0].position_m[0]))
    assert hold == pytest.approx(45.0, abs=1.0), hold
    assert d.to_record()["arc"][1:] == [1.0, 1.0, 1.0]
    # photographing the hole (one more image every 6 degrees) closes it
    filled = np.concatenate([cams, _cams(np.deg2rad(28.0), np.deg2rad(62.0), 7, 0.35)])
    done = decide(CoverageInput(_sfm(surface, filled, 31), camera_centers_m=filled), states, make_settings(**GEOM))
    assert done.regions[0].arc == 1.0 and done.regions[0].photographed


def test_with_two_uavs_each_altitude_samples_every_region_and_the_uav_of_the_ring_with_the_hole_goes(make_settings, surface) -> None:
    """UAV 0 flies at 0.3 m, UAV 1 at 0.4 m (Δz). Every region is sampled every 6 degrees by the
    two together, but region 2 only by UAV 0's altitude: the down- and up-facing surfaces of a
    relief are seen from one altitude each, so region 2 is not photographed until UAV 1's ring has
    no gap above view_max_ring_gap_deg there, and the plan sends UAV 1 (not UAV 0) to region 2."""
    s = make_settings(**GEOM)
    assert (s.view_max_gap_deg, s.view_max_ring_gap_deg) == (24.0, 32.0)
    low = _cams(np.deg2rad(1.0), np.deg2rad(359.0), 60, 0.3)
    high = np.concatenate([_cams(np.deg2rad(3.0), np.deg2rad(177.0), 15, 0.4), _cams(np.deg2rad(273.0), np.deg2rad(357.0), 8, 0.4)])
    cams = np.concatenate([low, high])
    inp = CoverageInput(_sfm(surface, cams, 41), camera_centers_m=cams)
    states = opposing_starts(s.geom, 2)
    assert [st.position_m[2] for st in states] == pytest.approx([0.3, 0.4])
    d = decide(inp, states, s)
    assert [r.photographed for r in d.regions] == [True, True, False, True], [(r.seen, r.arc) for r in d.regions]
    assert d.regions[2].arc < 0.5 and not d.terminate
    to2 = [p for p in d.plans if p.region == 2]
    assert len(to2) == 1 and to2[0].uav == 1, [(p.uav, p.region) for p in d.plans]
    hold = np.degrees(np.arctan2(to2[0].position_m[1], to2[0].position_m[0])) % 360
    assert 190.0 < hold < 260.0, hold  # inside the hole of UAV 1's ring (177-273 degrees)
    # one UAV: no rings, the pooled arc is complete, region 2 photographed
    one = decide(inp, states[:1], s)
    assert one.regions[2].photographed and one.regions[2].arc == 1.0
    # UAV 1 samples region 2 every ~24 degrees: done
    more = np.concatenate([cams, _cams(np.deg2rad(200.0), np.deg2rad(250.0), 3, 0.4)])
    done = decide(CoverageInput(_sfm(surface, more, 41), camera_centers_m=more), states, s)
    assert done.regions[2].photographed and done.regions[2].arc == 1.0


def test_captures_belong_to_the_uav_that_took_them_else_to_a_ring_by_height(make_settings, surface) -> None:
    """Loco heights are biased by several cm (a replay: UAV 0's cameras at 1.027-1.063 m, UAV 1's at
    1.13-1.165 m, for UAV altitudes 1.011 and 1.111): the nearest altitude would put some of UAV 0's
    images on UAV 1's ring, the k-means from the altitudes does not."""
    z0, z1 = np.linspace(1.027, 1.063, 30), np.linspace(1.13, 1.165, 30)
    cams = np.stack([np.ones(60), np.zeros(60), np.r_[z0, z1]], axis=1)
    assert (np.argmin(np.abs(cams[:, 2:3] - np.array([[1.011, 1.111]])), axis=1)[:30] == 1).any()
    np.testing.assert_array_equal(ring_of(cams, [1.011, 1.111]), np.r_[np.zeros(30, int), np.ones(30, int)])
    # the daemon says which UAV took each image: that decides, whatever the heights
    s = make_settings(**GEOM)
    low = _cams(np.deg2rad(1.0), np.deg2rad(359.0), 60, 0.3)
    inp = CoverageInput(_sfm(surface, low, 43), camera_centers_m=low, capture_centers_m=low)
    states = opposing_starts(s.geom, 2)
    by_height = decide(inp, states, s)  # every capture at UAV 0's altitude: UAV 1's ring is empty
    assert not any(r.photographed for r in by_height.regions)
    told = decide(dataclasses.replace(inp, capture_uavs=(0, 1) * 30), states, s)  # alternate images by UAV 1
    assert all(r.photographed for r in told.regions), [r.arc for r in told.regions]
