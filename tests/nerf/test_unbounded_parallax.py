"""Unbounded mode where it matters: walls with parallax, which a direction-only background cannot place."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from n3dr.nerf.config import NerfConfig
from n3dr.nerf.data import load_dataset_dir
from n3dr.nerf.presets import CPU
from n3dr.nerf.trainer import Trainer

# the cpu preset's sampling (object box, occupancy grids, spread samples) at test size, a fixed batch
SMALL = CPU.with_(n_levels=8, log2_table_size=15, base_res=8, max_res=256, hidden_dim=32, hidden_dim_color=32,
                  occ_res=32, occ_candidates=96, occ_max_samples=32, occ_update_every=8, occ_warmup_iters=16,
                  occ_outer_res=32, occ_outer_candidates=48, occ_outer_max_samples=12,
                  target_samples_per_batch=None, lr_final=3e-3, lr_hold_progress=0.0, max_minutes=5.0,
                  c2f_start_levels=None, eval_chunk=1 << 12,
                  background="mlp")  # the unbounded mode against the direction-only background it was built for

ITERS, RAYS, MARGIN_DB = 400, 512, 5.0


def _ring_room_dataset(out: Path, width_px: int, n_train: int) -> Path:
    """The textured sphere inside a textured room sphere (r = 2 m), cameras at 1 m on two rings.

    Held-out views lie between the training views (half-way in azimuth and elevation): what they
    see of the walls was seen by their neighbours, from elsewhere (parallax), so a model of the
    walls' place can render it and a direction-only background cannot.
    """
    import cv2

    from n3dr.geometry import look_at_T_world_cam, opencv_to_opengl
    from n3dr.nerf.synthetic import render_sphere

    fx = 1.1 * width_px
    (out / "images").mkdir(parents=True, exist_ok=True)

    def poses(n: int, elevs: list[float], offset: float) -> list[np.ndarray]:
        res = []
        for k in range(n):
            az, el = 2 * np.pi * (k + offset) / n, elevs[k % len(elevs)]
            res.append(look_at_T_world_cam(np.array([np.cos(az) * np.cos(el), np.sin(az) * np.cos(el), np.sin(el)]),
                                           np.zeros(3)))
        return res

    for split, P in (("train", poses(n_train, [0.0, 0.35], 0.0)), ("test", poses(4, [0.17], 0.25))):
        frames = []
        for i, T in enumerate(P):
            rgb, _ = render_sphere(T, fx, width_px, width_px, 0.3, room_radius_m=2.0)
            name = f"{split}_{i:03d}.png"
            cv2.imwrite(str(out / "images" / name), (rgb[..., ::-1] * 255 + 0.5).astype(np.uint8))
            frames.append({"file_path": f"images/{name}", "transform_matrix": opencv_to_opengl(T).tolist()})
        meta = {"fl_x": fx, "fl_y": fx, "cx": width_px / 2, "cy": width_px / 2, "w": width_px, "h": width_px, "frames": frames}
        (out / ("transforms.json" if split == "train" else "transforms_test.json")).write_text(json.dumps(meta))
    return out


@pytest.mark.slow  # two 400-step trainings, ~25 s on one core
def test_unbounded_mode_beats_box_only_where_the_walls_show_parallax(tmp_path):
    from n3dr.evaluate.metrics import psnr
    from n3dr.nerf.export import render_image
    from n3dr.nerf.trainer import to_tensors

    torch.set_num_threads(1)
    splits = load_dataset_dir(_ring_room_dataset(tmp_path / "data", 24, 48))
    held_out = {}
    for mode in ("on", "off"):
        cfg = NerfConfig(preset="cpu", camera_opt="off", threads=1, unbounded=mode)  # type: ignore[arg-type]
        tr = Trainer(splits.train, cfg, tmp_path / mode, params=SMALL.with_(max_iters=ITERS, rays_per_batch=RAYS))
        tr.train()
        assert tr.unbounded == (mode == "on")
        tr.model.eval()
        te = to_tensors(splits.test, tr.norm, tr.device)
        with torch.no_grad():
            held_out[mode] = float(np.mean([psnr(render_image(tr.model, te.rays, i, te.hw)["rgb"],
                                                 splits.test.images[i] / 255.0) for i in range(te.n)]))
    # measured (6 held-out views): 30.9 vs 17.3 dB at 24 px / 400 steps, 34.1 vs 18.5 dB at 32 px / 600
    # steps; at 250 steps of 256 rays neither had learned the walls yet (15.2 vs 15.9 dB)
    assert held_out["on"] > held_out["off"] + MARGIN_DB, held_out


def test_sphere_exit_points_lie_on_the_shell_along_the_ray():
    from n3dr.nerf.field import sphere_exit_points

    g = torch.Generator().manual_seed(0)
    o = torch.randn(256, 3, generator=g).clamp(-2.0, 2.0)  # origins inside the r = 4 shell (‖o‖ ≤ 3.5)
    d = torch.nn.functional.normalize(torch.randn(256, 3, generator=g), dim=-1)
    x = sphere_exit_points(o, d, 4.0)
    torch.testing.assert_close(torch.linalg.norm(x, dim=-1), torch.full((256,), 4.0), atol=1e-5, rtol=0)
    t = ((x - o) * d).sum(-1)
    assert bool((t > 0).all())  # ahead of the camera
    torch.testing.assert_close(x, o + d * t[:, None], atol=1e-5, rtol=0)  # on the ray


@pytest.mark.slow  # two 400-step trainings, ~25 s on one core
def test_shell_background_beats_the_direction_only_background_where_the_walls_show_parallax(tmp_path):
    """Box-only sampling (the cpu preset's) with the room behind the object: a background shell on
    the walls (r = 2 m, the cameras at 1 m: 2× the camera distance) places them, the direction-only
    background cannot; held-out views between the training views show it.

    Measured at 400 steps (4 held-out views): one shell 24.3 dB (uniform rays) / 24.4 dB
    (ray_focus 0.9) against 17.5 / 17.7 dB for the direction-only background. The preset's three
    shells (2×, 4×, 8×) memorise this 27 k-pixel toy set (training 31 dB, held-out 17.0 dB); on the
    lab's room (140 views of 79 k pixels) they generalise (docs/nerf.md: 25.2 dB full frame at 3
    minutes against 19.2 dB), so the toy scene tests the mechanism with the one right shell.
    """
    from n3dr.evaluate.metrics import psnr
    from n3dr.nerf.export import render_image
    from n3dr.nerf.trainer import to_tensors

    torch.set_num_threads(1)
    splits = load_dataset_dir(_ring_room_dataset(tmp_path / "data", 24, 48))
    held_out = {}
    for bg in ("shells", "mlp"):
        cfg = NerfConfig(preset="cpu", camera_opt="off", threads=1, unbounded="off")  # type: ignore[arg-type]
        params = SMALL.with_(max_iters=ITERS, rays_per_batch=RAYS, background=bg, background_shells=(2.0,))
        tr = Trainer(splits.train, cfg, tmp_path / bg, params=params)
        tr.train()
        tr.model.eval()
        te = to_tensors(splits.test, tr.norm, tr.device)
        with torch.no_grad():
            held_out[bg] = float(np.mean([psnr(render_image(tr.model, te.rays, i, te.hw)["rgb"],
                                               splits.test.images[i] / 255.0) for i in range(te.n)]))
    assert held_out["shells"] > held_out["mlp"] + MARGIN_DB, held_out  # measured +6.7 dB
