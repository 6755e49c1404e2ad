"""The non-RT phase of an experiment cell: the NeRF of ``n3dr reconstruct``, or a triangulation stand-in.

``cells.nonrt = "nerf"`` trains our NeRF (:func:`n3dr.nerf.pipeline.reconstruct`, the ``cpu``
preset, ``cells.nerf_minutes`` of training on the cell's one core) on the chosen images with the
cell's poses, exactly as ``n3dr reconstruct SESSION`` does on a session: a world-frame
transforms.json with the ``"n3dr"`` block, the scene normalised on the mission's object (the
pool's orbit plan: the operator-measured box), and the exported ``point_cloud.ply`` — world
frame, metres, cropped to that box — is the cell's non-RT cloud.

``cells.nonrt = "triangulation"`` (the default: a NeRF per cell is minutes of CPU, a full paper
grid hours) triangulates every verified pool match among the chosen images with the given poses
(no tracks, no bundle adjustment: pose errors show directly), filtered by reprojection error
and triangulation angle, merged on a ``nonrt_voxel_m`` grid.
"""

from __future__ import annotations

import io
import os
import shutil
import time
from pathlib import Path
from typing import Any

import numpy as np

from n3dr.errors import InputError
from n3dr.evaluate.pool import Pool, PoolImage

__all__ = ["NONRT_METHODS", "nerf_cloud", "triangulation_cloud", "write_cell_dataset"]

NONRT_METHODS = ("triangulation", "nerf")


def triangulation_cloud(pool: Pool, images: list[PoolImage], poses: dict[str, np.ndarray], matches: dict,
                        kp_cache: dict, settings: Any) -> np.ndarray:
    """The stand-in's point cloud (N, 3), world frame (see the module doc)."""
    import open3d as o3d

    from n3dr.evaluate.cell import triangulate_pairs

    pts = triangulate_pairs(images, poses, pool, matches, kp_cache, max_reproj_px=settings.nonrt_max_reproj_px,
                            min_angle_deg=settings.nonrt_min_angle_deg)
    if len(pts) == 0:
        return pts
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts)).voxel_down_sample(settings.nonrt_voxel_m)
    return np.asarray(pc.points)


def write_cell_dataset(pool: Pool, images: list[PoolImage], poses: dict[str, np.ndarray], out_dir: Path,
                       pose_source: str = "fused", center_m: np.ndarray | None = None) -> Path:
    """``out_dir/transforms.json`` (interface 6 of docs/architecture.md) for the posed ``images``; returns ``out_dir``.

    Frames: every image of ``images`` that has a finite pose in ``poses`` (OpenCV ``T_world_cam``
    by image key), in capture order; images are referenced by absolute path. The ``"n3dr"`` block
    holds the pool orbit's object box (centre — or ``center_m``, the box re-centred on the fused
    cloud — bounding-sphere radius, min/max corners) and ``pose_source`` (not ``exact``: the NeRF
    refines the poses, as on a session).
    """
    from n3dr.fusion.export import camera_fields
    from n3dr.geometry import opencv_to_opengl
    from n3dr.session import atomic_write_json

    box = pool.orbit.object_box_m() if pool.orbit is not None else None
    if box is None:
        raise InputError(f"{pool.root}: the pool's orbit has no object box (mission.object_size_m); the NeRF needs it")
    c, half = box
    c = np.asarray(c if center_m is None else center_m, float)
    half = np.asarray(half, float)
    cam = pool.camera
    frames = []
    for im in sorted(images, key=lambda im: (im.order, im.uav)):
        T = poses.get(im.key)
        if T is None or np.asarray(T).shape != (4, 4) or not np.isfinite(T).all():
            continue
        path = (pool.session / "images" / im.key).resolve()
        frames.append({
            "file_path": str(path),
            "transform_matrix": opencv_to_opengl(np.asarray(T, float)).tolist(), **camera_fields(cam), "uav": im.uav,
        })
    if len(frames) < 2:
        raise InputError(f"only {len(frames)} of {len(images)} chosen images have a pose: nothing to train a NeRF on")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    block = {"frame": "world", "units": "m", "object_center_m": c.tolist(),
             "object_radius_m": float(np.linalg.norm(half)), "object_bbox_m": [(c - half).tolist(), (c + half).tolist()],
             "object_source": "orbit", "pose_source": pose_source, "session": str(pool.session)}
    atomic_write_json(out_dir / "transforms.json", {"camera_model": "OPENCV", "n3dr": block, "frames": frames})
    return out_dir


def nerf_cloud(pool: Pool, images: list[PoolImage], poses: dict[str, np.ndarray], settings: Any,
               work_dir: Path, pose_source: str = "fused", sparse_points_m: np.ndarray | None = None
               ) -> tuple[np.ndarray, dict[str, Any]]:
    """Train the ``cpu``-preset NeRF for ``settings.nerf_minutes`` on the posed ``images``; its
    exported cloud (N, 3), world frame, and a note (``nerf_steps``, ``nerf_s``,
    ``nerf_box_offset_m``) for the row.

    The object box is the orbit's, re-centred on ``sparse_points_m`` (the fused sparse cloud) by
    :func:`n3dr.fusion.boxfit.fit_box_offset` as ``n3dr reconstruct`` does: under Loco the
    fused frame carries the UAVs' positioning bias, and the box where the operator measured it
    would crop the shifted object.

    The run's files stay in ``work_dir/nerf_<pose_source>`` (renders are not written: no held-out views, the
    cell scores the cloud against the true surface).
    """
    import open3d as o3d
    from rich.console import Console

    from n3dr.fusion.boxfit import fit_box_offset
    from n3dr.nerf.config import NerfConfig
    from n3dr.nerf.pipeline import reconstruct

    t0 = time.perf_counter()
    center = None
    offset = 0.0
    box = pool.orbit.object_box_m() if pool.orbit is not None else None
    if box is not None and sparse_points_m is not None:
        fit = fit_box_offset(sparse_points_m, box[0], box[1])
        if fit.applied:
            center, offset = np.asarray(box[0], float) + fit.offset_m, float(np.linalg.norm(fit.offset_m))
    ds = write_cell_dataset(pool, images, poses, Path(work_dir) / f"nerf_dataset_{pose_source}", pose_source, center)
    run = Path(work_dir) / f"nerf_{pose_source}"
    if run.exists():
        shutil.rmtree(run)  # a redone cell trains afresh (no resume from an older protocol's checkpoint)
    cfg = NerfConfig(preset="cpu", max_minutes=float(settings.nerf_minutes), max_iters=settings.nerf_iters,
                     export_video=False, resume=False)
    quiet = Console(file=io.StringIO(), force_terminal=False, width=120)
    metrics = reconstruct(ds, cfg, run, console=quiet, lpips_net=None)
    ply = run / "point_cloud.ply"
    pts = np.asarray(o3d.io.read_point_cloud(str(ply)).points) if ply.exists() and os.path.getsize(ply) else np.zeros((0, 3))
    note = {"nerf_steps": int(metrics.get("train", {}).get("steps", 0)), "nerf_s": float(time.perf_counter() - t0),
            "nerf_box_offset_m": offset}
    return pts, note
