"""The NeRF dataset of a fused session (interface 6): transforms.json files with the ``"n3dr"`` block.

nerfstudio / instant-ngp conventions: OpenGL ``transform_matrix`` (camera → world), per-frame
intrinsics (``fl_x, fl_y, cx, cy, w, h, k1, k2, p1, p2``), ``camera_model: OPENCV``; per frame
also ``pose_source`` (sfm | uav), ``uav``, ``registered`` and ``split``. Images are linked (not
copied) as ``images/uav<k>_<n>.png`` beside the file, so every frame has a unique basename
(renders are named after it). Everything round-trips through :func:`n3dr.nerf.data.load_transforms`.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from n3dr.errors import InputError
from n3dr.fusion.fuse import FusedFrame, FusionResult
from n3dr.geometry import opencv_to_opengl
from n3dr.session import atomic_write_json


def n3dr_block(result: FusionResult) -> dict:
    """The top-level ``"n3dr"`` object (docs/architecture.md, interface 6)."""
    return {
        "frame": "world", "units": "m", "pose_source": result.pose_source,
        "object_center_m": [float(v) for v in result.object_center_m],
        "object_radius_m": float(result.object_radius_m),
        "object_bbox_m": np.asarray(result.object_bbox_m, float).tolist(),
        "object_source": result.object_source, "alignment": result.alignment, "sim3": result.sim3.to_dict(),
        "positioning": result.positioning, "session": str(result.session_dir),
    }


def camera_fields(c) -> dict:
    """A frame's intrinsics in transforms.json keys (``fl_x, fl_y, cx, cy, w, h, k1, k2, p1, p2``)."""
    return {"fl_x": c.fx, "fl_y": c.fy, "cx": c.cx, "cy": c.cy, "w": c.width, "h": c.height,
            "k1": c.dist[0], "k2": c.dist[1], "p1": c.dist[2], "p2": c.dist[3]}


def link_name(f: FusedFrame) -> str:
    """``uav<k>_<stem><suffix>``: a unique basename per frame."""
    p = Path(f.file)
    return f"uav{f.uav}_{p.stem}{p.suffix or '.png'}"


def split_of(frames: Sequence[FusedFrame], test_every: int) -> list[str]:
    """``train`` / ``test`` per frame: every ``test_every``-th image of each UAV (capture order) is held out (0: none).

    Per UAV, so the held-out views cover every UAV (their images interleave in capture order).
    """
    rank: dict[int, int] = {}
    s = []
    for f in frames:
        i = rank.get(f.uav, 0)
        rank[f.uav] = i + 1
        s.append("test" if test_every and i % test_every == test_every // 2 else "train")
    if len(s) >= 2 and all(x == "test" for x in s):
        s[0] = "train"
    return s


def _link(src: Path, link: Path) -> None:
    link.parent.mkdir(parents=True, exist_ok=True)
    if link.is_symlink() or link.exists():
        link.unlink()
    link.symlink_to(os.path.relpath(src, link.parent))


def write_transforms(result: FusionResult, path: str | Path, *, frames: Sequence[FusedFrame] | None = None,
                     splits: Sequence[str] | None = None, image_dir: str | Path | None = None) -> Path:
    """Write ``path`` (a transforms.json) for ``frames`` (default: all of ``result.frames``); returns it.

    Images are linked into ``image_dir`` (default ``path.parent / "images"``); ``splits`` (one per
    frame) is stored as each frame's ``split``.
    """
    path = Path(path)
    frames = list(result.frames if frames is None else frames)
    if not frames:
        raise InputError(f"no posed frames to write into {path}")
    image_dir = Path(image_dir) if image_dir is not None else path.parent / "images"
    out = []
    for i, f in enumerate(frames):
        T = np.asarray(f.T_world_cam, float)
        if T.shape != (4, 4) or not np.isfinite(T).all() or f.camera is None:
            raise InputError(f"{f.file}: pose or camera missing or not finite")
        link = image_dir / link_name(f)
        _link(Path(result.session_dir) / f.file, link)
        c = f.camera
        fr = {
            "file_path": Path(os.path.relpath(link, path.parent)).as_posix(),
            "transform_matrix": opencv_to_opengl(T).tolist(), **camera_fields(c),
            "pose_source": f.source, "uav": f.uav, "registered": f.registered, "session_file": f.file,
        }
        if f.residual_m is not None:
            fr["residual_m"] = f.residual_m
            fr["outlier"] = f.outlier
        if splits is not None:
            fr["split"] = splits[i]
        out.append(fr)
    atomic_write_json(path, {"camera_model": "OPENCV", "n3dr": n3dr_block(result), "frames": out})
    return path


def write_dataset(result: FusionResult, nerf_dir: str | Path, test_every: int) -> tuple[Path, int, int]:
    """``nerf_dir/dataset/{transforms.json, transforms_test.json}`` (train / held out) and
    ``nerf_dir/transforms.json`` with every frame and its split; images linked in ``nerf_dir/images/``.
    Returns ``(dataset folder, n_train, n_test)``."""
    nerf_dir = Path(nerf_dir)
    frames = result.frames
    splits = split_of(frames, test_every)
    images = nerf_dir / "images"
    ds = nerf_dir / "dataset"
    train = [f for f, s in zip(frames, splits, strict=True) if s == "train"]
    test = [f for f, s in zip(frames, splits, strict=True) if s == "test"]
    write_transforms(result, ds / "transforms.json", frames=train, image_dir=images)
    tt = ds / "transforms_test.json"
    if test:
        write_transforms(result, tt, frames=test, image_dir=images)
    elif tt.exists():
        tt.unlink()
    write_transforms(result, nerf_dir / "transforms.json", splits=splits, image_dir=images)
    return ds, len(train), len(test)
