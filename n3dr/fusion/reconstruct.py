"""``n3dr reconstruct SESSION``: fusion → NeRF dataset → built-in NeRF → world-frame exports → report.

Outputs in ``OUT`` (default ``SESSION/nerf/``)::

    fusion.json               the fusion summary (Sim3, residuals per UAV, mount, object box, skipped images)
    transforms.json           every image with its fused pose, pose source and split (nerfstudio, OpenGL, world, m)
    transforms_refined.json   the NeRF's refined training poses
    dataset/                  transforms.json (train) + transforms_test.json (held out), what the NeRF trains on
    images/                   links to the session's images (unique basenames)
    sfm/                      the non-RT SfM run (when the near-RT model was not reused)
    colmap_world/             the COLMAP model in the world frame (metres); sparse_world.ply its points
    run.json, checkpoints/, renders/test/, orbit.mp4, point_cloud.ply, mesh.ply   the NeRF run (world frame, metres)
    metrics.json              NeRF metrics + fusion summary + stage timings (timings_s; nerf_eval_export_s
                              broken down in timings_s["nerf_eval_export_phases_s"]: eval_s, video_s, cloud_s, mesh_s)
    report.md, report/*.png   the illustrated report
"""

from __future__ import annotations

import shutil
import time
from pathlib import Path
from typing import Any

from rich.console import Console

from n3dr.fusion.sim3 import FusionError

STAMP_LAG_WARN_S = 0.05
"""A stamp lag this large (≈ 1 cm at the orbit's speed) is worth a warning."""


def is_session(path: Path) -> bool:
    """A session folder (frames.jsonl or journal.jsonl), as opposed to a NeRF dataset folder."""
    p = Path(path)
    return p.is_dir() and ((p / "frames.jsonl").exists() or (p / "journal.jsonl").exists()) and not (p / "transforms.json").exists()


