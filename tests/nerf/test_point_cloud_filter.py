"""The exported cloud keeps what several views agree on: multi-view depth consistency and the object box."""

from __future__ import annotations

import numpy as np

from n3dr.geometry import CameraIntrinsics
from n3dr.nerf.data import SceneNormalization
from n3dr.nerf.export import multiview_consistency
from n3dr.nerf.pipeline import object_box_norm

W = H = 32
CAM = CameraIntrinsics(W, H, 32.0, 32.0, 16.0, 16.0)
R_DOWN = np.diag([1.0, -1.0, -1.0])  # OpenCV camera looking down −z of the world


def _view(cx: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pose (3, 4) of a camera at (cx, 0, 2) looking down, and its depth / accumulation of the plane z = 0."""
    c = np.array([cx, 0.0, 2.0])
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    dc = np.stack([(u - CAM.cx) / CAM.fx, (v - CAM.cy) / CAM.fy, np.ones_like(u)], -1)
    d = dc @ R_DOWN.T
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    t = -c[2] / d[..., 2]  # ray distance to z = 0
    return np.concatenate([R_DOWN, c[:, None]], 1), t, np.ones((H, W))


def test_fog_in_front_of_a_surface_is_contradicted_and_the_surface_confirmed():
    views = [_view(-0.3), _view(0.0), _view(0.3)]
    poses = np.stack([v[0] for v in views])
    depths = np.stack([v[1] for v in views])
    accs = np.stack([v[2] for v in views])
    on_plane = np.array([[0.1, 0.05, 0.0], [-0.2, 0.1, 0.0]])
    fog = np.array([[0.1, 0.05, 0.8], [-0.2, 0.1, 0.5]])  # seen by view 1 only, the others see the plane behind
    pts = np.concatenate([on_plane, fog])
    conf, contra = multiview_consistency(pts, np.array([1, 1, 1, 1]), poses, [CAM] * 3, depths, accs, tol=0.03)
    assert list(conf[:2]) == [2, 2] and list(contra[:2]) == [0, 0]
    assert list(conf[2:]) == [0, 0] and list(contra[2:]) == [2, 2]
    # a point behind the surface (occluded in the other views) is neither confirmed nor contradicted
    conf, contra = multiview_consistency(np.array([[0.0, 0.0, -0.5]]), np.array([1]), poses, [CAM] * 3, depths, accs, 0.03)
    assert conf[0] == 0 and contra[0] == 0
    # a view that sees nothing there (accumulation ≤ 0.5) sees through the point
    accs[0] = 0.0
    conf, contra = multiview_consistency(on_plane, np.array([1, 1]), poses, [CAM] * 3, depths, accs, 0.03)
    assert list(conf) == [1, 1] and list(contra) == [1, 1]


def test_object_box_in_the_normalised_frame_with_margin():
    norm = SceneNormalization((0.0, 0.0, 1.0), 2.0)
    lo, hi = object_box_norm({"object_bbox_m": [[-0.1, -0.2, 0.9], [0.1, 0.2, 1.1]]}, norm, margin_m=0.01)
    np.testing.assert_allclose(lo, [-0.22, -0.42, -0.22])
    np.testing.assert_allclose(hi, [0.22, 0.42, 0.22])
    assert object_box_norm({}, norm) is None
