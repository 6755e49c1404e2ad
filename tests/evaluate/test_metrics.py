"""PSNR and SSIM by hand."""

from __future__ import annotations

import numpy as np
import pytest

from n3dr.evaluate.metrics import image_metrics, psnr, ssim


def test_psnr_by_hand_and_masked():
    a = np.zeros((4, 4, 3))
    b = np.full((4, 4, 3), 0.1)  # MSE 0.01 → 20 dB
    assert psnr(a, b) == pytest.approx(20.0)
    b2 = b.copy()
    m = np.zeros((4, 4), bool)
    m[0, 0] = True
    b2[0, 0] = 0.0  # the masked pixel is exact
    assert psnr(a, b2, m) == float("inf")
    assert psnr(a, b2) == pytest.approx(-10 * np.log10(0.01 * 15 / 16))


def test_ssim_identity_and_degradation():
    rng = np.random.default_rng(0)
    x = rng.random((32, 32, 3))
    assert ssim(x, x) == pytest.approx(1.0)
    assert ssim(x, 1.0 - x) < 0.0  # anti-correlated structure
    noisy = np.clip(x + rng.normal(0, 0.1, x.shape), 0, 1)
    assert 0.0 < ssim(x, noisy) < 0.95
    # constant images: only the luminance term; μ 0.2 vs 0.4 → (2·0.08 + c1) / (0.2 + c1)
    c1 = 0.01**2
    assert ssim(np.full((16, 16), 0.2), np.full((16, 16), 0.4)) == pytest.approx((0.16 + c1) / (0.2 + c1))


def test_image_metrics_skips_lpips_on_tiny_images():
    x = np.zeros((16, 16, 3))
    assert "lpips_alex" not in image_metrics(x, x)
