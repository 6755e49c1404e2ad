"""Coverage that means what it says: S_k rises with a region's images and saturates; a complete
orbit reads as covered and a half orbit flags exactly the regions it never entered (synthetic
clouds: an SfM stand-in on a cylinder, noisy points, normals estimated by the planner)."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from n3dr.planning import synthetic as syn
from n3dr.planning.adapter import CoverageManager
from n3dr.planning.camera_visibility import cameras_by_region, visibility_from_cameras
from n3dr.planning.coverage import CoverageInput, OrbitGeometry
from n3dr.planning.policies import decide, opposing_starts, region_scores

GEOM = {"mission__regions": 4, "mission__orbit_radius_m": 1.0, "mission__altitude_m": 0.3,
        "mission__object_centroid_m": [0.0, 0.0, 0.2]}
"""A 1 m orbit at 0.3 m about the cylinder, whose centre the operator measured (as in the lab)."""


@pytest.fixture(scope="module")
def surface():
    """A dense cylinder sample (the surface an SfM run can find points on)."""
    return syn.object_surface(12000, seed=3)


def _cams(az_from: float, az_to: float, n: int, radius_m: float = 1.0, z_m: float = 0.3) -> np.ndarray:
    """``n`` cameras from ``az_from`` to ``az_to`` (the first 0.02 rad in: not on a region's edge)."""
    a = np.linspace(az_from + 0.02, az_to, n, endpoint=False)
    return np.stack([radius_m * np.cos(a), radius_m * np.sin(a), np.full(n, z_m)], axis=1)


def _sfm(surface, cams: np.ndarray, seed: int, keep: float = 0.3) -> np.ndarray:
    """Sparse noisy cloud of what ``cams`` see: observed points, a random ``keep`` share, 3 mm noise."""
    pts, nrm = surface
    obs = syn.observed_points(pts, nrm, cams, max_incidence_deg=70.0)
    rng = np.random.default_rng(seed)
    sel = obs & (rng.random(len(pts)) < keep)
    return pts[sel] + rng.normal(0.0, 0.003, (int(sel.sum()), 3))


def _decide(settings, cloud: np.ndarray, cams: np.ndarray | None, n_uavs: int = 1):
    return decide(CoverageInput(cloud, camera_centers_m=cams), opposing_starts(settings.geom, n_uavs), settings)


def test_region_score_rises_with_its_images_and_saturates_when_covered(make_settings, surface):
    s = make_settings(**GEOM)
    w = np.pi / 2
    S0 = []
    for n in (2, 4, 8, 16, 24):  # images of region 0 arriving, spread over its whole sector by the end
        cams = _cams(0.0, w * n / 24, n)
        d = _decide(s, _sfm(surface, cams, seed=n), cams)
        S0.append(d.regions[0].points)
        assert [r.points for r in d.regions[1:]] == [0, 0, 0]  # no camera there yet: nothing counts
    assert all(b >= a for a, b in zip(S0, S0[1:], strict=False)), S0
    assert S0[-1] > 3 * S0[0], S0
    # once the surface is densely sampled (~2.7 points per cm^2, 1 cm voxels), more passes over
    # region 0 (new, differently noisy points of the same surface) add raw points linearly
    # but voxels less and less: the score saturates
    cams = _cams(0.0, w, 24)
    clouds, scores = [], []
    for lap in range(3):
        c = _cams(0.01 * lap, w + 0.01 * lap, 24, z_m=0.3 + 0.05 * lap)
        clouds.append(_sfm(surface, c, 10 + lap, keep=1.0))
        cams = c if lap == 0 else np.concatenate([cams, c])
        scores.append(_decide(s, np.concatenate(clouds), cams).regions[0].points)
    raw = np.cumsum([len(c) for c in clouds])
    assert raw[2] > 2.7 * raw[0]
    assert scores[0] <= scores[1] <= scores[2] <= 1.5 * scores[0], scores
    assert scores[2] - scores[1] < 0.7 * (scores[1] - scores[0]), scores


def test_full_orbit_is_covered_and_a_half_orbit_flags_exactly_its_unseen_regions(make_settings, surface):
    s = make_settings(**GEOM)
    full_cams = np.concatenate([_cams(0.0, 2 * np.pi, 100), _cams(np.pi, 3 * np.pi, 100, z_m=0.4)])
    full = _decide(s, _sfm(surface, full_cams, 5), full_cams, n_uavs=2)
    assert full.terminate, [(r.points, r.tau) for r in full.regions]
    assert min(r.points / r.tau for r in full.regions) >= 1.5  # comfortably, not by a hair
    half_cams = _cams(0.0, np.pi, 50)  # UAV 0's first half turn: regions 0 and 1
    half = _decide(s, _sfm(surface, half_cams, 6), half_cams)
    flagged = [r.index for r in half.regions if r.points < r.tau]
    assert flagged == [2, 3], [(r.points, r.tau) for r in half.regions]
    assert not half.terminate and half.plans[0].region in (2, 3)
    # Without the cameras the arc rule counts the grazing views of regions 2 and 3 from the
    # half orbit's ends: they score well above zero (what the camera-aware rule removes).
    arc = _decide(s, _sfm(surface, half_cams, 6), None)
    assert min(arc.regions[2].points, arc.regions[3].points) > 0.1 * arc.regions[0].points


def test_camera_aware_visibility_hand_checked() -> None:
    g = OrbitGeometry(center_m=(0.0, 0.0, 0.0), radius_m=1.0, altitude_m=0.0, delta_z_m=0.1, regions=4, slices=4)
    p = np.array([[0.1, 0.01, 0.0], [0.1, 0.01, 0.0], [-0.1, 0.01, 0.0]])
    n = np.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])  # facing +x, facing -x (away), facing -x
    cams = np.array([[1.0, 0.2, 0.0], [-1.0, 0.5, 0.0]])  # one in region 0, one in region 1
    assert [len(c) for c in cameras_by_region(cams, np.zeros(3), g)] == [1, 1, 0, 0]
    vis = visibility_from_cameras(p, n, np.zeros(3), g, cams, 80.0)
    # point 0: region 0, faces region 0's camera; point 1: faces away from it; point 2: region 1,
    # faces region 1's camera at (-1, 0.5): angle between (-1, 0) and (-1.1, 0.49) is ~24 deg
    assert vis.tolist() == [[True, False, False], [False, False, True], [False] * 3, [False] * 3]
    assert not visibility_from_cameras(p, n, np.zeros(3), g, np.zeros((0, 3)), 80.0).any()


