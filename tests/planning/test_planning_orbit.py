"""Orbit geometry from the object and the camera (``n3dr.planning.orbit``, interface 1)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from n3dr.config import load_config
from n3dr.errors import InputError
from n3dr.geometry import body_to_camera_mount, pose_from_position_yaw, project_points, yaw_towards
from n3dr.planning.orbit import (
    OrbitPlan,
    fill_distance_m,
    fill_fraction_at,
    plan_orbit,
    ring_count,
    ring_turns,
    side_spacing_deg,
    static_orbit_views,
)

PRINTED = (0.547, 0.203, 0.209)
TALL = (0.40, 0.24, 0.90)


def _mission(**fields):
    """The default mission with ``fields`` set (``camera__x`` → ``mission.camera.x``)."""
    over = {"mission." + k.replace("__", "."): (list(v) if isinstance(v, tuple) else v) for k, v in fields.items()}
    return load_config(overrides=over).mission


def _sphere_extent_px(plan: OrbitPlan, mission, centre_z: float, radius_m: float, uav: int = 0) -> tuple[float, float]:
    """Vertical extent (pixels) and centre row of the projected sphere seen by UAV ``uav`` from azimuth 0."""
    K = mission.camera.intrinsics()
    c = np.array([plan.center_m[0], plan.center_m[1], centre_z])
    rng = np.random.default_rng(0)
    d = rng.normal(size=(20000, 3))
    pts = c + radius_m * d / np.linalg.norm(d, axis=1, keepdims=True)
    pos = plan.position_m(uav, 0, 0.0)
    T = pose_from_position_yaw(pos, yaw_towards(pos, plan.center_m)) @ body_to_camera_mount(mission.camera.mount_pitch_down_rad)
    uv, _ = project_points(K.K, T, pts)
    return float(uv[:, 1].max() - uv[:, 1].min()), float(0.5 * (uv[:, 1].max() + uv[:, 1].min()))


@pytest.mark.parametrize("fill", [0.5, 0.8])
def test_auto_radius_makes_the_bounding_sphere_fill_the_asked_fraction(fill):
    m = _mission(object_size_m=PRINTED, object_centroid_m=(0.0, 0.0, 1.0), object_fill_fraction=fill,
                 max_view_elevation_deg=0.0)
    plan = plan_orbit(m)
    assert plan.source == "config" and plan.n_rings == 1
    r = 0.5 * math.sqrt(sum(s * s for s in PRINTED))
    assert plan.object_radius_m == pytest.approx(r, rel=1e-9)
    extent, row = _sphere_extent_px(plan, m, 1.0, r)
    # the silhouette of 20 000 sphere samples spans the fraction asked of the 244 px side (1 px sampling slack)
    assert extent == pytest.approx(fill * 244, abs=1.5)
    assert row == pytest.approx(122.0, abs=1.0)  # level camera, ring at the object's centre height
    assert plan.ring_altitudes_m == (pytest.approx(1.0),)
    assert plan.fill_fraction == pytest.approx(fill, rel=1e-6)
    # printed at 0.8: the issue measured the good orbit at 0.65 m
    if fill == 0.8:
        assert plan.radius_m == pytest.approx(0.658, abs=0.005)


def test_closeness_is_limited_by_the_clearance():
    size = (0.1, 0.1, 0.1)  # a 10 cm cube: the sphere rule alone would fly 9 cm from it
    m = _mission(object_size_m=size, object_centroid_m=(0.0, 0.0, 1.0), object_fill_fraction=0.95, min_clearance_m=0.4)
    plan = plan_orbit(m)
    half_diag = 0.5 * math.hypot(size[0], size[1])
    assert fill_distance_m(plan.object_radius_m, 0.95, m.camera.intrinsics()) < half_diag + 0.4  # the rule would come closer
    assert plan.radius_m == pytest.approx(half_diag + 0.4, abs=1e-9)
    assert plan.fill_fraction < 0.95  # and reports the fill it really gets


def test_tall_objects_get_rings_on_their_slabs():
    assert ring_count(np.array(PRINTED), 1.5) == 1
    assert ring_count(np.array(TALL), 1.5) == 2
    assert ring_count(np.array((0.2, 0.2, 1.5)), 1.5) == 3  # capped at three, as the paper flies
    m = _mission(object_size_m=TALL, object_centroid_m=(0.2, -0.1, 1.0))
    plan = plan_orbit(m)
    assert plan.n_rings == 2
    # level camera: each ring at the centre height of its slab (0.55..1.0 and 1.0..1.45)
    assert plan.ring_altitudes_m == (pytest.approx(0.775), pytest.approx(1.225))
    slab_r = 0.5 * math.sqrt(0.40**2 + 0.24**2 + 0.45**2)
    extent, _ = _sphere_extent_px(plan, m, 0.775, slab_r)
    assert extent == pytest.approx(0.8 * 244, abs=1.5)  # a slab fills the fraction, not the whole body
    assert plan.radius_m < fill_distance_m(plan.object_radius_m, 0.8, m.camera.intrinsics()) - 0.2
    one = plan_orbit(_mission(object_size_m=TALL, object_centroid_m=(0.2, -0.1, 1.0), rings=1))
    assert one.n_rings == 1 and one.radius_m > plan.radius_m + 0.2


def test_pitched_camera_flies_higher_and_centres_the_object():
    m = _mission(object_size_m=PRINTED, object_centroid_m=(0.0, 0.0, 1.0), camera__mount_pitch_down_rad=0.35,
                 max_view_elevation_deg=0.0)
    plan = plan_orbit(m)
    assert plan.ring_altitudes_m[0] == pytest.approx(1.0 + plan.radius_m * math.tan(0.35), abs=1e-9)
    r = plan.object_radius_m
    extent, row = _sphere_extent_px(plan, m, 1.0, r)
    assert row == pytest.approx(122.0, abs=1.0)  # the optical axis goes through the object's centre
    assert extent == pytest.approx(0.8 * 244, abs=1.5)


def test_top_ring_is_raised_while_the_box_fits():
    # a small fill leaves room: the top ring climbs (to see the top face), and the box still fits every view
    m = _mission(object_size_m=PRINTED, object_centroid_m=(0.0, 0.0, 1.0), object_fill_fraction=0.4)
    plan = plan_orbit(m)
    assert plan.view_elevation_deg > 5.0
    assert plan.ring_altitudes_m[0] > 1.0 + 0.1045  # above the top face
    K = m.camera.intrinsics()
    from n3dr.planning.orbit import box_corners

    corners = box_corners(np.array(plan.center_m), 0.5 * np.array(PRINTED))
    for a in np.linspace(0, 2 * math.pi, 12, endpoint=False):
        for uav in (0, 1):
            pos = plan.position_m(uav, 0, a)
            T = pose_from_position_yaw(pos, yaw_towards(pos, plan.center_m)) @ body_to_camera_mount(0.0)
            uv, z = project_points(K.K, T, corners)
            assert (z > 0).all() and (uv[:, 1] <= 244).all() and (uv[:, 1] >= 0).all()
            assert (uv[:, 0] >= 0).all() and (uv[:, 0] <= 324).all()


def _face_projections(plan: OrbitPlan, mission, face_z: float, half_xy: tuple[float, float], uav: int, ring: int):
    """(24·4, 2) pixels of the top face's corners seen from 24 azimuths of ``ring`` by ``uav``; and the depths."""
    K = mission.camera.intrinsics()
    c = np.array(plan.center_m)
    corners = np.array([[c[0] + sx * half_xy[0], c[1] + sy * half_xy[1], face_z] for sx in (-1, 1) for sy in (-1, 1)])
    uvs, zs = [], []
    for a in np.linspace(0, 2 * math.pi, 24, endpoint=False):
        pos = plan.position_m(uav, ring, a)
        T = pose_from_position_yaw(pos, yaw_towards(pos, plan.center_m)) @ body_to_camera_mount(mission.camera.mount_pitch_down_rad)
        uv, z = project_points(K.K, T, corners)
        uvs.append(uv)
        zs.append(z)
    return np.concatenate(uvs), np.concatenate(zs)


