"""``n3dr render``: render given cameras from a trained NeRF run."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

HELP = "render given cameras (and depth/accumulation) from a trained NeRF run"
DESCRIPTION = (
    "Render exactly the cameras of CAMERAS.json (transforms.json format, OpenGL poses in the "
    "dataset's world frame, intrinsics and size per file or per frame): one PNG per frame named "
    "after the basename of its file_path; --all adds depth (16-bit millimetres and a colour view) "
    "and accumulation images."
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("run_dir", help="NeRF run folder written by `n3dr reconstruct`")
    p.add_argument("--cameras", required=True, help="transforms.json-style file with the cameras to render")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--all", action="store_true", help="also write depth and accumulation images")


def run(args: argparse.Namespace, config: Any) -> int:
    from rich.console import Console
    from rich.progress import track

    from n3dr.errors import InputError
    from n3dr.nerf.data import load_cameras
    from n3dr.nerf.export import render_image, save_render
    from n3dr.nerf.trainer import load_run, make_ray_generator, pick_device

    console = Console(stderr=True)
    device = pick_device(config.nerf)
    model, _meta, norm = load_run(Path(args.run_dir), device)
    T, cams, files = load_cameras(Path(args.cameras))
    stems = [Path(f).stem for f in files]
    if len(set(stems)) != len(stems):
        raise InputError(f"{args.cameras}: frames share a file name, so their PNGs would overwrite each other")
    out = Path(args.out)
    T_norm = norm.poses_to_norm(T)
    for i in track(range(len(files)), description="render", console=console):
        rays = make_ray_generator(T_norm[i:i + 1], cams[i:i + 1], device)
        r = render_image(model, rays, 0, (cams[i].height, cams[i].width))
        save_render(out, stems[i], r, norm.scale, args.all)
    console.print(f"rendered {len(files)} cameras into {out}")
    return 0
