"""transforms.json export: OpenGL poses, relative paths, train/test split."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from n3dr.errors import InputError
from n3dr.geometry import CameraIntrinsics, look_at_T_world_cam, opengl_to_opencv
from n3dr.transforms_io import PosedImage, sfm_cameras_to_dataset, write_transforms

CAM = CameraIntrinsics(324, 244, 183.0, 184.0, 162.0, 122.0)


def test_write_transforms_round_trips_pose_and_paths(tmp_path: Path) -> None:
    T = look_at_T_world_cam([1.0, 0.5, 1.2], [0.0, 0.0, 1.0])
    img = tmp_path / "session" / "images" / "uav0" / "00000.png"
    out = tmp_path / "session" / "sfm" / "final" / "transforms.json"
    write_transforms([PosedImage(img, T, CAM)], out)
    d = json.loads(out.read_text())
    fr = d["frames"][0]
    assert fr["file_path"] == "../../images/uav0/00000.png"
    assert (out.parent / fr["file_path"]).resolve() == img.resolve()
    assert np.allclose(opengl_to_opencv(np.array(fr["transform_matrix"])), T)
    assert (fr["fl_x"], fr["fl_y"], fr["w"], fr["h"]) == (183.0, 184.0, 324, 244)


def test_non_finite_pose_rejected(tmp_path: Path) -> None:
    T = np.eye(4)
    T[0, 3] = np.nan
    with pytest.raises(InputError, match="finite"):
        write_transforms([PosedImage(tmp_path / "a.png", T, CAM)], tmp_path / "t.json")
    with pytest.raises(InputError, match="no posed images"):
        write_transforms([], tmp_path / "t.json")


def test_sfm_cameras_split(tmp_path: Path) -> None:
    cams = []
    for i in range(20):
        a = 2 * np.pi * i / 20
        T = look_at_T_world_cam([np.cos(a), np.sin(a), 1.0], [0.0, 0.0, 1.0])
        cams.append({"name": f"uav0/{i:05d}.png", "T_world_cam": T.tolist(),
                     "camera": {"model": "PINHOLE", "width": 324, "height": 244, "params": [183.0, 183.0, 162.0, 122.0]}})
    (tmp_path / "cameras.json").write_text(json.dumps({"cameras": cams}))
    n_train, n_test = sfm_cameras_to_dataset(tmp_path / "cameras.json", tmp_path / "images", tmp_path / "ds", test_every=10)
    assert (n_train, n_test) == (18, 2)
    test = json.loads((tmp_path / "ds" / "transforms_test.json").read_text())["frames"]
    assert [f["file_path"] for f in test] == ["images/uav0_00005.png", "images/uav0_00015.png"]
    # Links, not copies, pointing at the session's images.
    link = tmp_path / "ds" / "images" / "uav0_00005.png"
    assert link.is_symlink() and link.resolve() == (tmp_path / "images" / "uav0" / "00005.png").resolve()
    with pytest.raises(InputError, match="cannot read"):
        sfm_cameras_to_dataset(tmp_path / "missing.json", tmp_path, tmp_path / "x")
