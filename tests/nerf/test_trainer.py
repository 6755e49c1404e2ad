"""Training: the test preset overfits the sphere, NaN stops with the last good checkpoint, resume."""

from __future__ import annotations

import pytest
import torch

from n3dr.evaluate.metrics import psnr
from n3dr.nerf.config import NerfConfig
from n3dr.nerf.data import load_dataset_dir
from n3dr.nerf.export import render_image
from n3dr.nerf.trainer import (
    Trainer,
    TrainingDivergedError,
    focus_pixels,
    latest_checkpoint,
    resolve_params,
)


@pytest.mark.slow
def test_test_preset_overfits_tiny_scene_above_30_db(trained_sphere):
    tr, splits, summary = trained_sphere
    assert summary["steps"] == 300
    values = []
    for i in range(len(splits.train)):
        r = render_image(tr.model, tr.data.rays, i, tr.data.hw, appearance_idx=i)
        values.append(psnr(r["rgb"], splits.train.images[i] / 255.0))
    # measured 31.4 dB with seed 0 (8 views, 24 px, 300 steps); the bar is 30 dB
    assert sum(values) / len(values) > 30.0, values


def _quick_cfg(**kw) -> NerfConfig:
    return NerfConfig(preset="test", camera_opt="SO3xR3", threads=1, **kw)


def test_nan_loss_stops_with_clear_error_and_keeps_last_good_checkpoint(sphere_dir, tmp_path):
    splits = load_dataset_dir(sphere_dir)
    params = resolve_params(_quick_cfg()).with_(max_iters=50, checkpoint_every_iters=4, rays_per_batch=64)

    def poison(trainer: Trainer, step: int) -> None:
        if step == 6:  # after the step-4 checkpoint, corrupt the field
            with torch.no_grad():
                trainer.model.field.encoding.table.fill_(float("nan"))

    tr = Trainer(splits.train, _quick_cfg(), tmp_path, params=params, callbacks=[poison])
    with pytest.raises(TrainingDivergedError) as ei:
        tr.train()
    msg = ei.value.one_line()
    assert "step 6" in msg and "step_0000004.pt" in msg
    ck = latest_checkpoint(tmp_path)
    assert ck is not None and ck.name == "step_0000004.pt"
    state = torch.load(ck, weights_only=True)
    assert state["step"] == 4
    assert all(torch.isfinite(v).all() for v in state["model"].values() if v.is_floating_point())


def test_resume_continues_from_checkpoint(sphere_dir, tmp_path):
    splits = load_dataset_dir(sphere_dir)
    p = resolve_params(_quick_cfg()).with_(rays_per_batch=64, checkpoint_every_iters=5)
    Trainer(splits.train, _quick_cfg(), tmp_path, params=p.with_(max_iters=5)).train()
    tr2 = Trainer(splits.train, _quick_cfg(), tmp_path, params=p.with_(max_iters=8))
    out = tr2.train()
    assert out["steps"] == 8  # 5 restored + 3 new, not 8 new
    assert latest_checkpoint(tmp_path).name == "step_0000008.pt"
    assert (tmp_path / "transforms.json").exists()


def test_occupancy_sampler_trains_and_skips_space(sphere_dir, tmp_path):
    splits = load_dataset_dir(sphere_dir)
    cfg = NerfConfig(preset="test", camera_opt="off", threads=1, sampler="occupancy")
    p = resolve_params(cfg).with_(max_iters=80)
    tr = Trainer(splits.train, cfg, tmp_path, params=p)
    first = tr.train_step()["psnr"]
    out = tr.train()
    occ = float(tr.model.occupancy.occupied.float().mean())
    # the grid has carved away part of the cube and training has improved the fit
    assert occ < 0.9, occ
    assert out["train_psnr_ema"] > first + 3.0, (first, out["train_psnr_ema"])


