"""Dataset loading: transforms.json (OpenGL → OpenCV), intrinsics, COLMAP text models, errors."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from n3dr.errors import InputError, NotBuiltError
from n3dr.geometry import look_at_T_world_cam, opencv_to_opengl
from n3dr.nerf.data import (
    fit_normalization,
    focus_point,
    load_cameras,
    load_colmap,
    load_dataset_dir,
)


def _write_set(d, poses_cv, img_w=8, img_h=6, **meta):
    (d / "images").mkdir(parents=True, exist_ok=True)
    frames = []
    for i, T in enumerate(poses_cv):
        img = np.full((img_h, img_w, 3), 40 * i, np.uint8)
        img[0, 0] = (0, 0, 255)  # BGR red
        cv2.imwrite(str(d / "images" / f"{i}.png"), img)
        frames.append({"file_path": f"images/{i}", "transform_matrix": opencv_to_opengl(T).tolist()})
    (d / "transforms.json").write_text(json.dumps({**meta, "frames": frames}))


def test_transforms_json_converts_poses_and_intrinsics(tmp_path):
    T = look_at_T_world_cam(np.array([1.0, 0, 0.5]), np.zeros(3))
    _write_set(tmp_path, [T, T], camera_angle_x=2 * np.arctan(0.5), w=16, h=12)
    s = load_dataset_dir(tmp_path).train
    np.testing.assert_allclose(s.T_world_cam[0], T, atol=1e-12)
    c = s.intrinsics[0]
    # the file is 8x6 but the json says 16x12 with fx = 0.5 * 16 / tan(atan(0.5)) = 16 → halved
    assert (c.width, c.height) == (8, 6) and c.fx == pytest.approx(8.0) and c.cx == pytest.approx(4.0)
    assert tuple(s.images[0, 0, 0]) == (255, 0, 0)  # RGB order inside n3dr.nerf
    assert s.file_paths == ["images/0", "images/1"]


def test_load_cameras_without_images(tmp_path):
    T = look_at_T_world_cam(np.array([0, 2.0, 0]), np.zeros(3))
    p = tmp_path / "cams.json"
    p.write_text(json.dumps({"fl_x": 50, "w": 40, "h": 30, "frames": [{"file_path": "x/a.png", "transform_matrix": opencv_to_opengl(T).tolist()}]}))
    poses, cams, files = load_cameras(p)
    np.testing.assert_allclose(poses[0], T, atol=1e-12)
    assert cams[0].fy == 50 and cams[0].cx == 20 and files == ["x/a.png"]


def test_bad_inputs_raise_typed_errors(tmp_path):
    with pytest.raises(InputError, match="neither transforms.json nor a COLMAP model"):
        load_dataset_dir(tmp_path)
    (tmp_path / "transforms.json").write_text("{not json")
    with pytest.raises(InputError, match="cannot read"):
        load_dataset_dir(tmp_path)
    (tmp_path / "transforms.json").write_text(json.dumps({"fl_x": 1, "frames": [{"file_path": "missing.png", "transform_matrix": np.eye(4).tolist()}]}))
    with pytest.raises(InputError, match="does not exist"):
        load_dataset_dir(tmp_path)
    s = tmp_path / "session"
    s.mkdir()
    (s / "frames.jsonl").write_text("")
    with pytest.raises(NotBuiltError, match="fusion"):
        load_dataset_dir(s)


def test_colmap_text_model(tmp_path):
    model = tmp_path / "sparse" / "0"
    model.mkdir(parents=True)
    (tmp_path / "images").mkdir()
    for n in ("a.png", "b.png"):
        cv2.imwrite(str(tmp_path / "images" / n), np.zeros((20, 30, 3), np.uint8))
    (model / "cameras.txt").write_text("1 PINHOLE 30 20 25 26 15 10\n")
    # image b: identity rotation, camera centre (0, 0, -2) → t = -R C = (0, 0, 2)
    (model / "images.txt").write_text(
        "1 1 0 0 0 0 0 0 1 a.png\n\n"
        "2 0.7071067811865476 0 0.7071067811865476 0 0 0 2 1 b.png\n\n"
    )
    (model / "points3D.txt").write_text("")
    s = load_colmap(model, tmp_path / "images")
    assert s.file_paths == ["a.png", "b.png"]
    np.testing.assert_allclose(s.T_world_cam[0], np.eye(4), atol=1e-9)
    Rb = s.T_world_cam[1][:3, :3]
    # quaternion (w, x, y, z) = (cos 45°, 0, sin 45°, 0): 90° about y (cam_from_world)
    np.testing.assert_allclose(Rb.T @ np.array([1.0, 0, 0]), [0, 0, -1], atol=1e-9)
    np.testing.assert_allclose(s.T_world_cam[1][:3, 3], -Rb @ np.array([0, 0, 2.0]), atol=1e-9)
    assert s.intrinsics[0].fx == 25 and s.intrinsics[0].cy == 10


def test_focus_point_and_normalization():
    target = np.array([1.0, 2.0, 3.0])
    rng = np.random.default_rng(0)
    poses = np.stack([look_at_T_world_cam(target + 2.5 * v / np.linalg.norm(v), target) for v in rng.normal(size=(12, 3))])
    np.testing.assert_allclose(focus_point(poses), target, atol=1e-9)
    n = fit_normalization(poses, camera_distance=2.0)
    assert n.scale == pytest.approx(2.0 / 2.5)
    T = n.poses_to_norm(poses)
    np.testing.assert_allclose(np.linalg.norm(T[:, :3, 3], axis=-1), 2.0, atol=1e-9)
    np.testing.assert_allclose(n.poses_to_world(T), poses, atol=1e-12)
