"""Renders at a finer quadrature than training (``occ_eval_subdivide``, issue #14's sixth pass)."""

import torch

from n3dr.nerf.model import NerfModel
from n3dr.nerf.presets import TEST
from n3dr.nerf.renderer import render_weights
from n3dr.nerf.samplers import subdivide_intervals


def test_subdivided_intervals_tile_their_parents_in_ray_order():
    # as compact_occupied returns them: in ray order, unused slots zero-length at the far end
    t0 = torch.tensor([[0.0, 1.0, 3.0], [0.5, 2.5, 2.5]])
    t1 = torch.tensor([[1.0, 3.0, 3.0], [2.5, 2.5, 2.5]])
    valid = torch.tensor([[True, True, False], [True, False, False]])
    a, b, v = subdivide_intervals(t0, t1, valid, 4)
    assert a.shape == b.shape == v.shape == (2, 12)
    assert torch.allclose(b - a, ((t1 - t0) / 4).repeat_interleave(4, dim=1))  # equal quarters
    assert bool((a[:, 1:] >= b[:, :-1] - 1e-6).all())  # still in ray order, no overlaps
    assert torch.allclose(a[:, ::4], t0) and torch.allclose(b[:, 3::4], t1)  # same span per parent
    assert torch.equal(v, valid.repeat_interleave(4, dim=1))
    same = subdivide_intervals(t0, t1, valid, 1)
    assert all(x is y for x, y in zip(same, (t0, t1, valid), strict=True))


def test_a_surface_thinner_than_a_candidate_interval_gets_its_true_opacity_when_subdivided():
    # the cpu preset's candidates: 192 over a ~2.4-unit chord, 0.0125 each; an object's surface
    # shell is a few mm (0.004 units here) of density 200: opacity 1 - exp(-0.8) = 0.55. A render at
    # the candidates' midpoints sees it either whole (0.92) or not at all (0), by where it falls.
    C, L, thick, sigma = 192, 2.4, 0.004, 200.0
    true = 1.0 - float(torch.exp(torch.tensor(-sigma * thick)))
    e = torch.linspace(0.0, L, C + 1)[None]
    valid = torch.ones(1, C, dtype=torch.bool)
    err: dict[int, list[float]] = {1: [], 4: []}
    for k in err:
        a, b, _ = subdivide_intervals(e[:, :-1], e[:, 1:], valid, k)
        mid = 0.5 * (a + b)
        for f in torch.linspace(0.0, 1.0, 50)[:-1]:
            s0 = 1.2 + float(f) * L / C
            dens = torch.where((mid >= s0) & (mid < s0 + thick), sigma, 0.0)
            w, _ = render_weights(dens, b - a)
            err[k].append(abs(float(w.sum()) - true))
    mean1, mean4 = sum(err[1]) / len(err[1]), sum(err[4]) / len(err[4])
    assert mean1 > 0.4  # midpoints: wrong by about the whole opacity on average (0.49 measured)
    assert mean4 < 0.15 and max(err[4]) < 0.2  # four sub-intervals: within 0.11 on average, 0.16 at worst


def test_training_renders_keep_their_samples_and_renders_subdivide():
    torch.manual_seed(0)
    p = TEST.with_(sampler="occupancy", occ_box=1.0, occ_candidates=32, occ_max_samples=16, background="white",
                   average_init_density=1.0)
    o = torch.tensor([[0.0, 0.0, -3.0]]).repeat(64, 1)
    d = torch.nn.functional.normalize(torch.randn(64, 3) * 0.1 + torch.tensor([0.0, 0.0, 1.0]), dim=-1)
    m1 = NerfModel(p.with_(occ_eval_subdivide=1), 1, "off").eval()
    m4 = NerfModel(p.with_(occ_eval_subdivide=4), 1, "off").eval()
    m4.load_state_dict(m1.state_dict())
    with torch.no_grad():
        r1, r4 = m1.render_rays(o, d, None, train=False), m4.render_rays(o, d, None, train=False)
        t4 = m4.render_rays(o, d, None, train=True, generator=torch.Generator().manual_seed(0))
    assert r4.t0.shape[1] == 4 * r1.t0.shape[1]  # every kept interval in four
    assert t4.t0.shape[1] <= r1.t0.shape[1]  # training: the candidates as they are
    # the same field, integrated more finely: same colour up to the quadrature error of a smooth field
    assert float((r4.rgb - r1.rgb).abs().max()) < 0.1
