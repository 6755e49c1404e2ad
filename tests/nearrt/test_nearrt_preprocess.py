"""Each preprocessing step on tiny hand-checked images."""

from __future__ import annotations

import numpy as np
import pytest

from n3dr.errors import InputError
from n3dr.nearrt.config import PreprocessConfig
from n3dr.nearrt.preprocess import (
    apply_chain,
    clahe,
    equalize_histogram,
    gamma_correct,
    highpass_sharpen,
    image_quality_problem,
    remove_background,
    unsharp_mask,
)


def _step(lo: int = 50, hi: int = 150) -> np.ndarray:
    img = np.full((16, 16), lo, np.uint8)
    img[:, 8:] = hi
    return img


def test_unsharp_mask_keeps_flat_and_overshoots_edges() -> None:
    flat = np.full((9, 9), 77, np.uint8)
    assert np.array_equal(unsharp_mask(flat, 1.5, 1.0), flat)
    out = unsharp_mask(_step(), 1.0, 1.0).astype(int)
    # Away from the edge nothing changes; next to it the dark side undershoots and the
    # bright side overshoots (that is what sharpening means).
    assert out[5, 0] == 50 and out[5, 15] == 150
    assert out[5, 7] < 50 and out[5, 8] > 150
    # amount=0 is the identity
    assert np.array_equal(unsharp_mask(_step(), 1.0, 0.0), _step())


def test_highpass_sharpen_hand_values() -> None:
    img = np.full((5, 5), 50, np.uint8)
    img[2, 2] = 100
    out = highpass_sharpen(img, 0.25).astype(int)
    # centre: 100 + 0.25 * 4 * (100 - 50) = 150; 4-neighbour: 50 - 0.25 * 50 = 37.5 -> 38 (round half even)
    assert out[2, 2] == 150
    assert out[1, 2] == 38 and out[2, 1] == 38
    assert out[0, 0] == 50  # diagonal pixels are outside the cross kernel


def test_equalize_stretches_low_contrast() -> None:
    rng = np.random.default_rng(0)
    img = rng.integers(100, 111, size=(32, 32)).astype(np.uint8)
    out = equalize_histogram(img)
    assert out.min() < 30 and out.max() == 255  # 11 grey levels spread over the full range
    rgb = np.dstack([img, img, img])
    out_rgb = equalize_histogram(rgb)
    assert out_rgb.shape == rgb.shape and out_rgb.max() > 240


def test_clahe_raises_local_contrast() -> None:
    rng = np.random.default_rng(1)
    img = rng.integers(120, 131, size=(64, 64)).astype(np.uint8)
    out = clahe(img, 2.0, 8)
    assert out.shape == img.shape and out.dtype == np.uint8
    assert out.std() > 2 * img.std()


def test_gamma_hand_values() -> None:
    img = np.array([[0, 64, 255]], np.uint8)
    assert gamma_correct(img, 0.5).tolist() == [[0, 128, 255]]  # 255*sqrt(64/255) = 127.75
    assert gamma_correct(img, 1.0).tolist() == img.tolist()
    assert gamma_correct(img, 2.0).tolist() == [[0, 16, 255]]  # 255*(64/255)^2 = 16.06
    with pytest.raises(InputError):
        gamma_correct(img, 0.0)


def test_remove_background_blanks_uniform_surround() -> None:
    img = np.full((40, 40), 200, np.uint8)
    img[10:30, 10:30] = 60  # the "object"
    out = remove_background(img, 12.0)
    assert (out[:5, :] == 0).all() and (out[:, -5:] == 0).all()
    assert (out[14:26, 14:26] == 60).all()


def test_apply_chain_modes_and_default() -> None:
    rng = np.random.default_rng(2)
    bgr = rng.integers(0, 256, size=(24, 32, 3)).astype(np.uint8)
    bw = apply_chain(bgr, PreprocessConfig())
    assert bw.shape == (24, 32) and bw.dtype == np.uint8
    rgb = apply_chain(bgr, PreprocessConfig(color_mode="rgb", steps=["clahe", "gamma", "background"]))
    assert rgb.shape == (24, 32, 3)
    import cv2

    ident = apply_chain(bgr, PreprocessConfig(steps=[]))
    assert np.array_equal(ident, cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY))


def test_bad_arrays_raise_typed_errors() -> None:
    with pytest.raises(InputError):
        unsharp_mask(np.zeros((4, 4), np.float32))
    with pytest.raises(InputError):
        highpass_sharpen(np.zeros((4, 4, 2), np.uint8))


def test_image_quality_problem() -> None:
    assert "black" in image_quality_problem(np.zeros((8, 8), np.uint8), blank_std_max=2, black_mean_max=6)
    assert "blank" in image_quality_problem(np.full((8, 8), 128, np.uint8), blank_std_max=2, black_mean_max=6)
    assert image_quality_problem(_step(), blank_std_max=2, black_mean_max=6) is None
