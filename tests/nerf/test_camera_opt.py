"""Lie-group maps against scipy, and pose recovery of a known perturbation on the sphere scene."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.linalg import expm
from scipy.spatial.transform import Rotation

from n3dr.nerf.camera_opt import CameraOptimizer, compose, exp_se3, exp_so3
from n3dr.nerf.export import refine_poses
from n3dr.nerf.trainer import to_tensors


def test_exp_so3_matches_scipy():
    w = torch.tensor([[0.1, -0.2, 0.3], [1e-9, 0.0, 0.0], [2.0, 1.0, -0.5]], dtype=torch.float64)
    R = exp_so3(w).numpy()
    np.testing.assert_allclose(R, Rotation.from_rotvec(w.numpy()).as_matrix(), atol=1e-12)


def test_exp_se3_matches_matrix_exponential():
    xi = torch.tensor([[0.3, -0.1, 0.2, 0.4, 0.5, -0.6], [0.1, 0.2, 0.3, 0.0, 0.0, 0.0]], dtype=torch.float64)
    T = exp_se3(xi).numpy()
    for k in range(2):
        rho, w = xi[k, :3].numpy(), xi[k, 3:].numpy()
        M = np.zeros((4, 4))
        M[:3, :3] = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
        M[:3, 3] = rho
        np.testing.assert_allclose(T[k], expm(M)[:3], atol=1e-10)


def test_prior_is_zero_at_start_and_quadratic():
    cam = CameraOptimizer(3, "SE3")
    assert float(cam.prior_loss(1e-2, 1e-3).detach()) == 0.0
    with torch.no_grad():
        cam.pose_adjustment[0] = torch.tensor([1.0, 0, 0, 0, 2.0, 0])
    # mean over 3 images of 1e-2·1 and 1e-3·4
    assert float(cam.prior_loss(1e-2, 1e-3).detach()) == pytest.approx((1e-2 + 4e-3) / 3)


def _pose_errors(T_a: torch.Tensor, T_b: torch.Tensor) -> tuple[float, float]:
    """Mean rotation error (deg) and translation error (normalised units) of (N, 3, 4) poses."""
    R = T_a[:, :, :3].transpose(1, 2) @ T_b[:, :, :3]
    ang = torch.arccos(((R.diagonal(dim1=1, dim2=2).sum(-1) - 1) / 2).clamp(-1, 1))
    return float(torch.rad2deg(ang).mean()), float((T_a[:, :, 3] - T_b[:, :, 3]).norm(dim=-1).mean())


def _reprojection_px(T_a: torch.Tensor, T_b: torch.Tensor, pts: torch.Tensor, f_px: float) -> float:
    """Mean pixel distance between projections of scene points (M, 3) through poses (N, 3, 4) a and b."""

    def proj(T):
        pc = (pts[None] - T[:, None, :, 3]) @ T[:, :, :3]  # R^T (p - t), (N, M, 3)
        return f_px * pc[..., :2] / pc[..., 2:]

    return float((proj(T_a) - proj(T_b)).norm(dim=-1).mean())


@pytest.mark.slow
def test_camera_optimizer_recovers_known_perturbation(trained_sphere):
    tr, splits, _ = trained_sphere
    data = to_tensors(splits.train, tr.norm, tr.device)
    true = data.rays.poses.clone()
    g = torch.Generator().manual_seed(3)
    n = true.shape[0]
    # perturb every camera by 5° about a random axis and 0.1 units (5 % of the camera distance)
    axis = torch.nn.functional.normalize(torch.randn(n, 3, generator=g), dim=-1)
    delta = torch.cat([0.1 * torch.nn.functional.normalize(torch.randn(n, 3, generator=g), dim=-1),
                       axis * np.deg2rad(5.0)], dim=-1)
    pert = CameraOptimizer(n, "SE3")
    with torch.no_grad():
        pert.pose_adjustment.copy_(delta)
        data.rays.poses.copy_(compose(true, pert.corrections(torch.arange(n))))
    rot0, tr0 = _pose_errors(data.rays.poses, true)
    cam = refine_poses(tr.model, data.images, data.rays, "SO3xR3", iters=150, lr=3e-3,
                       rays_per_batch=512, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        refined = cam.apply(data.rays.poses, torch.arange(n))
    rot1, tr1 = _pose_errors(refined, true)
    # points on the sphere surface (radius 0.3 m → 0.3 · scale normalised units)
    pts = torch.nn.functional.normalize(torch.randn(64, 3, generator=g), dim=-1) * 0.3 * tr.norm.scale
    f_px = splits.train.intrinsics[0].fx
    px0 = _reprojection_px(data.rays.poses, true, pts, f_px)
    px1 = _reprojection_px(refined, true, pts, f_px)
    assert rot0 == pytest.approx(5.0, abs=1e-3)
    # The frozen field pins what the images constrain: the object's reprojection error (2.2 px
    # on 24-px images) falls to about a quarter (measured 0.55 px; asserted < 35 %) and the
    # rotation error to under half (measured 2.2°; asserted < 60 %). Translation alone is not
    # asserted: at 2 units distance a sideways shift and a rotation look alike (0.1 units ≈ 3°),
    # and the blur of a 24-px field leaves that split weakly observable.
    assert px1 < 0.35 * px0, (px0, px1, tr0, tr1)
    assert rot1 < 0.6 * rot0, (rot0, rot1)
