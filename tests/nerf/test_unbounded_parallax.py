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
                  c2f_start_levels=None, eval_chunk=1 << 12)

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
