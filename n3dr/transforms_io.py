"""nerfstudio / instant-ngp ``transforms.json`` writing (OpenGL camera convention at this edge).

The fusion issue will write location-aware poses through the same function; today the demo
uses it to hand the SfM cameras (``cameras.json`` of ``n3dr sfm``) to ``n3dr reconstruct``.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from n3dr.errors import InputError
from n3dr.geometry import CameraIntrinsics, opencv_to_opengl
from n3dr.session import atomic_write_json


@dataclass(frozen=True)
class PosedImage:
    """An image file with its OpenCV camera-to-world pose (4, 4) and intrinsics."""

    path: Path
    T_world_cam: np.ndarray
    camera: CameraIntrinsics


def transforms_dict(images: Sequence[PosedImage], relative_to: Path) -> dict:
    """The transforms.json content: per-frame intrinsics, OpenGL ``transform_matrix``, relative paths."""
    frames = []
    for im in images:
        T = np.asarray(im.T_world_cam, dtype=float)
        if T.shape != (4, 4) or not np.isfinite(T).all():
            raise InputError(f"pose of {im.path} is not a finite 4x4 matrix")
        c = im.camera
        frames.append({
            "file_path": Path(os.path.relpath(im.path, relative_to)).as_posix(),
            "transform_matrix": opencv_to_opengl(T).tolist(),
            "fl_x": c.fx, "fl_y": c.fy, "cx": c.cx, "cy": c.cy, "w": c.width, "h": c.height,
            "k1": c.dist[0], "k2": c.dist[1], "p1": c.dist[2], "p2": c.dist[3],
        })
    return {"camera_model": "OPENCV", "frames": frames}


def write_transforms(images: Sequence[PosedImage], out_path: Path) -> Path:
    """Write ``out_path`` (transforms.json) atomically; file paths relative to its folder."""
    if not images:
        raise InputError(f"no posed images to write into {out_path}")
    atomic_write_json(out_path, transforms_dict(images, out_path.parent))
    return out_path


def sfm_cameras_to_dataset(cameras_json: Path, image_root: Path, out_dir: Path, *, test_every: int = 10) -> tuple[int, int]:
    """Split the registered cameras of ``n3dr sfm`` into ``transforms.json`` / ``transforms_test.json``.

    Every ``test_every``-th camera (in capture order) is held out for metrics; 0 holds out none.
    Images are linked (symlinks, nothing copied) as ``out_dir/images/uav<k>_<n>.png`` so that
    every frame has a unique basename (renders are named after it). Returns ``(n_train, n_test)``.
    """
    try:
        data = json.loads(Path(cameras_json).read_text())
        cams = data["cameras"]
    except (OSError, ValueError, KeyError) as e:
        raise InputError(f"cannot read SfM cameras from {cameras_json}: {e}") from None
    posed = []
    for c in cams:
        k = c["camera"]
        model, p = k["model"], k["params"]
        if model == "PINHOLE":
            intr = CameraIntrinsics(int(k["width"]), int(k["height"]), p[0], p[1], p[2], p[3])
        elif model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL"):
            d = (p[3], 0.0, 0.0, 0.0) if model == "SIMPLE_RADIAL" else (0.0, 0.0, 0.0, 0.0)
            intr = CameraIntrinsics(int(k["width"]), int(k["height"]), p[0], p[0], p[1], p[2], d)
        elif model == "OPENCV":
            intr = CameraIntrinsics(int(k["width"]), int(k["height"]), p[0], p[1], p[2], p[3], tuple(p[4:8]))
        else:
            raise InputError(f"camera model {model} of {c['name']} is not supported for NeRF export")
        src = (Path(image_root) / c["name"]).resolve()
        link = out_dir / "images" / Path(c["name"]).as_posix().replace("/", "_")
        link.parent.mkdir(parents=True, exist_ok=True)
        if link.is_symlink() or link.exists():
            link.unlink()
        link.symlink_to(os.path.relpath(src, link.parent))
        posed.append(PosedImage(link, np.asarray(c["T_world_cam"], float), intr))
    posed.sort(key=lambda im: str(im.path))
    test = [im for i, im in enumerate(posed) if test_every and i % test_every == test_every // 2]
    train = [im for im in posed if not any(im is t for t in test)]
    out_dir.mkdir(parents=True, exist_ok=True)
    write_transforms(train, out_dir / "transforms.json")
    if test:
        write_transforms(test, out_dir / "transforms_test.json")
    return len(train), len(test)
