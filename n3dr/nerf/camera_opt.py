"""Camera pose refinement: per-image SO3xR3 or SE3 corrections with an L2 prior.

Each image ``i`` owns a 6-vector ``δ_i = (ρ, ω)`` (translation part first, like nerfstudio),
zero at start. The corrected pose is ``T_world_cam' = T_world_cam · Δ(δ_i)``: the correction
acts in the camera's own frame, so its size does not depend on where the camera is.
``SO3xR3`` uses ``Δ = (exp(ω), ρ)``; ``SE3`` the full exponential map. Learning rate, prior
weight and the BARF-style coarse-to-fine level mask (:mod:`n3dr.nerf.encodings`) are the
guard-rails that keep noisy UWB poses converging instead of drifting.
"""

from __future__ import annotations

from typing import Literal

import torch
from torch import Tensor, nn

CameraOptMode = Literal["off", "SO3xR3", "SE3"]


def skew(w: Tensor) -> Tensor:
    """Skew-symmetric matrices (N, 3, 3) of vectors (N, 3)."""
    z = torch.zeros_like(w[:, 0])
    return torch.stack([
        torch.stack([z, -w[:, 2], w[:, 1]], -1),
        torch.stack([w[:, 2], z, -w[:, 0]], -1),
        torch.stack([-w[:, 1], w[:, 0], z], -1),
    ], dim=-2)


def _taylor_coeffs(theta2: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """sin θ/θ, (1 - cos θ)/θ², (θ - sin θ)/θ³ (N,), stable at θ → 0."""
    theta = theta2.clamp_min(1e-12).sqrt()
    small = theta2 < 1e-6
    a = torch.where(small, 1.0 - theta2 / 6.0, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24.0, (1.0 - torch.cos(theta)) / theta2.clamp_min(1e-12))
    c = torch.where(small, 1.0 / 6.0 - theta2 / 120.0, (theta - torch.sin(theta)) / (theta2 * theta).clamp_min(1e-12))
    return a, b, c


def exp_so3(w: Tensor) -> Tensor:
    """Rodrigues: rotation matrices (N, 3, 3) of axis-angle vectors (N, 3)."""
    W = skew(w)
    a, b, _ = _taylor_coeffs((w * w).sum(-1))
    eye = torch.eye(3, dtype=w.dtype, device=w.device).expand_as(W)
    return eye + a[:, None, None] * W + b[:, None, None] * (W @ W)


def exp_so3xr3(delta: Tensor) -> Tensor:
    """Corrections (N, 3, 4) ``[exp(ω) | ρ]`` of 6-vectors (N, 6) = (ρ, ω)."""
    return torch.cat([exp_so3(delta[:, 3:]), delta[:, :3, None]], dim=-1)


def exp_se3(delta: Tensor) -> Tensor:
    """SE(3) exponential (N, 3, 4) of twists (N, 6) = (ρ, ω): ``[exp(ω) | V ρ]``."""
    w = delta[:, 3:]
    W = skew(w)
    a, b, c = _taylor_coeffs((w * w).sum(-1))
    eye = torch.eye(3, dtype=w.dtype, device=w.device).expand_as(W)
    R = eye + a[:, None, None] * W + b[:, None, None] * (W @ W)
    V = eye + b[:, None, None] * W + c[:, None, None] * (W @ W)
    return torch.cat([R, (V @ delta[:, :3, None])], dim=-1)


def compose(T_a: Tensor, T_b: Tensor) -> Tensor:
    """T_a · T_b for (N, 3, 4) rigid transforms."""
    R = T_a[:, :, :3] @ T_b[:, :, :3]
    t = T_a[:, :, :3] @ T_b[:, :, 3:] + T_a[:, :, 3:]
    return torch.cat([R, t], dim=-1)


class CameraOptimizer(nn.Module):
    """Per-image pose corrections (n_images, 6) applied as ``T · Δ(δ)``."""

    def __init__(self, n_images: int, mode: CameraOptMode = "SO3xR3") -> None:
        super().__init__()
        if mode not in ("off", "SO3xR3", "SE3"):
            raise ValueError(f"unknown camera optimiser mode {mode!r}")
        self.mode = mode
        self.pose_adjustment = nn.Parameter(torch.zeros(max(n_images, 1), 6))
        if mode == "off":
            self.pose_adjustment.requires_grad_(False)

    def corrections(self, idx: Tensor) -> Tensor:
        """Corrections Δ (N, 3, 4) of image indices (N,)."""
        d = self.pose_adjustment[idx]
        if self.mode == "SE3":
            return exp_se3(d)
        return exp_so3xr3(d)

    def apply(self, T_world_cam: Tensor, idx: Tensor) -> Tensor:
        """Corrected poses (N, 3, 4) of poses (N, 3, 4) of images idx (N,)."""
        if self.mode == "off":
            return T_world_cam
        return compose(T_world_cam, self.corrections(idx))

    def prior_loss(self, weight_trans: float, weight_rot: float) -> Tensor:
        """L2 prior ``λ_t mean‖ρ‖² + λ_r mean‖ω‖²`` that keeps the corrections small."""
        d = self.pose_adjustment
        return weight_trans * (d[:, :3] ** 2).sum(-1).mean() + weight_rot * (d[:, 3:] ** 2).sum(-1).mean()
