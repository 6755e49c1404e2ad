"""Interface 6: the transforms.json "n3dr" block → ImageSet.meta, object-centred normalisation, world-frame exports."""

from __future__ import annotations

import json

import numpy as np
import pytest

from n3dr.errors import InputError
from n3dr.nerf.data import OBJECT_RADIUS_UNITS, load_dataset_dir, object_normalization
from n3dr.nerf.synthetic import write_sphere_dataset

OFFSET_M = np.array([1.5, -0.7, 1.0])  # the sphere's centre in the "lab" frame


def _to_world_frame(d, pose_source="fused"):
    """Move the sphere dataset (sphere at the origin) to OFFSET_M and add the n3dr block."""
    for name in ("transforms.json", "transforms_test.json"):
        doc = json.loads((d / name).read_text())
        for fr in doc["frames"]:
            T = np.asarray(fr["transform_matrix"])
            T[:3, 3] += OFFSET_M  # OpenGL or OpenCV: the camera centre is the same
            fr["transform_matrix"] = T.tolist()
            fr["pose_source"] = "uav"
        doc["n3dr"] = {"frame": "world", "units": "m", "pose_source": pose_source,
                       "object_center_m": OFFSET_M.tolist(), "object_radius_m": 0.3,
                       "object_bbox_m": [(OFFSET_M - 0.3).tolist(), (OFFSET_M + 0.3).tolist()]}
        (d / name).write_text(json.dumps(doc))
    return d


def test_meta_is_empty_without_the_block(sphere_dir):
    s = load_dataset_dir(sphere_dir).train
    assert s.meta == {} and object_normalization(s.meta) is None


def test_block_lands_in_meta_and_centres_the_normalisation(tmp_path):
    d = _to_world_frame(write_sphere_dataset(tmp_path, n_train=4, n_test=1, width_px=8, height_px=8))
    s = load_dataset_dir(d).train
    assert s.meta["pose_source"] == "fused" and s.meta["frame"] == "world"
    assert s.meta["frame_pose_sources"] == ["uav"] * 4
    n = object_normalization(s.meta)
    np.testing.assert_allclose(n.center, OFFSET_M)
    assert n.scale == pytest.approx(OBJECT_RADIUS_UNITS / 0.3)
    # the object's bounding sphere lands inside the unit box the cpu preset samples
    np.testing.assert_allclose(n.points_to_world(np.zeros(3)), OFFSET_M)


@pytest.mark.parametrize("bad,match", [({"object_center_m": [0, 1]}, "3 finite"),
                                       ({"object_center_m": [0, 0, 0], "object_radius_m": -1}, "positive"),
                                       ("x", "must be an object")])
def test_bad_block_is_a_typed_error(tmp_path, bad, match):
    d = write_sphere_dataset(tmp_path, n_train=2, n_test=1, width_px=8, height_px=8)
    doc = json.loads((d / "transforms.json").read_text())
    doc["n3dr"] = bad
    (d / "transforms.json").write_text(json.dumps(doc))
    with pytest.raises(InputError, match=match):
        load_dataset_dir(d)


def test_reconstruct_exports_in_the_world_frame(tmp_path):
    """The exported cloud of a world-frame dataset lies around the object in metres, not around the origin."""
    import torch

    from n3dr.nerf.config import NerfConfig
    from n3dr.nerf.pipeline import reconstruct

    torch.set_num_threads(1)
    d = _to_world_frame(write_sphere_dataset(tmp_path / "d", n_train=8, n_test=1, width_px=24, height_px=24))
    cfg = NerfConfig(preset="test", camera_opt="off", threads=1, max_iters=300, export_video=False, point_cloud_views=4,
                     export_scale=1.0)  # 24-px renders: at 12 px the depth checks between views are too coarse
    run = tmp_path / "run"
    m = reconstruct(d, cfg, run, lpips_net=None)
    assert m["export"].get("points", 0) > 50, m["export"]
    norm = json.loads((run / "run.json").read_text())["normalization"]
    np.testing.assert_allclose(norm["center"], OFFSET_M)
    import open3d as o3d

    pts = np.asarray(o3d.io.read_point_cloud(str(run / "point_cloud.ply")).points)
    assert len(pts) > 50
    r = np.linalg.norm(pts - OFFSET_M, axis=1)
    # a 300-step, 24-px NeRF: its surface within 10 cm of the 0.3 m sphere, far from the origin (1.8 m away).
    # Its density is soft (median depths reach up to 15 cm into the sphere); the multi-view filter drops
    # the fog outside it that used to balance the median (0.22 m kept, raw 0.24 m with 10 % beyond 0.44 m)
    assert abs(np.median(r) - 0.3) < 0.1, np.median(r)
