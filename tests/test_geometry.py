"""Hand-checked tests of the pure geometry kernels."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from n3dr import geometry as g


def test_invert_T_hand_example() -> None:
    T = g.make_T(g.rpy_to_R(0, 0, np.pi / 2), [1.0, 2.0, 3.0])
    Ti = g.invert_T(T)
    # A point at world (1, 3, 3) is 1 m along the body's +x (which points along world +y).
    assert np.allclose(g.transform_points(Ti, np.array([[1.0, 3.0, 3.0]])), [[1.0, 0.0, 0.0]])
    assert np.allclose(Ti @ T, np.eye(4))


def test_yaw_towards_matches_atan2() -> None:
    assert g.yaw_towards([1.0, 0.0, 1.0], [0.0, 0.0, 1.0]) == pytest.approx(np.pi)
    assert g.yaw_towards([0.0, -1.0, 1.0], [0.0, 0.0, 0.5]) == pytest.approx(np.pi / 2)


def test_look_at_is_opencv() -> None:
    T = g.look_at_T_world_cam([2.0, 0.0, 1.0], [0.0, 0.0, 1.0])
    R = T[:3, :3]
    assert np.allclose(R[:, 2], [-1, 0, 0])  # +z forward, towards the target
    assert np.allclose(R[:, 1], [0, 0, -1])  # +y down
    assert np.allclose(R[:, 0], [0, 1, 0])  # +x right: facing -x with z up, right is +y
    assert np.isclose(np.linalg.det(R), 1.0)
    K = np.array([[100.0, 0, 50], [0, 100.0, 40], [0, 0, 1]])
    uv, z = g.project_points(K, T, np.array([[0.0, 0.0, 1.0], [0.0, 0.2, 1.1]]))
    assert np.allclose(uv[0], [50, 40]) and z[0] == pytest.approx(2.0)
    # A point to the camera's right (world +y) and above (world +z) → u > cx, v < cy.
    assert uv[1, 0] > 50 and uv[1, 1] < 40


def test_look_at_degenerate() -> None:
    with pytest.raises(ValueError):
        g.look_at_T_world_cam([0, 0, 1], [0, 0, 1])
    with pytest.raises(ValueError):
        g.look_at_T_world_cam([0, 0, 2], [0, 0, 1])


def test_camera_mount_looks_forward() -> None:
    T_body_cam = g.body_to_camera_mount()
    T_world_body = g.pose_from_position_yaw([1.0, 0.0, 1.0], np.pi)  # facing -x, towards origin
    T = T_world_body @ T_body_cam
    expected = g.look_at_T_world_cam([1.0, 0.0, 1.0], [0.0, 0.0, 1.0])
    assert np.allclose(T, expected, atol=1e-12)
    tilted = g.body_to_camera_mount(pitch_down_rad=0.2)
    assert tilted[:3, :3][:, 2] @ np.array([0, 0, 1.0]) == pytest.approx(-np.sin(0.2))


def test_opengl_round_trip() -> None:
    T = g.look_at_T_world_cam([1.0, 2.0, 1.5], [0.0, 0.0, 1.0])
    gl = g.opencv_to_opengl(T)
    assert np.allclose(gl[:3, 2], -T[:3, 2])  # OpenGL looks along -z
    assert np.allclose(g.opengl_to_opencv(gl), T)


@settings(max_examples=40, deadline=None)
@given(
    s=st.floats(0.1, 10.0),
    seed=st.integers(0, 10_000),
)
def test_umeyama_recovers_similarity(s: float, seed: int) -> None:
    rng = np.random.default_rng(seed)
    R = Rotation.random(random_state=seed).as_matrix()
    t = rng.normal(size=3)
    src = rng.normal(size=(20, 3))
    dst = s * src @ R.T + t
    s2, R2, t2 = g.umeyama(src, dst)
    assert s2 == pytest.approx(s, rel=1e-9)
    assert np.allclose(R2, R, atol=1e-9) and np.allclose(t2, t, atol=1e-8)


def test_umeyama_rejects_degenerate() -> None:
    with pytest.raises(ValueError, match="collinear"):
        g.umeyama(np.c_[np.arange(5.0), np.zeros(5), np.zeros(5)], np.random.default_rng(0).normal(size=(5, 3)))
    with pytest.raises(ValueError, match="non-finite"):
        g.umeyama(np.full((4, 3), np.nan), np.zeros((4, 3)))


def test_sim3_pose_mapping_matches_point_mapping() -> None:
    s, R, t = 2.0, g.rpy_to_R(0.1, -0.2, 0.7), np.array([0.5, -1.0, 2.0])
    T = g.look_at_T_world_cam([1.0, 1.0, 1.0], [0.0, 0.0, 0.0])
    T2 = g.sim3_apply_to_pose(s, R, t, T)
    assert np.allclose(T2[:3, 3], s * R @ T[:3, 3] + t)
    assert np.allclose(T2[:3, :3].T @ T2[:3, :3], np.eye(3))
    assert g.rotation_angle_rad(T2[:3, :3], R @ T[:3, :3]) == pytest.approx(0.0, abs=1e-7)


def test_rpy_round_trip_and_wrap() -> None:
    r, p, y = g.R_to_rpy(g.rpy_to_R(0.1, -0.3, 2.5))
    assert (r, p, y) == pytest.approx((0.1, -0.3, 2.5))
    assert g.wrap_angle(3 * np.pi) == pytest.approx(-np.pi)
    q = g.R_to_quat_xyzw(g.rpy_to_R(0, 0, np.pi / 2))
    assert np.allclose(np.abs(q), [0, 0, np.sqrt(0.5), np.sqrt(0.5)])


def test_intrinsics_dict_and_scale() -> None:
    c = g.CameraIntrinsics.from_fov(320, 240, np.deg2rad(90))
    assert c.fx == pytest.approx(160.0)
    assert g.CameraIntrinsics.from_dict(c.to_dict()) == c
    h = c.scaled(0.5)
    assert (h.width, h.height, h.cx) == (160, 120, 80.0)