def test_a_top_ring_sees_the_top_face_that_the_rings_cannot():
    # printed at the default fill: its one ring flies level with the top face (1 degree), so no
    # camera sees the face; top_ring = auto adds a ring above it, at the same radius
    off = plan_orbit(_mission(object_size_m=PRINTED, object_centroid_m=(0.0, 0.0, 1.0), top_ring="off"))
    m = _mission(object_size_m=PRINTED, object_centroid_m=(0.0, 0.0, 1.0), top_ring="auto")
    plan = plan_orbit(m)
    assert off.n_rings == 1 and not off.top_ring and off.view_elevation_deg < 2.0
    assert plan.n_rings == 2 and plan.top_ring
    assert plan.radius_m == off.radius_m and plan.ring_altitudes_m[0] == off.ring_altitudes_m[0]  # the sides' ring is kept
    assert plan.fill_fraction == off.fill_fraction  # the fill is the side ring's
    z_top = 1.0 + 0.5 * PRINTED[2]
    elev = math.degrees(math.atan2(plan.ring_altitudes_m[1] - z_top, plan.radius_m))
    assert elev == pytest.approx(plan.view_elevation_deg, abs=1e-6)
    assert m.top_view_elevation_deg <= elev <= m.max_view_elevation_deg
    # the whole top face is in every image of both UAVs on the top ring, 4 % of the 244 px side from the edges
    margin = 0.04 * 244
    for uav in (0, 1):
        uv, z = _face_projections(plan, m, z_top, (0.5 * PRINTED[0], 0.5 * PRINTED[1]), uav, 1)
        assert (z > 0).all()
        assert (uv[:, 0] >= margin - 1e-6).all() and (uv[:, 0] <= 324 - margin + 1e-6).all()
        assert (uv[:, 1] >= margin - 1e-6).all() and (uv[:, 1] <= 244 - margin + 1e-6).all()
    # and it is the highest such ring: one degree higher, some corner leaves the frame for some UAV
    higher = OrbitPlan(**{**plan.__dict__, "ring_altitudes_m": (plan.ring_altitudes_m[0],
                       z_top + plan.radius_m * math.tan(math.radians(elev + 1.0)))})
    outside = False
    for uav in (0, 1):
        uv, _ = _face_projections(higher, m, z_top, (0.5 * PRINTED[0], 0.5 * PRINTED[1]), uav, 1)
        outside |= bool((uv[:, 1] > 244 - margin).any() or (uv[:, 1] < margin).any()
                        or (uv[:, 0] < margin).any() or (uv[:, 0] > 324 - margin).any())
    assert outside
    d = plan.to_dict()
    assert d["top_ring"] is True and OrbitPlan.from_dict(d) == plan


