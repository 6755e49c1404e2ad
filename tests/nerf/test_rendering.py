"""Contraction, volume-rendering weights, depths, samplers and losses checked by hand."""

from __future__ import annotations

import math

import pytest
import torch

from n3dr.nerf.field import contract_linf, to_unit_cube
from n3dr.nerf.losses import distortion_loss, interlevel_loss, outer_bound
from n3dr.nerf.renderer import composite, expected_depth, median_depth, render_weights
from n3dr.nerf.samplers import (
    OccupancyGrid,
    compact_occupied,
    inverse_unit_cube,
    pdf_edges,
    piecewise_edges,
)


def test_contraction_by_hand():
    x = torch.tensor([[0.5, -0.2, 0.9], [2.0, 0.0, 0.0], [2.0, 1.0, 0.0], [-4.0, 4.0, 1.0]])
    y = contract_linf(x)
    torch.testing.assert_close(y[0], x[0])  # inside the unit box: unchanged
    torch.testing.assert_close(y[1], torch.tensor([1.5, 0.0, 0.0]))  # (2 - 1/2) · (1, 0, 0)
    torch.testing.assert_close(y[2], torch.tensor([1.5, 0.75, 0.0]))  # 1.5 · (1, 0.5, 0)
    torch.testing.assert_close(y[3], torch.tensor([-1.75, 1.75, 0.4375]))  # 1.75 · (-1, 1, 0.25)
    u = to_unit_cube(x)
    assert torch.all((u >= 0) & (u <= 1))
    torch.testing.assert_close(inverse_unit_cube(u), x, atol=1e-5, rtol=1e-5)


def test_render_weights_by_hand():
    dens = torch.tensor([[1.0, 2.0, 0.0]])
    deltas = torch.tensor([[0.5, 0.25, 1.0]])
    w, trans = render_weights(dens, deltas)
    a1 = 1 - math.exp(-0.5)
    # T1 = 1, T2 = exp(-0.5), T3 = exp(-1); alpha3 = 0
    torch.testing.assert_close(trans, torch.tensor([[1.0, math.exp(-0.5), math.exp(-1.0)]]))
    torch.testing.assert_close(w, torch.tensor([[a1, math.exp(-0.5) * a1, 0.0]]))
    rgb, acc = composite(torch.tensor([[[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]]]), w, torch.tensor([0.0, 0.0, 1.0]))
    assert float(acc) == pytest.approx(1 - math.exp(-1.0))
    torch.testing.assert_close(rgb, torch.tensor([[a1, math.exp(-0.5) * a1, math.exp(-1.0)]]))


def test_expected_and_median_depth_by_hand():
    w = torch.tensor([[0.1, 0.3, 0.4, 0.2]])
    t = torch.tensor([[1.0, 2.0, 3.0, 4.0]])
    assert float(expected_depth(w, t)) == pytest.approx(0.1 + 0.6 + 1.2 + 0.8)
    assert float(median_depth(w, t)) == 3.0  # cdf 0.1, 0.4, 0.8 → first ≥ 0.5 is sample 3


def test_distortion_loss_matches_quadratic_form():
    g = torch.Generator().manual_seed(0)
    edges = torch.sort(torch.rand(3, 9, generator=g) * 5, dim=-1).values
    w = torch.rand(3, 8, generator=g)
    t0, t1 = edges[:, :-1], edges[:, 1:]
    m, d = 0.5 * (t0 + t1), t1 - t0
    brute = (w[:, :, None] * w[:, None, :] * (m[:, :, None] - m[:, None, :]).abs()).sum((1, 2)) + (w**2 * d).sum(-1) / 3
    assert float(distortion_loss(t0, t1, w)) == pytest.approx(float(brute.mean()), rel=1e-5)


def test_outer_bound_and_interlevel_by_hand():
    prop_edges = torch.tensor([[0.0, 1.0, 2.0, 3.0]])
    prop_w = torch.tensor([[0.2, 0.5, 0.3]])
    # interval [0.5, 1.5) overlaps bins 0 and 1; [2.2, 2.8) only bin 2
    b = outer_bound(torch.tensor([[0.5, 2.2]]), torch.tensor([[1.5, 2.8]]), prop_edges, prop_w)
    torch.testing.assert_close(b, torch.tensor([[0.7, 0.3]]))
    fe = torch.tensor([[0.5, 1.5, 2.2]])
    # final weights 0.9 on [0.5,1.5) (bound 0.7) and 0.1 on [1.5,2.2) (bound 0.8)
    loss = interlevel_loss(fe, torch.tensor([[0.9, 0.1]]), [prop_edges], [prop_w])
    assert float(loss) == pytest.approx((0.9 - 0.7) ** 2 / 0.9, rel=1e-4)


