"""Losses: RGB, proposal interlevel (mip-NeRF 360) and distortion (pure).

Shapes: R rays; ``edges`` (R, S + 1) are sample interval boundaries along the ray.
"""

from __future__ import annotations

import torch
from torch import Tensor


def rgb_loss(pred: Tensor, target: Tensor) -> Tensor:
    """Mean squared error of colours (R, 3)."""
    return torch.mean((pred - target) ** 2)


def outer_bound(t0: Tensor, t1: Tensor, edges: Tensor, weights: Tensor) -> Tensor:
    """Weight that a histogram (edges (R, P+1), weights (R, P)) puts on each target interval.

    For target intervals ``[t0, t1)`` (R, S) returns (R, S): the sum of the weights of every
    histogram bin that overlaps the interval (the mip-NeRF 360 outer measure).
    """
    cw = torch.cat([torch.zeros_like(weights[:, :1]), torch.cumsum(weights, dim=-1)], dim=-1)  # (R, P+1)
    starts, ends = edges[:, :-1].contiguous(), edges[:, 1:].contiguous()
    n = weights.shape[-1]
    lo = (torch.searchsorted(starts, t0.contiguous(), right=True) - 1).clamp(0, n - 1)
    hi = torch.searchsorted(ends, t1.contiguous(), right=True).clamp(0, n - 1)
    return torch.gather(cw[:, 1:], -1, hi) - torch.gather(cw[:, :-1], -1, lo)


def interlevel_loss(final_edges: Tensor, final_weights: Tensor, prop_edges: list[Tensor],
                    prop_weights: list[Tensor], eps: float = 1e-7) -> Tensor:
    """Proposal loss: final weights (stop-gradient) must lie under each proposal's outer bound."""
    w = final_weights.detach()
    t0, t1 = final_edges[:, :-1].detach(), final_edges[:, 1:].detach()
    total = final_weights.new_zeros(())
    for e, pw in zip(prop_edges, prop_weights, strict=True):
        bound = outer_bound(t0, t1, e.detach(), pw)
        total = total + torch.mean(torch.sum(torch.clamp(w - bound, min=0.0) ** 2 / (w + eps), dim=-1))
    return total


def distortion_loss(t0: Tensor, t1: Tensor, weights: Tensor) -> Tensor:
    """Mip-NeRF 360 distortion loss, mean over rays, in O(S); intervals ``[t0, t1)`` (R, S) sorted.

    ``Σ_ij w_i w_j |m_i - m_j| + 1/3 Σ_i w_i² δ_i`` with midpoints m and lengths δ of the intervals.
    """
    mid = 0.5 * (t0 + t1)
    delta = t1 - t0
    wm = weights * mid
    w_excl = torch.cumsum(weights, dim=-1) - weights
    wm_excl = torch.cumsum(wm, dim=-1) - wm
    bi = 2.0 * torch.sum(weights * (mid * w_excl - wm_excl), dim=-1)
    uni = torch.sum(weights**2 * delta, dim=-1) / 3.0
    return torch.mean(bi + uni)
