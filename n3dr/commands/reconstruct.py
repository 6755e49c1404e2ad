"""``n3dr reconstruct``: a session (location-aware fusion, then the NeRF) or a dataset folder (the NeRF)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

HELP = "reconstruct a session (fusion + NeRF, world frame) or train the NeRF on a dataset"
DESCRIPTION = (
    "PATH a session folder: non-RT SfM of every image (reusing the near-RT model when good), a robust "
    "Sim3 to the UAV positions, a pose for every image (--pose-source), the NeRF on it and world-frame "
    "exports in SESSION/nerf/ (or --out): transforms.json, colmap_world/, sparse_world.ply, "
    "point_cloud.ply, mesh.ply, renders/, metrics.json, report.md. "
    "PATH a dataset: train the built-in hash-grid NeRF (nerfacto-style, with camera pose refinement) on a "
    "transforms.json dataset folder (a transforms_test.json beside it is the held-out set) or a "
    "COLMAP model (sparse/0 + images/). Writes RUN_DIR/{run.json, checkpoints/, transforms.json "
    "(refined poses), renders/test/, metrics.json, orbit.mp4, point_cloud.ply, mesh.ply}."
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("dataset", metavar="PATH", help="session folder, transforms.json dataset folder or COLMAP folder")
    p.add_argument("--preset", choices=["cpu", "gpu", "test"], help="hyper-parameter preset (default: the config's, cpu)")
    p.add_argument("--max-minutes", type=float, help="wall-clock training budget in minutes")
    p.add_argument("--max-iters", type=int, help="training iterations")
    p.add_argument("--out", help="run folder (default: PATH/nerf)")
    p.add_argument("--pose-source", choices=["sfm", "uav", "fused"], help="sessions: poses for the NeRF (default fused)")
    p.add_argument("--camera-opt", choices=["auto", "off", "SO3xR3", "SE3"],
                   help="camera pose refinement mode (default auto: off for poses the dataset declares exact)")
    p.add_argument("--sampler", choices=["proposal", "occupancy"], help="sample placement (default: the preset's)")
    p.add_argument("--seed", type=int, help="random seed")
    p.add_argument("--threads", type=int, help="torch CPU threads")
    p.add_argument("--no-resume", action="store_true", help="start over even when the run folder has a checkpoint")
    p.add_argument("--no-export", action="store_true", help="skip the video, point cloud and mesh")


def config_overrides(args: argparse.Namespace) -> dict[str, Any]:
    o: dict[str, Any] = {}
    for flag, key in (("preset", "preset"), ("max_minutes", "max_minutes"), ("max_iters", "max_iters"),
                      ("camera_opt", "camera_opt"), ("sampler", "sampler"), ("seed", "seed"), ("threads", "threads")):
        v = getattr(args, flag, None)
        if v is not None:
            o[f"nerf.{key}"] = v
    if getattr(args, "pose_source", None):
        o["fusion.pose_source"] = args.pose_source
    if args.no_resume:
        o["nerf.resume"] = False
    if args.no_export:
        o["nerf.export_mesh"] = False
        o["nerf.export_video"] = False
    return o


def run(args: argparse.Namespace, config: Any) -> int:
    from rich.console import Console

    from n3dr.fusion.reconstruct import _progress_lines, is_session, reconstruct_session
    from n3dr.nerf.pipeline import reconstruct

    dataset = Path(args.dataset)
    out = Path(args.out) if args.out else dataset / "nerf"
    console = Console(stderr=True)
    if is_session(dataset):
        metrics = reconstruct_session(dataset, config, out, console=console)
    else:
        if args.pose_source:
            console.print("note: --pose-source applies to sessions; a dataset keeps its own poses")
        callbacks = [] if console.is_terminal else [_progress_lines(console.print)]  # the bar draws only on a terminal
        metrics = reconstruct(dataset, config.nerf, out, console=console, lpips_net=config.evaluation.lpips_net,
                              callbacks=callbacks)
    t = metrics["train"]
    ph = metrics.get("phases_s") or {}
    after = ", ".join(f"{k.removesuffix('_s')} {v:.0f} s" for k, v in ph.items() if v > 0.0)
    console.print(f"trained {t['steps']} steps in {t['elapsed_s']:.0f} s ({t['it_per_s']:.1f} it/s)"
                  + (f"; then {after}" if after else "") + f"; run folder {out}")
    return 0