def test_scores_fall_back_to_the_arc_rule_without_cameras(make_settings, surface):
    s = make_settings(mission__regions=4)
    pts, nrm = surface
    from n3dr.planning.policies import _prepare

    prep = _prepare(CoverageInput(pts[::4], nrm[::4]), s)
    S_arc, _, st = region_scores(prep, s)
    assert st["camera_visibility"] == 0 and S_arc.min() > 0
    S_cam, _, st2 = region_scores(prep, s, _cams(0.0, np.pi / 2, 10))
    assert st2["camera_visibility"] == 1 and S_cam[0] > 0 and list(S_cam[1:]) == [0, 0, 0]


def _two_uav_manager(make_settings, surface):
    """A CoverageManager with two UAVs at opposing starts and a cloud seen from one quarter."""
    s = make_settings(**GEOM)
    mgr = CoverageManager(s, timeout_s=30.0)
    for st in opposing_starts(s.geom, 2):
        mgr.update_uav(st)
    cams = _cams(0.0, np.pi / 2, 20)
    return mgr, CoverageInput(_sfm(surface, cams, 7), camera_centers_m=cams)


async def test_a_lost_uav_leaves_its_regions_to_the_remaining_one(make_settings, surface):
    mgr, inp = _two_uav_manager(make_settings, surface)
    d2 = await mgr.decide_now(inp)
    assert len(d2.plans) == 2
    assert mgr.remove_uav(1) and not mgr.remove_uav(1)
    d1 = await asyncio.wait_for(mgr.decide_now(inp), 30.0)
    assert [p.uav for p in d1.plans] == [0] and d1.plans[0].region in (1, 2, 3)


