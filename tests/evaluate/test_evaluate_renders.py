"""Splat renders and the image scores computed on them."""

from __future__ import annotations

import numpy as np
import pytest

from n3dr.evaluate.config import EvaluationConfig
from n3dr.evaluate.io import sample_mesh_uniform
from n3dr.evaluate.report import _Lpips, evaluate_clouds, image_scores
from n3dr.evaluate.splat import RenderSettings, render_cloud, virtual_cameras
from n3dr.geometry import CameraIntrinsics, look_at_T_world_cam


def test_a_point_lands_on_its_pixel_and_the_nearest_splat_wins() -> None:
    K = CameraIntrinsics(64, 64, 50.0, 50.0, 32.0, 32.0)
    T = look_at_T_world_cam(np.array([0.0, -1.0, 0.0]), np.zeros(3))  # camera on −y looking at +y
    # camera x = world +x, camera y = world −z; a point 0.1 m right of the centre at 1 m depth
    # projects to u = 32 + 50·0.1 = 37, v = 32
    pts = np.array([[0.1, 0.0, 0.0], [0.1, 0.5, 0.0]])  # second one behind the first
    cols = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    rgb, depth = render_cloud(pts, cols, T, K, radius_m=0.001)
    assert depth[32, 37] == pytest.approx(1.0)
    np.testing.assert_allclose(rgb[32, 37], [1.0, 0.0, 0.0])  # red is nearer
    assert np.isinf(depth[0, 0]) and rgb[0, 0].sum() == 0.0


def test_virtual_cameras_look_at_the_centre_from_one_distance() -> None:
    c = np.array([0.0, 0.0, 1.0])
    K, poses = virtual_cameras(c, 0.3, RenderSettings(n_views=10))
    d = [np.linalg.norm(T[:3, 3] - c) for T in poses]
    assert np.ptp(d) < 1e-9
    for T in poses:  # optical axis (+z) through the centre
        to_c = (c - T[:3, 3]) / np.linalg.norm(c - T[:3, 3])
        assert float(T[:3, 2] @ to_c) == pytest.approx(1.0)
    elev = [np.degrees(np.arcsin((T[2, 3] - c[2]) / d[0])) for T in poses]
    assert min(elev) >= -15.0 and max(elev) <= 75.0


def test_ssim_is_1_and_lpips_0_for_identical_renders_and_both_worse_when_perturbed(solid) -> None:
    pts, _ = sample_mesh_uniform(*solid, 20_000, seed=1)
    cfg = EvaluationConfig(render_views=3, render_size_px=96, chamfer_points=20_000, registration="none")
    same, _ = evaluate_clouds(pts, pts, cfg)
    assert same["ssim"]["mean"] == pytest.approx(1.0, abs=1e-12)
    assert same["lpips"]["mean"] == pytest.approx(0.0, abs=1e-6)
    assert same["psnr"]["mean"] == float("inf")
    assert same["hausdorff"]["symmetric_m"] == 0.0 and same["fscore"]["0.005"] == 1.0
    noisy = pts + np.random.default_rng(0).normal(scale=0.01, size=pts.shape)
    worse, _ = evaluate_clouds(noisy, pts, cfg)
    assert worse["ssim"]["mean"] < 0.95
    assert worse["lpips"]["mean"] > 0.02
    assert worse["psnr"]["mean"] < 30.0
    assert worse["fscore"]["0.005"] < 0.6  # 1 cm noise per axis: most points are > 5 mm off


def test_image_scores_psnr_of_known_images() -> None:
    a = np.zeros((64, 64, 3))
    b = np.full((64, 64, 3), 0.1)  # MSE 0.01 → 20 dB
    lp = _Lpips("alex")
    lp.set_reference([b, b])
    s = image_scores([a, b], [b, b], lp)
    assert s["psnr"]["mean"] == float("inf")  # one pair identical
    lp.set_reference([b])
    s = image_scores([a], [b], lp)
    assert s["psnr"]["mean"] == pytest.approx(20.0)
    assert s["lpips"]["mean"] > 0.0


def test_a_grey_cloud_is_scored_in_grey_against_a_coloured_reference(solid) -> None:
    """A monochrome capture's cloud that carries the reference's luma exactly is a perfect match
    in grey (PSNR > 100 dB: only float rounding of the luma differs, SSIM 1); scored in colour the
    same cloud would be penalised for the missing hue."""
    from n3dr.evaluate.report import is_grey, to_grey

    pts, _ = sample_mesh_uniform(*solid, 20_000, seed=1)
    rng = np.random.default_rng(3)
    colours = rng.uniform(0.0, 1.0, size=(len(pts), 3))  # saturated random texture
    grey = to_grey(colours)
    assert is_grey(grey) and not is_grey(colours)
    assert is_grey(np.clip(grey + rng.integers(-1, 2, size=grey.shape) / 255.0, 0, 1))  # 8-bit rounding of a grey NeRF
    np.testing.assert_allclose(grey[:, 0], colours @ [0.299, 0.587, 0.114])
    cfg = EvaluationConfig(render_views=3, render_size_px=96, chamfer_points=20_000, registration="none")
    m, _ = evaluate_clouds(pts, pts, cfg, recon_colors=grey, reference_colors=colours)
    assert m["render"]["shading"] == "grey"
    assert m["psnr"]["mean"] > 100.0 and m["ssim"]["mean"] == pytest.approx(1.0, abs=1e-9)
    both, _ = evaluate_clouds(pts, pts, cfg, recon_colors=colours, reference_colors=colours)
    assert both["render"]["shading"] == "colors" and both["psnr"]["mean"] == float("inf")
