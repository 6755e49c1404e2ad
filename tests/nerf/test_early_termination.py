"""The chunked density pass of early ray termination (``NerfModel._early_termination``)."""

import math

import torch

from n3dr.nerf import model as M
from n3dr.nerf.model import NerfModel
from n3dr.nerf.presets import TEST
from n3dr.nerf.samplers import compact_occupied


def _one_pass(model: NerfModel, o, d, t0, t1, valid, min_t: float) -> torch.Tensor:
    """The reference: every valid sample's density in one pass, then the running optical depth."""
    R, K = valid.shape
    x = (o[:, None, :] + d[:, None, :] * (0.5 * (t0 + t1))[..., None]).reshape(-1, 3)
    dens = torch.zeros(R * K)
    vf = valid.reshape(-1)
    with torch.no_grad():
        dens[vf] = model.field.density(x[vf]).float()
    sd = dens.reshape(R, K) * (t1 - t0)
    return valid & (torch.cumsum(sd, dim=-1) - sd < -math.log(min_t))


def _scene(seed: int):
    """A dense random field, rays from nearly empty (they never turn opaque) to nearly full (they do)."""
    torch.manual_seed(seed)
    p = TEST.with_(sampler="occupancy", occ_box=1.0, occ_candidates=96, occ_max_samples=64, background="white",
                   average_init_density=1.0)
    m = NerfModel(p, 1, "off").eval()
    m.field.average_init_density = 20.0  # ~20 per unit: rays with many occupied samples turn opaque
    R = 300
    o = torch.tensor([0.0, 0.0, -3.0]).repeat(R, 1) + 0.3 * torch.randn(R, 3)
    d = torch.nn.functional.normalize(torch.randn(R, 3) * 0.4 + torch.tensor([0.0, 0.0, 1.0]), dim=-1)
    edges = torch.linspace(2.0, 4.0, 97)[None].repeat(R, 1)
    occ = torch.rand(R, 96) < torch.rand(R, 1)  # from nearly empty to nearly full rays
    t0, t1, valid = compact_occupied(edges, occ, 64, spread=True)
    return m, o, d, t0, t1, valid


def test_the_chunked_pass_keeps_exactly_the_samples_of_one_pass():
    for seed in range(3):
        m, o, d, t0, t1, valid = _scene(seed)
        for min_t in (1e-3, 1e-4, 0.5):
            ref = _one_pass(m, o, d, t0, t1, valid, min_t)
            got = m._early_termination(o, d, t0, t1, valid, min_t)
            assert got.shape == valid.shape and not bool((got & ~valid).any())
            # the same mask up to the rounding of a running sum: at most a sample or two per thousand
            assert int((got ^ ref).sum()) <= max(2, valid.sum() // 1000), (seed, min_t)
        # the test must see rays that end early and rays that never do
        kept = ref.sum(-1)
        assert bool(((kept < valid.sum(-1)) & (kept > 0)).any()) and bool((kept == valid.sum(-1)).any())


def test_the_chunked_pass_asks_the_field_only_for_samples_in_front_of_the_surface(monkeypatch):
    m, o, d, t0, t1, valid = _scene(0)
    asked = []
    dens = m.field.density

    def counting(x):
        asked.append(x.shape[0])
        return dens(x)

    monkeypatch.setattr(m.field, "density", counting)
    monkeypatch.setattr(M, "ERT_CHUNK", 8)
    keep = m._early_termination(o, d, t0, t1, valid, 1e-3)
    n_valid, n_kept = int(valid.sum()), int(keep.sum())
    assert n_kept < n_valid  # some rays turned opaque
    # at most one chunk beyond each ray's last kept sample is evaluated (the one-pass ERT asked for all)
    assert n_kept <= sum(asked) <= n_kept + 8 * valid.shape[0]
    assert sum(asked) < n_valid