async def test_a_uav_removed_while_planning_gets_no_plan(make_settings, surface, monkeypatch):
    """A UAV that crashes while a decision is being computed (in its thread) gets no plan in it:
    the mission journals only plans that can be flown (tests/mission/test_mission_faults.py)."""
    import n3dr.planning.adapter as A

    mgr, inp = _two_uav_manager(make_settings, surface)
    real = A.decide

    def crash_meanwhile(*a, **k):
        d = real(*a, **k)
        mgr.remove_uav(1)  # the daemon marks UAV 1 crashed while this thread plans
        return d

    monkeypatch.setattr(A, "decide", crash_meanwhile)
    d = await mgr.decide_now(inp)
    assert [p.uav for p in d.plans] == [0] and mgr.last is d
    monkeypatch.setattr(A, "decide", real)
    assert [p.uav for p in (await mgr.decide_now(inp)).plans] == [0]


def test_sparse_object_clouds_stay_one_object(surface):
    from n3dr.planning.cluster import adaptive_eps_m, object_clusters_mask

    pts, _ = surface
    rng = np.random.default_rng(4)
    sparse = pts[rng.random(len(pts)) < 0.03]  # ~360 points: 10th neighbour ~4 cm away
    eps = adaptive_eps_m(sparse, 10, 0.03)
    assert 0.05 <= eps <= 0.1
    keep = object_clusters_mask(sparse, np.array([0.0, 0.0, 0.2]), 0.03, 10)
    assert keep.mean() > 0.95
    # with the box known, a far clutter cluster is not the object even when it is the largest
    clutter = rng.normal([1.5, 0.0, 0.0], 0.05, (600, 3))
    both = np.concatenate([sparse, clutter])
    box = (np.array([0.0, 0.0, 0.2]), np.array([0.15, 0.15, 0.2]))
    keep = object_clusters_mask(both, np.array([0.0, 0.0, 0.2]), 0.03, 10, box)
    assert keep[: len(sparse)].mean() > 0.95 and not keep[len(sparse):].any()
    # a dense cloud keeps the configured eps
    assert adaptive_eps_m(pts, 10, 0.03) == 0.03


def test_auto_tau_hand_checked_and_target_specific():
    from n3dr.planning.coverage import auto_tau, visible_area_m2

    # densities rho_k = S_k / A_k = 1000, 500, 0, (no surface) per m^2: rho_ref = 1000 (the best region)
    tau, rho = auto_tau(np.array([100, 50, 0, 80]), np.array([0.1, 0.1, 0.05, 0.0]), fraction=0.35, min_points=20)
    assert rho == pytest.approx(1000.0)
    # tau_k = max(20, ceil(0.35 * 1000 * A_k)): 35, 35, max(20, 18) = 20; no visible surface: 0
    assert tau.tolist() == [35, 35, 20, 0]
    # target-specific: an object (or camera) giving twice the density needs twice the points
    tau2, rho2 = auto_tau(np.array([200, 100, 0, 160]), np.array([0.1, 0.1, 0.05, 0.0]), fraction=0.35, min_points=20)
    assert rho2 == pytest.approx(2000.0) and tau2.tolist() == [70, 70, 35, 0]
    # top=2: rho_ref is the mean of the two densest regions
    assert auto_tau(np.array([100, 50, 0, 0]), np.full(4, 0.1), fraction=0.5, min_points=1, top=2)[1] == pytest.approx(750.0)
    # the visible areas of a square box centred on a 4-region orbit are equal, and cover its sides
    g = OrbitGeometry(center_m=(0.0, 0.0, 0.0), radius_m=1.0, altitude_m=0.2, delta_z_m=0.1, regions=4, slices=24,
                      offset_rad=np.pi / 4)
    a = visible_area_m2(np.array([0.0, 0.0, 0.2]), np.array([0.1, 0.1, 0.2]), np.array([0.0, 0.0, 0.2]), g, 80.0)
    assert np.allclose(a, a[0], rtol=0.02) and a.sum() >= 4 * 0.2 * 0.4 * 0.99  # the four sides at least
