"""Rigid and similarity transforms, camera models and yaw math. Pure functions.

Conventions (stated once, converted at the edges):

* World frame: right-handed, z up, metres. The lab floor is z = 0.
* Camera frame: **OpenCV** — x right, y down, z forward (the optical axis).
  nerfstudio / instant-ngp ``transforms.json`` uses **OpenGL** (x right, y up,
  z back); convert with :func:`opencv_to_opengl` / :func:`opengl_to_opencv`.
* A pose ``T_a_b`` is a 4x4 homogeneous matrix mapping points in frame ``b`` to
  frame ``a``: ``p_a = T_a_b @ p_b``. ``T_world_cam`` is a camera-to-world pose.
* Quaternions are ``(x, y, z, w)`` (scipy / cflib order) unless a name says ``wxyz``.
* Yaw is about world +z, radians, 0 along +x, counter-clockwise positive.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

_GL_FROM_CV = np.diag([1.0, -1.0, -1.0, 1.0])


def make_T(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Homogeneous transform from rotation ``R`` (3, 3) and translation ``t`` (3,). Returns (4, 4)."""
    T = np.eye(4)
    T[:3, :3] = np.asarray(R, dtype=float)
    T[:3, 3] = np.asarray(t, dtype=float).reshape(3)
    return T


