"""Image metrics: PSNR, SSIM and LPIPS (offline weights, :mod:`n3dr.evaluate.lpips`).

Images are float arrays (H, W, 3) in [0, 1]. SSIM uses an 11-px Gaussian window with σ = 1.5
and ``data_range = 1`` set explicitly (torchmetrics infers it per image otherwise).
"""

from __future__ import annotations

import math

import numpy as np


def psnr(pred: np.ndarray, target: np.ndarray, mask: np.ndarray | None = None) -> float:
    """PSNR in dB over all pixels, or over ``mask`` (H, W) bool pixels only."""
    pred = np.asarray(pred, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    if pred.shape != target.shape:
        raise ValueError(f"psnr: shapes differ {pred.shape} vs {target.shape}")
    err = (pred - target) ** 2
    if mask is not None:
        if not mask.any():
            return float("nan")
        err = err[mask]
    mse = float(err.mean())
    return float("inf") if mse == 0 else -10.0 * math.log10(mse)


def _gaussian_window(size: int = 11, sigma: float = 1.5) -> np.ndarray:
    x = np.arange(size) - (size - 1) / 2.0
    g = np.exp(-(x**2) / (2 * sigma**2))
    return g / g.sum()


def ssim(pred: np.ndarray, target: np.ndarray, data_range: float = 1.0) -> float:
    """Mean SSIM (Wang et al. 2004) with an 11-px Gaussian window (σ 1.5), valid region only."""
    from scipy.ndimage import correlate1d

    a = np.asarray(pred, dtype=np.float64)
    b = np.asarray(target, dtype=np.float64)
    if a.shape != b.shape:
        raise ValueError(f"ssim: shapes differ {a.shape} vs {b.shape}")
    if a.ndim == 2:
        a, b = a[..., None], b[..., None]
    g = _gaussian_window()
    half = len(g) // 2

    def blur(x: np.ndarray) -> np.ndarray:
        y = correlate1d(x, g, axis=0, mode="reflect")
        y = correlate1d(y, g, axis=1, mode="reflect")
        return y[half:-half, half:-half] if min(x.shape[:2]) > 2 * half else y

    c1, c2 = (0.01 * data_range) ** 2, (0.03 * data_range) ** 2
    mu_a, mu_b = blur(a), blur(b)
    saa = blur(a * a) - mu_a**2
    sbb = blur(b * b) - mu_b**2
    sab = blur(a * b) - mu_a * mu_b
    s = ((2 * mu_a * mu_b + c1) * (2 * sab + c2)) / ((mu_a**2 + mu_b**2 + c1) * (saa + sbb + c2))
    return float(s.mean())


_LPIPS_CACHE: dict[str, object] = {}
LPIPS_MIN_SIDE_PX = 64  # AlexNet's two stride-2 pools after a stride-4 conv need this much image


def lpips(pred: np.ndarray, target: np.ndarray, net: str = "alex") -> float:
    """LPIPS distance (v0.1 linear heads) between two RGB images in [0, 1]; lower is closer."""
    import torch

    from n3dr.evaluate.lpips import LPIPS

    if min(np.shape(pred)[:2]) < LPIPS_MIN_SIDE_PX:
        raise ValueError(f"lpips: images must be at least {LPIPS_MIN_SIDE_PX} px on each side, got {np.shape(pred)[:2]}")
    if net not in _LPIPS_CACHE:
        _LPIPS_CACHE[net] = LPIPS(net).eval()
    model = _LPIPS_CACHE[net]
    with torch.no_grad():
        ta = torch.from_numpy(np.asarray(pred, dtype=np.float32)).permute(2, 0, 1)[None]
        tb = torch.from_numpy(np.asarray(target, dtype=np.float32)).permute(2, 0, 1)[None]
        return float(model(ta, tb, normalize=True))  # type: ignore[operator]


def image_metrics(pred: np.ndarray, target: np.ndarray, mask: np.ndarray | None = None,
                  lpips_net: str | None = "alex") -> dict[str, float]:
    """PSNR, SSIM, LPIPS (and PSNR over ``mask`` pixels when given) of one image pair.

    LPIPS is left out for images smaller than ``LPIPS_MIN_SIDE_PX``.
    """
    out = {"psnr": psnr(pred, target), "ssim": ssim(pred, target)}
    if lpips_net and min(np.shape(pred)[:2]) >= LPIPS_MIN_SIDE_PX:
        out[f"lpips_{lpips_net}"] = lpips(pred, target, lpips_net)
    if mask is not None:
        out["psnr_object"] = psnr(pred, target, mask)
    return out