def test_a_small_budget_keeps_every_image_on_the_sides():
    # 2 UAVs, one side ring + the shared top ring = 1.5 turns each: budget 90 puts the side ring's
    # images 12 degrees apart (the limit), 89 a little more, 40 at 27 degrees (a sparse capture that
    # SfM could not link in the fusion fixture) -> no top ring; "on" adds it whatever the budget
    assert side_spacing_deg(1, 2, 1.0, 90) == pytest.approx(12.0)
    assert side_spacing_deg(1, 1, 1.0, 90) == pytest.approx(8.0)  # one UAV flies the whole top ring
    box = {"object_size_m": PRINTED, "object_centroid_m": (0.0, 0.0, 1.0)}
    assert plan_orbit(_mission(**box, top_ring="auto", image_budget=90)).top_ring
    assert not plan_orbit(_mission(**box, top_ring="auto", image_budget=89)).top_ring
    assert not plan_orbit(_mission(**box, top_ring="auto", image_budget=40)).top_ring
    assert plan_orbit(_mission(**box, top_ring="on", image_budget=40)).top_ring


def test_no_top_ring_when_it_is_seen_fixed_or_three_rings():
    # a small fill already raises the only ring above the top face (test above: > 5 degrees):
    # with the threshold at 3 degrees it counts as seen, so nothing is added
    seen = plan_orbit(_mission(object_size_m=PRINTED, object_centroid_m=(0.0, 0.0, 1.0), object_fill_fraction=0.4,
                               top_ring="auto", top_view_elevation_deg=3.0))
    assert seen.n_rings == 1 and not seen.top_ring
    fixed = plan_orbit(_mission(object_size_m=PRINTED, object_centroid_m=(0.0, 0.0, 1.0), altitude_m=1.0, top_ring="auto"))
    assert fixed.n_rings == 1 and not fixed.top_ring
    three = plan_orbit(_mission(object_size_m=TALL, object_centroid_m=(0.2, -0.1, 1.0), rings=3, top_ring="on"))
    assert three.n_rings == 3 and not three.top_ring
    # auto: a tall object's rings are for its sides (its top is 7 % of its box); "on" adds the top ring anyway
    auto = plan_orbit(_mission(object_size_m=TALL, object_centroid_m=(0.2, -0.1, 1.0), top_ring="auto"))
    assert auto.n_rings == 2 and not auto.top_ring
    tall = plan_orbit(_mission(object_size_m=TALL, object_centroid_m=(0.2, -0.1, 1.0), top_ring="on"))
    assert tall.n_rings == 3 and tall.top_ring and tall.ring_altitudes_m[:2] == (pytest.approx(0.775), pytest.approx(1.225))
    # static orbits: the two UAVs share the top ring (half a turn each, from opposite starts), so
    # it gets half a side ring's images and, together, one turn around the object
    views = static_orbit_views(tall, 2, 60)
    assert [sum(v.ring == r for v in views) for r in range(3)] == [24, 24, 12]
    top = [v for v in views if v.ring == 2]
    for k in (0, 1):
        az = np.unwrap([v.azimuth_rad for v in top if v.uav == k])
        assert math.remainder(az[0] - math.pi * k, 2 * math.pi) == pytest.approx(0.0, abs=1e-9)
        assert az[-1] - az[0] == pytest.approx(math.pi * 5 / 6)
    assert ring_turns(tall, 1) == [1.0, 1.0, 1.0] and ring_turns(tall, 2) == [1.0, 1.0, 0.5]


