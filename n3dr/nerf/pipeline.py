"""The reconstruct pipeline: load → train → refine held-out poses → metrics → exports.

``reconstruct(dataset_dir, cfg, run_dir)`` is what ``n3dr reconstruct`` runs; every step is
also callable on its own (:class:`~n3dr.nerf.trainer.Trainer`, :mod:`n3dr.nerf.export`).
After training each phase (held-out evaluation, video, point cloud, mesh) prints a start line,
a line every :data:`n3dr.nerf.progress.EVERY_S` seconds while it runs and a done line, and its
seconds go to ``metrics.json`` ``phases_s`` (``eval_s``, ``video_s``, ``cloud_s``, ``mesh_s``).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch
from rich.console import Console

from n3dr.nerf import export as E
from n3dr.nerf.config import NerfConfig
from n3dr.nerf.data import ImageSet, load_dataset_dir, object_normalization
from n3dr.nerf.progress import PhaseProgress, ProgressFn
from n3dr.nerf.trainer import Trainer, resolve_params, to_tensors


def evaluate_heldout(tr: Trainer, test: ImageSet, out_dir: Path, lpips_net: str | None = "alex",
                     progress: ProgressFn | None = None) -> dict:
    """Refine held-out poses (field frozen) when camera refinement is on, render, write PNGs, metrics.

    ``progress``: lines ``held-out: …`` (a start line, the refinement's and the views' progress, done).
    """
    from n3dr.evaluate.metrics import image_metrics

    p = tr.params
    data = to_tensors(test, tr.norm, tr.device)
    cam = None
    refine = tr.camera_opt_mode != "off" and tr.cfg.refine_test_poses and p.test_pose_refine_iters > 0
    H, W = data.hw
    ph = PhaseProgress(progress, "held-out", data.n, "views").start(
        f"{W}x{H} px" + (f", pose refinement {p.test_pose_refine_iters} iters" if refine else "")
        + (f", LPIPS {lpips_net}" if lpips_net else ""))
    t0 = time.perf_counter()
    if refine:
        gen = torch.Generator().manual_seed(tr.cfg.seed + 7)
        iters = p.test_pose_refine_iters
        cam = E.refine_poses(tr.model, data.images, data.rays, tr.camera_opt_mode, iters,
                             p.camera_lr, p.rays_per_batch, gen,
                             on_iter=lambda k: ph.step(k, "pose-refinement iters", iters))
    refine_s = time.perf_counter() - t0
    per_view = []
    for i in range(data.n):
        r = E.render_image(tr.model, data.rays, i, data.hw, camera_opt=cam)
        gt = test.images[i].astype(np.float32) / 255.0
        mask = None if test.masks is None else test.masks[i]
        m = image_metrics(r["rgb"], gt, mask, lpips_net)
        m["file"] = test.file_paths[i]
        per_view.append(m)
        E.save_render(out_dir, Path(test.file_paths[i]).stem, r, tr.norm.scale, all_outputs=False)
        ph.step(i + 1)
    ph.done()
    keys = [k for k in per_view[0] if k != "file"]
    mean = {k: float(np.mean([v[k] for v in per_view])) for k in keys}
    return {"mean": mean, "per_view": per_view, "n_views": data.n, "test_poses_refined": cam is not None,
            "test_pose_refine_s": refine_s}


def object_box_norm(meta: dict, norm, margin_m: float = 0.01) -> tuple[np.ndarray, np.ndarray] | None:
    """The dataset's object box (n3dr block ``object_bbox_m``) grown by ``margin_m``, in the normalised frame.

    The exported cloud is the object's: a stand, the floor or a wall that the sampling box also
    holds is left out. None when the dataset declares no box.
    """
    box = meta.get("object_bbox_m") if isinstance(meta, dict) else None
    if box is None:
        return None
    lo, hi = (np.asarray(b, dtype=np.float64) for b in box)
    c, s = np.asarray(norm.center), norm.scale
    return (lo - margin_m - c) * s, (hi + margin_m - c) * s


def _scaled(s: ImageSet, views: list[int], scale: float) -> ImageSet:
    """The chosen views of an image set with images and intrinsics resized by ``scale``."""
    import cv2

    cams = [s.intrinsics[i].scaled(scale) for i in views]
    imgs = np.stack([cv2.resize(s.images[i], (cams[0].width, cams[0].height), interpolation=cv2.INTER_AREA) for i in views])
    return ImageSet(imgs, s.T_world_cam[views], cams, [s.file_paths[i] for i in views])


def reconstruct(dataset_dir: Path, cfg: NerfConfig, run_dir: Path, console: Console | None = None,
                lpips_net: str | None = "alex", callbacks: list | None = None,
                progress: ProgressFn | None = None) -> dict:
    """Train on ``dataset_dir`` into ``run_dir`` and write metrics.json, renders, video, cloud, mesh.

    ``progress(line)`` gets the post-training phases' lines (default ``console.print``); ``metrics["phases_s"]``
    their seconds: ``eval_s`` (held-out refinement, renders, metrics), ``video_s``, ``cloud_s`` (the
    depth point cloud's renders and checks), ``mesh_s`` (outlier removal, normals, PLY, Poisson); 0.0
    for a phase that did not run.
    """
    console = console or Console(stderr=True)
    say: ProgressFn = progress or (lambda msg: console.print(msg, highlight=False, soft_wrap=True))
    params = resolve_params(cfg)
    splits = load_dataset_dir(Path(dataset_dir), params.max_width_px)
    console.print(f"dataset: {splits.source}; held-out: {len(splits.test) if splits.test else 0} views")
    norm = object_normalization(splits.train.meta)  # world-frame datasets (n3dr.fusion): centred on the object
    tr = Trainer(splits.train, cfg, run_dir, params=params, console=console, source=str(dataset_dir), normalization=norm,
                 callbacks=callbacks)
    summary = tr.train()
    tr.model.eval()
    metrics: dict = {"train": summary, "preset": cfg.preset, "sampler": params.sampler, "device": str(tr.device),
                     "camera_opt": tr.camera_opt_mode, "threads": torch.get_num_threads()}
    phases_s = {"eval_s": 0.0, "video_s": 0.0, "cloud_s": 0.0, "mesh_s": 0.0}
    metrics["phases_s"] = phases_s
    t_phase = time.perf_counter()
    if splits.test is not None:
        metrics["test"] = evaluate_heldout(tr, splits.test, Path(run_dir) / "renders" / "test", lpips_net, say)
        m = metrics["test"]["mean"]
        console.print("held-out: " + ", ".join(f"{k} {v:.4f}" for k, v in m.items()))
        phases_s["eval_s"] = time.perf_counter() - t_phase
    run_dir = Path(run_dir)
    cam0 = splits.train.intrinsics[0].scaled(cfg.export_scale)
    T_norm = tr.data.rays.poses.cpu().numpy()
    T4 = np.tile(np.eye(4), (len(T_norm), 1, 1))
    T4[:, :3, :4] = T_norm
    if cfg.export_video:
        t_phase = time.perf_counter()
        E.write_orbit_video(tr.model, T4, cam0, run_dir / "orbit.mp4", cfg.video_frames, params.camera_distance,
                            progress=say)
        phases_s["video_s"] = time.perf_counter() - t_phase
    if cfg.export_mesh:
        t_phase = time.perf_counter()
        n = tr.data.n
        views = sorted({int(round(k)) for k in np.linspace(0, n - 1, min(cfg.point_cloud_views, n))})
        cam_opt = tr.model.camera_opt if tr.model.camera_opt.mode != "off" else None
        small = to_tensors(_scaled(splits.train, views, cfg.export_scale), tr.norm, tr.device)
        if cam_opt is not None:  # carry the refined poses of those views over
            with torch.no_grad():
                small.rays.poses.copy_(cam_opt.apply(tr.data.rays.poses[views], torch.tensor(views, device=tr.device)))
        stats: dict = {}
        # the object's box when the dataset declares one (a session: the mission's object); else the
        # multi-view check drops the fog (on the lab's room: accuracy at 1 cm 0.39 raw, 0.58 checked,
        # 0.985 cropped; the check on top of the crop cost completeness for nothing, docs/nerf.md)
        box = object_box_norm(splits.train.meta, tr.norm)
        P, C, eyes = E.depth_point_cloud(tr.model, small.rays, small.hw, list(range(len(views))), None,
                                         cams=small.intrinsics if box is None else None, box=box, stats=stats,
                                         progress=say)
        phases_s["cloud_s"] = time.perf_counter() - t_phase
        t_phase = time.perf_counter()
        metrics["export"] = E.write_point_cloud_and_mesh(tr.norm.points_to_world(P), C, tr.norm.points_to_world(eyes), run_dir,
                                                         progress=say)
        metrics["export"].update(stats)
        phases_s["mesh_s"] = time.perf_counter() - t_phase
    E.write_json(run_dir / "metrics.json", metrics)
    return metrics
