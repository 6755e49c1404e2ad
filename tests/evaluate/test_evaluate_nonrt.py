"""The non-RT NeRF of an experiment cell: its dataset round-trips through the NeRF's own loader."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from n3dr.errors import InputError
from n3dr.evaluate.nonrt import write_cell_dataset
from n3dr.evaluate.pool import Pool, PoolImage, PoolSpec
from n3dr.geometry import CameraIntrinsics, pose_from_position_yaw, yaw_towards
from n3dr.nerf.data import load_transforms, object_normalization
from n3dr.planning.orbit import OrbitPlan


def _pool(tmp_path: Path, n: int = 4, size_m=(0.55, 0.20, 0.21)) -> tuple[Pool, dict[str, np.ndarray]]:
    session = tmp_path / "session"
    (session / "images").mkdir(parents=True)
    cam = CameraIntrinsics(32, 24, 20.0, 20.0, 16.0, 12.0, (0.01, 0.0, 0.0, 0.0))
    centre = np.array([0.1, -0.2, 1.0])
    images, poses = [], {}
    for i in range(n):
        key = f"uav{i % 2}/{i:06d}.png"
        (session / "images" / key).parent.mkdir(exist_ok=True)
        cv2.imwrite(str(session / "images" / key), np.full((24, 32), 40 * i, np.uint8))
        az = 2 * np.pi * i / n
        p = centre + np.array([0.7 * np.cos(az), 0.7 * np.sin(az), 0.05 * (i % 2)])
        T = pose_from_position_yaw(p, yaw_towards(p, centre))
        poses[key] = T
        images.append(PoolImage(key, i % 2, 0, i // 2, az, tuple(p), 0.0, T, T, str(tmp_path / "f.npz")))
    plan = OrbitPlan(tuple(centre), 0.7, (1.0,), float(np.linalg.norm(np.asarray(size_m) / 2)), size_m, "config")
    pool = Pool(PoolSpec(), tmp_path, session, images, cam, plan, (centre - 0.5, centre + 0.5))
    return pool, poses


def test_cell_dataset_round_trips_poses_intrinsics_and_the_object_box(tmp_path) -> None:
    pool, poses = _pool(tmp_path)
    poses[pool.images[2].key] = np.full((4, 4), np.nan)  # a NaN pose is left out, not written
    ds = write_cell_dataset(pool, pool.images, poses, tmp_path / "ds", pose_source="fused")
    s = load_transforms(ds / "transforms.json")
    kept = [im for im in sorted(pool.images, key=lambda im: (im.order, im.uav)) if im.key != pool.images[2].key]
    assert len(s) == len(kept) == 3
    for T, im in zip(s.T_world_cam, kept, strict=True):
        np.testing.assert_allclose(T, poses[im.key], atol=1e-9)  # OpenCV in, OpenCV out (OpenGL on disk)
    assert s.intrinsics[0].fx == 20.0 and s.intrinsics[0].dist[0] == pytest.approx(0.01)
    assert s.images.shape[1:3] == (24, 32)
    m = s.meta
    assert m["frame"] == "world" and m["pose_source"] == "fused"
    lo, hi = (np.asarray(b) for b in m["object_bbox_m"])
    np.testing.assert_allclose(hi - lo, [0.55, 0.20, 0.21], atol=1e-12)
    np.testing.assert_allclose((lo + hi) / 2, [0.1, -0.2, 1.0], atol=1e-12)
    norm = object_normalization(m)  # the NeRF centres on the object and scales its sphere to 0.75
    assert norm is not None and norm.scale == pytest.approx(0.75 / np.linalg.norm([0.275, 0.10, 0.105]))


def test_cell_dataset_needs_an_object_box_and_two_posed_images(tmp_path) -> None:
    pool, poses = _pool(tmp_path)
    with pytest.raises(InputError, match="only 1 of 4"):
        write_cell_dataset(pool, pool.images, {pool.images[0].key: poses[pool.images[0].key]}, tmp_path / "a")
    pool.orbit = OrbitPlan((0.0, 0.0, 1.0), 1.0, (1.0,), 0.3, None, "fixed")
    with pytest.raises(InputError, match="no object box"):
        write_cell_dataset(pool, pool.images, poses, tmp_path / "b")