def test_fixed_numbers_are_kept_and_nothing_known_falls_back():
    plan = plan_orbit(_mission(object_size_m=PRINTED, object_centroid_m=(0.0, 0.0, 1.0), orbit_radius_m=1.2, altitude_m=1.1))
    assert (plan.radius_m, plan.ring_altitudes_m, plan.source) == (1.2, (1.1,), "config")
    assert plan.fill_fraction == pytest.approx(fill_fraction_at(math.hypot(1.2, 0.1), plan.object_radius_m, load_config().mission.camera.intrinsics()))
    fb = plan_orbit(load_config().mission)  # default config: no size, no cloud yet
    assert fb.source == "fixed" and fb.object_size_m is None and fb.object_box_m() is None
    assert (fb.radius_m, fb.ring_altitudes_m) == (1.0, (1.0,))


def test_object_from_the_first_cloud():
    rng = np.random.default_rng(3)
    # box surface samples of the printed block at (0.1, 0.0, 1.0) plus floor and wall clutter
    half = 0.5 * np.array(PRINTED)
    u = rng.uniform(-1, 1, size=(6000, 3))
    ax = rng.integers(0, 3, 6000)
    u[np.arange(6000), ax] = np.sign(rng.uniform(-1, 1, 6000))
    obj = np.array([0.1, 0.0, 1.0]) + u * half
    floor = np.c_[rng.uniform(-3, 3, (3000, 2)), rng.normal(0, 0.003, 3000)]
    wall = np.c_[np.full(2000, 3.0), rng.uniform(-3, 3, 2000), rng.uniform(0, 3, 2000)]
    cloud = np.concatenate([obj, floor, wall, [[np.nan, 0, 0]]])
    m = load_config().mission
    plan = plan_orbit(m, cloud_m=cloud)
    assert plan.source == "cloud"
    assert plan.object_size_m == pytest.approx(PRINTED, abs=0.03)
    assert plan.center_m == pytest.approx((0.1, 0.0, 1.0), abs=0.02)
    assert plan.radius_m == pytest.approx(0.658, abs=0.04)
    empty = plan_orbit(m, cloud_m=floor[:5])
    assert empty.source == "fixed"


def test_dict_round_trip_and_bad_input():
    plan = plan_orbit(_mission(object_size_m=TALL, object_centroid_m=(0.0, 0.0, 1.0)))
    assert OrbitPlan.from_dict(plan.to_dict()) == plan
    d = plan.to_dict()
    d["ring_altitudes_m"] = []
    with pytest.raises(InputError, match="ring_altitudes_m"):
        OrbitPlan.from_dict(d)
    with pytest.raises(InputError, match="missing or invalid"):
        OrbitPlan.from_dict({"radius_m": 1.0})


def test_static_orbit_views_cover_every_ring_once_per_uav():
    plan = plan_orbit(_mission(object_size_m=TALL, object_centroid_m=(0.0, 0.0, 1.0)))
    views = static_orbit_views(plan, 2, 200)
    assert [v.uav for v in views[:4]] == [0, 1, 0, 1]
    for k in (0, 1):
        mine = [v for v in views if v.uav == k]
        assert len(mine) == 100
        for ring in (0, 1):
            on = [v for v in mine if v.ring == ring]
            assert len(on) == 50
            assert on[0].position_m[2] == pytest.approx(plan.ring_altitudes_m[ring] + 0.1 * k)
            az = np.unwrap([v.azimuth_rad for v in on])
            assert az[0] == pytest.approx(math.pi * k % (2 * math.pi))
            assert az[-1] - az[0] == pytest.approx(2 * math.pi * 49 / 50)  # one full turn, evenly spread
        r = np.hypot(*(np.array([v.position_m for v in mine])[:, :2] - plan.center_m[:2]).T)
        assert np.allclose(r, plan.radius_m)


def test_config_rejects_bad_orbit_values():
    from n3dr.errors import ConfigError

    for expr, field in (("mission.orbit_radius_m=0.05", "orbit_radius_m"), ("mission.rings=4", "rings"),
                        ("mission.tau_coverage=0", "tau_coverage"), ('mission.orbit_radius_m="far"', "orbit_radius_m"),
                        ("mission.object_size_m=[0.5, -0.2, 0.2]", "object_size_m"),
                        ("mission.object_fill_fraction=1.2", "object_fill_fraction")):
        with pytest.raises(ConfigError, match=field):
            load_config(sets=[expr])
    c = load_config()
    assert (c.mission.orbit_radius_m, c.mission.altitude_m, c.mission.tau_coverage) == ("auto", "auto", "auto")
