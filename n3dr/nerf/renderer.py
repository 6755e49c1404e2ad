"""Volume rendering: weights, accumulation, expected and median depth, compositing (pure).

Shapes: R rays, S samples per ray; samples are intervals ``[t0, t1)`` along unit directions.
"""

from __future__ import annotations

import torch
from torch import Tensor


def render_weights(density: Tensor, deltas: Tensor) -> tuple[Tensor, Tensor]:
    """Weights and transmittance (R, S) of densities (R, S) over interval lengths (R, S).

    ``alpha_i = 1 - exp(-σ_i δ_i)``, ``T_i = exp(-Σ_{j<i} σ_j δ_j)``, ``w_i = T_i alpha_i``.
    """
    sd = density * deltas
    alpha = 1.0 - torch.exp(-sd)
    trans = torch.exp(-torch.cumsum(torch.cat([torch.zeros_like(sd[:, :1]), sd[:, :-1]], dim=-1), dim=-1))
    return trans * alpha, trans


def accumulate(weights: Tensor, values: Tensor) -> Tensor:
    """Weighted sum along samples: weights (R, S), values (R, S, C) → (R, C)."""
    return (weights[..., None] * values).sum(dim=-2)


def expected_depth(weights: Tensor, t_mid: Tensor, eps: float = 1e-10) -> Tensor:
    """Expected ray distance (R,) normalised by the accumulation; t_mid (R, S)."""
    acc = weights.sum(dim=-1)
    return (weights * t_mid).sum(dim=-1) / acc.clamp_min(eps)


def median_depth(weights: Tensor, t_mid: Tensor) -> Tensor:
    """Median ray distance (R,): first sample where the cumulative weight reaches 0.5 (last if never)."""
    cdf = torch.cumsum(weights, dim=-1)
    idx = torch.searchsorted(cdf.contiguous(), torch.full_like(cdf[:, :1], 0.5)).clamp(max=t_mid.shape[-1] - 1)
    return torch.gather(t_mid, -1, idx).squeeze(-1)


def composite(rgb_samples: Tensor, weights: Tensor, background: Tensor) -> tuple[Tensor, Tensor]:
    """Pixel colours (R, 3) and accumulation (R,) over a background (R, 3) or (3,)."""
    acc = weights.sum(dim=-1)
    rgb = accumulate(weights, rgb_samples) + (1.0 - acc)[:, None] * background
    return rgb, acc