def reconstruct_session(session_dir: Path, config: Any, out_dir: Path | None = None, *, console: Console | None = None,
                        pose_source: str | None = None) -> dict:
    """Run the whole session path; returns the metrics dict written to ``OUT/metrics.json``."""
    from n3dr.fusion.export import split_of, write_dataset, write_transforms
    from n3dr.fusion.fuse import fuse_session
    from n3dr.fusion.report import write_report
    from n3dr.fusion.sfm import model_to_world
    from n3dr.nerf.export import write_json
    from n3dr.session import atomic_write_json

    console = console or Console(stderr=True)
    session_dir = Path(session_dir)
    out = Path(out_dir) if out_dir is not None else session_dir / "nerf"
    out.mkdir(parents=True, exist_ok=True)
    fcfg = config.fusion
    src = pose_source or fcfg.pose_source
    t0 = time.perf_counter()

    def log(msg: str) -> None:
        console.print(f"[{time.perf_counter() - t0:6.1f} s] {msg}", highlight=False, soft_wrap=True)

    result = fuse_session(session_dir, pose_source=src, cfg=fcfg, sfm_cfg=config.sfm,  # type: ignore[arg-type]
                          work_dir=out / "sfm", log=log)
    t_exp = time.perf_counter()
    cloud = None
    if result.model_dir is not None and result.alignment != "none":
        cloud = model_to_world(result.model_dir, result.sim3, out / "colmap_world")
    ds, n_train, n_test = write_dataset(result, out, fcfg.test_every)
    atomic_write_json(out / "fusion.json", result.summary())
    fusion_export_s = time.perf_counter() - t_exp
    by_src = result.summary()["frames_by_source"]
    res = ", ".join(f"UAV {k}: {v['rmse_m'] * 100:.1f} cm" for k, v in result.residuals_per_uav.items() if v["rmse_m"] is not None)
    log(f"fusion: {len(result.frames)}/{result.n_taken} images posed ({by_src}), alignment {result.alignment}, "
        f"scale {result.sim3.scale:.4f}; residual RMSE {res or 'n/a'}; object {result.object_source}, "
        f"radius {result.object_radius_m:.2f} m")
    lags = {k: v.get("stamp_lag_s") for k, v in result.residuals_per_uav.items()}
    if any(v is not None and abs(v) >= STAMP_LAG_WARN_S for v in lags.values()):
        log("fusion: warning: image stamps lag the exposures by " + ", ".join(
            f"UAV {k}: {1000 * v:+.0f} ms" for k, v in lags.items() if v is not None)
            + " — add it to mission.camera.capture_latency_s for the next flight")
    for w in result.mount.warnings:
        log(f"fusion: warning: {w}")
    log(f"dataset: {n_train} training / {n_test} held-out images → {ds}")

    from n3dr.nerf.pipeline import reconstruct

    t_nerf = time.perf_counter()
    callbacks = [] if console.is_terminal else [_progress_lines(log)]  # the bar draws only on a terminal
    metrics = reconstruct(ds, config.nerf, out, console=console, lpips_net=config.evaluation.lpips_net, callbacks=callbacks,
                          progress=log)
    nerf_s = time.perf_counter() - t_nerf
    refined = out / "transforms.json"
    if refined.exists():
        shutil.move(str(refined), str(out / "transforms_refined.json"))
    write_transforms(result, out / "transforms.json", splits=split_of(result.frames, fcfg.test_every), image_dir=out / "images")
    train_s = float(metrics.get("train", {}).get("elapsed_s", 0.0))
    timings = {
        "sfm_s": result.timings_s.get("sfm_s", 0.0),
        "fusion_s": result.timings_s.get("read_s", 0.0) + result.timings_s.get("fusion_s", 0.0) + fusion_export_s,
        "nerf_train_s": train_s,
        "nerf_eval_export_s": max(nerf_s - train_s, 0.0),
        # its breakdown (a dict, so that summing the stages above still gives the total)
        PHASES_KEY: dict(metrics.get("phases_s", {})),
    }
    metrics["fusion"] = result.summary()
    metrics["outputs"] = {"transforms": "transforms.json", "colmap_model": "colmap_world" if cloud else None,
                          "sparse_cloud": "sparse_world.ply" if cloud else None, "point_cloud": "point_cloud.ply",
                          "mesh": "mesh.ply", "frame": "world", "units": "m"}
    t_rep = time.perf_counter()
    metrics["timings_s"] = {**timings, "report_s": 0.0, "total_s": time.perf_counter() - t0}
    write_json(out / "metrics.json", metrics)
    write_report(result, metrics, out)
    metrics["timings_s"]["report_s"] = time.perf_counter() - t_rep
    metrics["timings_s"]["total_s"] = time.perf_counter() - t0
    write_json(out / "metrics.json", metrics)
    log(f"done: {out}/report.md, point_cloud.ply, mesh.ply (world frame, metres); timings {format_timings(metrics['timings_s'])}")
    return metrics


PHASES_KEY = "nerf_eval_export_phases_s"
"""The key in ``timings_s`` of the breakdown of ``nerf_eval_export_s`` (``eval_s``, ``video_s``, ``cloud_s``, ``mesh_s``)."""


def stage_timings(timings: dict) -> dict[str, float]:
    """The flat stages of ``timings_s`` (seconds), without the breakdown of ``nerf_eval_export_s``."""
    return {k: float(v) for k, v in timings.items() if not isinstance(v, dict)}


def format_timings(timings: dict) -> str:
    """``sfm_s 83, …, nerf_eval_export_s 85 (eval 40, video 20, cloud 20, mesh 5), …`` in whole seconds."""
    parts = []
    for k, v in stage_timings(timings).items():
        parts.append(f"{k} {v:.0f}")
        if k == "nerf_eval_export_s" and timings.get(PHASES_KEY):
            parts[-1] += " (" + ", ".join(f"{p.removesuffix('_s')} {x:.0f}" for p, x in timings[PHASES_KEY].items()) + ")"
    return ", ".join(parts)


def _progress_lines(log, every_s: float = 30.0):
    """A trainer callback that logs a line every ``every_s`` seconds (for logs and pipes)."""
    state = {"next": time.perf_counter() + every_s}

    def cb(trainer, step: int) -> None:
        now = time.perf_counter()
        if now >= state["next"]:
            state["next"] = now + every_s
            log(f"nerf: step {step}, {trainer.elapsed_s:.0f} s, {100 * min(trainer.progress(), 1.0):.0f} % of the budget")

    return cb


__all__ = ["PHASES_KEY", "FusionError", "format_timings", "is_session", "reconstruct_session", "stage_timings"]
