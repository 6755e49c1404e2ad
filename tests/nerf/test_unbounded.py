"""Unbounded mode: outside the object box the scene is sampled in contracted space."""

from __future__ import annotations

import torch

from n3dr.nerf.config import NerfConfig
from n3dr.nerf.data import load_dataset_dir
from n3dr.nerf.model import NerfModel
from n3dr.nerf.presets import CPU
from n3dr.nerf.trainer import Trainer

# the cpu preset's sampling (object box, occupancy grids, spread samples) at test size
SMALL = CPU.with_(n_levels=8, log2_table_size=15, base_res=8, max_res=256, hidden_dim=32, hidden_dim_color=32,
                  occ_res=32, occ_candidates=96, occ_max_samples=32, occ_update_every=8, occ_warmup_iters=16,
                  occ_outer_res=32, occ_outer_candidates=48, occ_outer_max_samples=12,
                  rays_per_batch=512, target_samples_per_batch=None, max_iters=400, max_minutes=5.0, c2f_start_levels=None,
                  eval_chunk=1 << 12,
                  background="mlp")  # the unbounded mode against the direction-only background it was built for
def test_outer_samples_are_sorted_outside_the_box_and_merge_with_inner_ones():
    m = NerfModel(SMALL.with_(occ_outer=True), 1, "off")
    o = torch.tensor([[0.0, 0.0, -3.0], [0.0, 3.0, -3.0]])
    d = torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    out = m.render_rays(o, d, None)
    t0, t1 = out.t0, out.t1
    w = out.weights
    for r in range(2):  # the samples in use (non-zero length) are sorted along the ray and do not overlap
        used = (t1[r] - t0[r]) > 0
        a, b = t0[r][used], t1[r][used]
        assert bool((a[1:] >= a[:-1]).all()) and bool((a[1:] >= b[:-1] - 1e-5).all())
    assert out.n_samples > 32  # inner (≤ 32) plus outer samples on the ray through the box
    # the ray that misses the box still gets samples (outer ones), so its colour is not only the background's
    mid = 0.5 * (t0[1] + t1[1])
    x = o[1] + d[1] * mid[:, None]
    assert float(w[1].sum()) > 0.01 and bool((x.abs().amax(-1)[w[1] > 0] > SMALL.occ_box).all())
    # box-only: the missing ray has no sample with weight
    box = NerfModel(SMALL, 1, "off").render_rays(o, d, None)
    assert float(box.weights[1].sum()) == 0.0


def test_auto_turns_unbounded_on_when_rays_leave_the_box(sphere_dir, tmp_path):
    splits = load_dataset_dir(sphere_dir)
    # the sphere scene's narrow cameras see past a box of half the sphere's size
    tr = Trainer(splits.train, NerfConfig(preset="cpu", camera_opt="off", threads=1), tmp_path / "a",
                 params=SMALL.with_(occ_box=0.5))
    assert tr.unbounded and tr.params.occ_outer and tr.model.outer is not None
    off = Trainer(splits.train, NerfConfig(preset="cpu", camera_opt="off", threads=1, unbounded="off"), tmp_path / "b",
                  params=SMALL.with_(occ_box=0.5))
    assert not off.unbounded and off.model.outer is None
    # a dataset that bounds its object (the n3dr block): the box is the object's, box-only
    splits.train.meta = {"object_center_m": [0.0, 0.0, 0.0], "object_radius_m": 0.3}
    bounded = Trainer(splits.train, NerfConfig(preset="cpu", camera_opt="off", threads=1), tmp_path / "d",
                      params=SMALL.with_(occ_box=0.5))
    assert not bounded.unbounded
    splits.train.meta = {}
    # a box large enough to hold every camera: no ray leaves it, nothing to add
    big = Trainer(splits.train, NerfConfig(preset="cpu", camera_opt="off", threads=1), tmp_path / "c",
                  params=SMALL.with_(occ_box=50.0))
    assert not big.unbounded