def test_dynamic_batch_follows_the_sample_target(sphere_dir, tmp_path):
    from n3dr.nerf.trainer import next_batch_rays

    # 10 samples per ray, target 4000 → 400 rays; one step moves by at most a factor 2 either way
    assert next_batch_rays(1000, 10_000, 4000, 1 << 16) == 500
    assert next_batch_rays(500, 5_000, 4000, 1 << 16) == 400
    assert next_batch_rays(400, 400, 4000, 1 << 16) == 800
    assert next_batch_rays(400, 400, 4000, 600) == 600  # capped
    splits = load_dataset_dir(sphere_dir)
    cfg = NerfConfig(preset="test", camera_opt="off", threads=1, sampler="occupancy")
    target = 16000  # ~600 rays of ~27 samples (the floor is 256 rays)
    p = resolve_params(cfg).with_(max_iters=60, rays_per_batch=64, target_samples_per_batch=target)
    tr = Trainer(splits.train, cfg, tmp_path, params=p)
    samples = [tr.train_step()["samples"] for _ in range(60)]
    # the batch grew from 64 rays until a step evaluates about the target (the grid carves meanwhile)
    assert tr.n_rays > 64
    late = samples[-20:]
    assert 0.5 * target < sum(late) / len(late) < 1.5 * target, late


def test_ray_focus_draws_the_batch_from_the_object_pixels(sphere_dir, tmp_path):
    """``ray_focus``: the grid's silhouette is the object's pixels, and it holds most of each batch.

    The grid is set by hand to a ball of radius 0.6 (the sphere's, in normalised units) so the
    silhouette can be checked against the analytic one: the pixels whose ray passes within the
    ball, grown by the cells' size (the mask is dilated by one cell).
    """

    splits = load_dataset_dir(sphere_dir)
    cfg = NerfConfig(preset="test", camera_opt="off", threads=1, sampler="occupancy")
    p = resolve_params(cfg).with_(max_iters=1, ray_focus=0.9, occ_box=1.0)
    tr = Trainer(splits.train, cfg, tmp_path, params=p)
    assert tr.focus_idx is None  # before the grid's first estimate every pixel is a candidate
    grid = tr.model.occupancy
    r = grid.res
    c = (torch.arange(r, dtype=torch.float32) + 0.5) / r * 2.0 - 1.0
    X, Y, Z = torch.meshgrid(c, c, c, indexing="ij")
    grid.occupied.copy_((X**2 + Y**2 + Z**2).sqrt() <= 0.6)
    grid.n_updates.fill_(1)
    H, W = tr.data.hw
    flat = torch.arange(tr.data.n * H * W)
    o, d = tr.data.rays.rays(flat // (H * W), (flat // W) % H, flat % W, None)
    t = -(o * d).sum(-1)
    miss = (o + t[:, None] * d).norm(dim=-1)  # closest approach of each pixel's ray to the centre
    cell = 2.0 / r
    inner, outer = miss <= 0.6 - cell, miss <= 0.6 + 2.5 * cell
    assert 0.1 < float(inner.float().mean()) < 0.6  # the ball is a part of each view, not all of it
    for stride in (1, 4):
        focus = torch.zeros(flat.numel(), dtype=torch.bool)
        focus[focus_pixels(tr.model, tr.data, None, stride=stride).long()] = True
        assert bool(focus[inner].all())  # every pixel of the ball is in the silhouette
        if stride == 1:  # nothing farther out than the grid's resolution (plus the one-cell growth)
            assert not bool(focus[~outer].any())
        else:  # traced every 4th pixel and grown by one such cell: at most 4 px wider on each side
            assert float(focus.float().mean()) < float(outer.float().mean()) + 0.35
    tr.focus_idx = focus_pixels(tr.model, tr.data, None, stride=1)
    focus = torch.zeros(flat.numel(), dtype=torch.bool)
    focus[tr.focus_idx.long()] = True
    img, v, u = tr.sample_batch(4000)
    drawn = float(focus[(img * H + v) * W + u].float().mean())
    # 90 % drawn from the silhouette, the other 10 % uniform (of which some land in it too)
    share = float(focus.float().mean())
    assert abs(drawn - (0.9 + 0.1 * share)) < 0.03, (drawn, share)