def test_piecewise_sampler_uniform_then_disparity():
    e = piecewise_edges(torch.tensor([0.0]), torch.tensor([1000.0]), 8, split_dist=2.0)[0]
    # g = t / 4 up to t = 2 (g = 0.5), then 1 - 1/t; 9 edges uniform in g from 0 to 0.999
    assert e[0] == pytest.approx(0.0) and e[-1] == pytest.approx(1000.0, rel=1e-3)
    assert torch.all(e[1:] > e[:-1])
    assert int((e <= 2.0 + 1e-6).sum()) == 5  # half the intervals are uniform inside the split
    torch.testing.assert_close(e[:5], torch.linspace(0, 1.998, 5), atol=2e-3, rtol=0)
    g = torch.Generator().manual_seed(0)
    ej = piecewise_edges(torch.full((4,), 0.1), torch.full((4,), 50.0), 16, 2.0, jitter=True, generator=g)
    assert torch.all(ej[:, 1:] >= ej[:, :-1]) and torch.all(ej >= 0.1 - 1e-6) and torch.all(ej <= 50.0 + 1e-4)


def test_pdf_sampling_concentrates_on_heavy_bin():
    edges = torch.tensor([[0.0, 1.0, 2.0, 3.0, 4.0]])
    w = torch.tensor([[0.0, 0.0, 1.0, 0.0]])
    e = pdf_edges(edges, w, 32, padding=0.01)
    # 1 / 1.04 of the mass is in [2, 3): at least 29 of 32 intervals land there
    inside = ((e[0, :-1] >= 2.0) & (e[0, 1:] <= 3.0)).sum()
    assert int(inside) >= 29
    assert torch.all(e[:, 1:] >= e[:, :-1])


def test_compact_occupied_by_hand():
    edges = torch.tensor([[0.0, 1.0, 2.0, 3.0, 4.0], [0.0, 1.0, 2.0, 3.0, 4.0]])
    occ = torch.tensor([[False, True, True, True], [True, False, False, False]])
    t0, t1, valid = compact_occupied(edges, occ, max_samples=2, spread=False)
    torch.testing.assert_close(t0, torch.tensor([[1.0, 2.0], [0.0, 4.0]]))
    torch.testing.assert_close(t1, torch.tensor([[2.0, 3.0], [1.0, 4.0]]))
    assert valid.tolist() == [[True, True], [True, False]]
    # spread: 3 occupied > 2 kept → every 2nd one, stretched over 2 intervals (clipped at the far end)
    t0, t1, valid = compact_occupied(edges, occ, max_samples=2)
    torch.testing.assert_close(t0, torch.tensor([[1.0, 3.0], [0.0, 4.0]]))
    torch.testing.assert_close(t1, torch.tensor([[3.0, 4.0], [1.0, 4.0]]))
    assert valid.tolist() == [[True, True], [True, False]]


def test_compact_occupied_spread_covers_the_whole_stretch():
    edges = torch.linspace(0.0, 10.0, 101)[None, :]
    occ = torch.ones(1, 100, dtype=torch.bool)
    t0, t1, valid = compact_occupied(edges, occ, max_samples=16)
    # stride ceil(100 / 16) = 7: 15 samples whose intervals tile [0, 10] without gaps
    assert int(valid.sum()) == 15
    torch.testing.assert_close(t0[0, 0], torch.tensor(0.0))
    torch.testing.assert_close(t1[0, 14], torch.tensor(10.0))
    torch.testing.assert_close(t0[0, 1:15], t1[0, :14])


def test_occupancy_grid_finds_a_ball():
    grid = OccupancyGrid(res=32, alpha_threshold=0.01, step_len=0.05)

    def density(x):
        return 50.0 * (x.norm(dim=-1) < 0.5).float()

    frac = grid.update(density, inverse_unit_cube)
    # the ball of radius 0.5 in scene units is radius 0.125 in the unit cube: 4/3 π 0.125^3 ≈ 0.8 %
    assert 0.005 < frac < 0.03
    q = grid.query(torch.tensor([[0.0, 0.0, 0.0], [0.3, 0.0, 0.0], [0.9, 0.9, 0.0], [-5.0, 0.0, 0.0]]))
    assert q.tolist() == [True, True, False, False]