def invert_T(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms ``T`` (..., 4, 4), using R^T rather than a general inverse."""
    T = np.asarray(T, dtype=float)
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    Rt = np.swapaxes(R, -1, -2)
    out = np.zeros_like(T)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, t)
    out[..., 3, 3] = 1.0
    return out


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply ``T`` (4, 4) to ``points`` (N, 3). Returns (N, 3)."""
    points = np.asarray(points, dtype=float)
    return points @ T[:3, :3].T + T[:3, 3]


def quat_xyzw_to_R(q_xyzw: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) from unit quaternions (..., 4) in (x, y, z, w) order."""
    return Rotation.from_quat(np.asarray(q_xyzw, dtype=float)).as_matrix()


def R_to_quat_xyzw(R: np.ndarray) -> np.ndarray:
    """Unit quaternions (..., 4) in (x, y, z, w) order from rotation matrices (..., 3, 3)."""
    return Rotation.from_matrix(np.asarray(R, dtype=float)).as_quat()


def rpy_to_R(roll_rad: float, pitch_rad: float, yaw_rad: float) -> np.ndarray:
    """Body-to-world rotation (3, 3) from intrinsic Z-Y-X (yaw, pitch, roll) angles, as the Crazyflie uses."""
    return Rotation.from_euler("ZYX", [yaw_rad, pitch_rad, roll_rad]).as_matrix()


def R_to_rpy(R: np.ndarray) -> tuple[float, float, float]:
    """Inverse of :func:`rpy_to_R`: returns ``(roll_rad, pitch_rad, yaw_rad)``."""
    yaw, pitch, roll = Rotation.from_matrix(np.asarray(R, dtype=float)).as_euler("ZYX")
    return float(roll), float(pitch), float(yaw)


def quat_xyzw_to_rpy(q: tuple[float, float, float, float]) -> tuple[float, float, float]:
    """``(roll, pitch, yaw)`` rad (intrinsic Z-Y-X, :func:`R_to_rpy`) of a quaternion
    (x, y, z, w), in closed form: every pose of the stream (~100 Hz per body) goes through it on the
    event loop, and scipy's ``Rotation`` took 0.4 ms a pose (5.1 of the daemon's 15 CPU-s in a
    static mission, profiled)."""
    x, y, z, w = (float(v) for v in q)
    n = math.sqrt(x * x + y * y + z * z + w * w) or 1.0
    x, y, z, w = x / n, y / n, z / n, w / n
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2.0 * (w * y - z * x))))
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return roll, pitch, yaw


def wrap_angle(angle_rad: np.ndarray | float) -> np.ndarray | float:
    """Wrap angles to [-pi, pi)."""
    return (np.asarray(angle_rad) + np.pi) % (2.0 * np.pi) - np.pi


def yaw_towards(position_m: np.ndarray, target_m: np.ndarray) -> float:
    """Yaw (rad) that points the body +x axis from ``position_m`` (3,) at ``target_m`` (3,).

    ψ = atan2(y_target − y, x_target − x), as in the paper's Algorithm 1.
    """
    d = np.asarray(target_m, dtype=float) - np.asarray(position_m, dtype=float)
    return float(np.arctan2(d[1], d[0]))


def look_at_T_world_cam(
    eye_m: np.ndarray, target_m: np.ndarray, up: np.ndarray = (0.0, 0.0, 1.0)
) -> np.ndarray:
    """OpenCV camera-to-world pose (4, 4) at ``eye_m`` (3,) looking at ``target_m`` (3,).

    The camera's +z points at the target, +x is ``forward × up`` (right) and +y is
    down. Raises ``ValueError`` when ``eye`` equals ``target`` or looks along ``up``.
    """
    eye = np.asarray(eye_m, dtype=float)
    z = np.asarray(target_m, dtype=float) - eye
    n = np.linalg.norm(z)
    if n < 1e-12:
        raise ValueError("look_at: eye and target coincide")
    z /= n
    x = np.cross(z, np.asarray(up, dtype=float))
    nx = np.linalg.norm(x)
    if nx < 1e-9:
        raise ValueError("look_at: viewing direction is parallel to up")
    x /= nx
    y = np.cross(z, x)
    return make_T(np.stack([x, y, z], axis=1), eye)


def opencv_to_opengl(T_world_cam_cv: np.ndarray) -> np.ndarray:
    """Convert camera-to-world poses (..., 4, 4) from OpenCV to OpenGL camera axes."""
    return np.asarray(T_world_cam_cv, dtype=float) @ _GL_FROM_CV


def opengl_to_opencv(T_world_cam_gl: np.ndarray) -> np.ndarray:
    """Convert camera-to-world poses (..., 4, 4) from OpenGL to OpenCV camera axes."""
    return np.asarray(T_world_cam_gl, dtype=float) @ _GL_FROM_CV


def body_to_camera_mount(pitch_down_rad: float = 0.0, offset_m: np.ndarray = (0.0, 0.0, 0.0)) -> np.ndarray:
    """``T_body_cam`` (4, 4) for a forward-looking camera on a body with x forward, y left, z up.

    The camera looks along body +x, tilted down by ``pitch_down_rad``; ``offset_m`` is the
    camera centre in the body frame.
    """
    # Camera axes expressed in body frame for a level, forward-looking camera.
    R_body_cam = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    tilt = Rotation.from_euler("y", pitch_down_rad).as_matrix()  # nose-down is +pitch about body y
    return make_T(tilt @ R_body_cam, np.asarray(offset_m, dtype=float))


def pose_from_position_yaw(position_m: np.ndarray, yaw_rad: float) -> np.ndarray:
    """Level body-to-world pose ``T_world_body`` (4, 4) from a position (3,) and a yaw."""
    return make_T(rpy_to_R(0.0, 0.0, yaw_rad), position_m)


def umeyama(
    src: np.ndarray, dst: np.ndarray, *, with_scale: bool = True
) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares similarity ``dst ≈ s R src + t`` (Umeyama 1991).

    Args:
        src: (N, 3) points, N >= 3 and not collinear.
        dst: (N, 3) corresponding points.
        with_scale: estimate ``s``; otherwise ``s = 1`` (rigid fit).

    Returns:
        ``(s, R (3, 3), t (3,))``. Raises ``ValueError`` on degenerate input.
    """
    src = np.asarray(src, dtype=float)
    dst = np.asarray(dst, dtype=float)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3:
        raise ValueError(f"umeyama: shapes must be (N, 3) and equal, got {src.shape} and {dst.shape}")
    if src.shape[0] < 3:
        raise ValueError("umeyama: need at least 3 correspondences")
    if not (np.isfinite(src).all() and np.isfinite(dst).all()):
        raise ValueError("umeyama: non-finite coordinates")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    var_s = (xs**2).sum() / len(src)
    if var_s < 1e-18:
        raise ValueError("umeyama: source points coincide")
    cov = xd.T @ xs / len(src)
    U, D, Vt = np.linalg.svd(cov)
    if D[1] < 1e-12 * max(D[0], 1e-300):
        raise ValueError("umeyama: points are collinear")
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1.0
    R = U @ S @ Vt
    s = float(np.trace(np.diag(D) @ S) / var_s) if with_scale else 1.0
    t = mu_d - s * R @ mu_s
    return s, R, t


def sim3_matrix(s: float, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """4x4 similarity matrix ``[[s R, t], [0, 1]]``."""
    T = make_T(R, t)
    T[:3, :3] *= s
    return T


def sim3_apply_to_pose(s: float, R: np.ndarray, t: np.ndarray, T_world_cam: np.ndarray) -> np.ndarray:
    """Map camera-to-world poses (..., 4, 4) through the similarity; rotations stay orthonormal."""
    T = np.array(T_world_cam, dtype=float, copy=True)
    T[..., :3, :3] = R @ T[..., :3, :3]
    T[..., :3, 3] = s * np.einsum("ij,...j->...i", R, T[..., :3, 3]) + t
    return T


def rotation_angle_rad(R_a: np.ndarray, R_b: np.ndarray) -> np.ndarray:
    """Geodesic angle (rad) between rotations (..., 3, 3)."""
    Rd = np.einsum("...ji,...jk->...ik", R_a, R_b)
    c = (np.trace(Rd, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.arccos(np.clip(c, -1.0, 1.0))


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole camera with optional OpenCV radial-tangential distortion.

    ``dist`` is ``(k1, k2, p1, p2)`` as in OpenCV / COLMAP ``OPENCV``; zeros = pinhole.
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    dist: tuple[float, float, float, float] = field(default=(0.0, 0.0, 0.0, 0.0))

    @property
    def K(self) -> np.ndarray:
        """3x3 calibration matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @staticmethod
    def from_fov(width: int, height: int, hfov_rad: float) -> CameraIntrinsics:
        """Square-pixel camera with the principal point at the image centre."""
        f = 0.5 * width / np.tan(0.5 * hfov_rad)
        return CameraIntrinsics(width, height, f, f, width / 2.0, height / 2.0)

    def scaled(self, factor: float) -> CameraIntrinsics:
        """The same camera for an image resized by ``factor``."""
        return CameraIntrinsics(
            round(self.width * factor),
            round(self.height * factor),
            self.fx * factor,
            self.fy * factor,
            self.cx * factor,
            self.cy * factor,
            self.dist,
        )

    def to_dict(self) -> dict:
        return {
            "width": self.width,
            "height": self.height,
            "fx": self.fx,
            "fy": self.fy,
            "cx": self.cx,
            "cy": self.cy,
            "dist": list(self.dist),
        }

    @staticmethod
    def from_dict(d: dict) -> CameraIntrinsics:
        return CameraIntrinsics(
            int(d["width"]),
            int(d["height"]),
            float(d["fx"]),
            float(d["fy"]),
            float(d["cx"]),
            float(d["cy"]),
            tuple(float(v) for v in d.get("dist", (0.0, 0.0, 0.0, 0.0))),
        )


def project_points(
    K: np.ndarray, T_world_cam: np.ndarray, points_world: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Project world points (N, 3) through an OpenCV pinhole camera.

    Returns ``(uv (N, 2) pixels, depth (N,) metres along +z)``; points behind the camera
    have depth <= 0 and meaningless ``uv``.
    """
    p_cam = transform_points(invert_T(T_world_cam), points_world)
    z = p_cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (p_cam[:, :2] / z[:, None]) @ np.asarray(K)[:2, :2].T + np.asarray(K)[:2, 2]
    return uv, z
