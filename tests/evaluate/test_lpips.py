"""Offline LPIPS: numpy-only unpickling, published layer shapes and linear heads, sanity values."""

from __future__ import annotations

import io
import os
import pickle

import numpy as np
import pytest
import torch

from n3dr.evaluate.lpips import LPIPS, NumpyOnlyUnpickler, load_numpy_pickle, weights_path
from n3dr.evaluate.metrics import lpips

# Σw and Σw² of each v0.1 linear head in the `lpips` 0.1.4 wheel (lpips/weights/v0.1/*.pth,
# read with torch.load(weights_only=True)): the published heads.
PUBLISHED_HEADS = {
    "alex": [(64, 2.349532, 0.636459), (192, 16.143027, 8.83444), (384, 39.268439, 18.545543),
             (256, 27.197178, 8.929994), (256, 20.317177, 3.537529)],
    "vgg": [(64, 6.925992, 2.796457), (128, 8.858334, 1.202299), (256, 17.515006, 1.612504),
            (512, 51.521323, 7.912702), (512, 47.034854, 5.616562)],
}


class _Evil:
    def __reduce__(self):
        return (os.system, ("echo pwned",))


def test_unpickler_refuses_anything_but_numpy():
    data = pickle.dumps({"x": _Evil()})
    with pytest.raises(pickle.UnpicklingError, match="only numpy arrays"):
        NumpyOnlyUnpickler(io.BytesIO(data)).load()
    ok = pickle.dumps({"a": np.arange(3, dtype=np.float32)})
    np.testing.assert_array_equal(NumpyOnlyUnpickler(io.BytesIO(ok)).load()["a"], [0, 1, 2])


def test_alexnet_layers_match_torchvision_alexnet():
    m = LPIPS("alex")
    convs = [mod for mod in m.slices.modules() if isinstance(mod, torch.nn.Conv2d)]
    got = [(tuple(c.weight.shape), c.stride, c.padding) for c in convs]
    assert got == [((64, 3, 11, 11), (4, 4), (2, 2)), ((192, 64, 5, 5), (1, 1), (2, 2)),
                   ((384, 192, 3, 3), (1, 1), (1, 1)), ((256, 384, 3, 3), (1, 1), (1, 1)),
                   ((256, 256, 3, 3), (1, 1), (1, 1))]
    pools = [mod for mod in m.slices.modules() if isinstance(mod, torch.nn.MaxPool2d)]
    assert [(p.kernel_size, p.stride) for p in pools] == [(3, 2), (3, 2)]


def test_vgg_has_13_convs_and_5_taps():
    m = LPIPS("vgg")
    convs = [mod for mod in m.slices.modules() if isinstance(mod, torch.nn.Conv2d)]
    assert len(convs) == 13 and all(c.kernel_size == (3, 3) for c in convs)
    feats = m.features(torch.zeros(1, 3, 64, 64))
    assert [f.shape[1] for f in feats] == [64, 128, 256, 512, 512]
    assert [f.shape[-1] for f in feats] == [64, 32, 16, 8, 4]


@pytest.mark.parametrize("net", ["alex", "vgg"])
def test_linear_heads_are_the_published_ones(net):
    m = LPIPS(net)
    for head, (ch, s1, s2) in zip(m.heads, PUBLISHED_HEADS[net], strict=True):
        w = head.weight.double()
        assert tuple(w.shape) == (1, ch, 1, 1)
        # the heads are stored as float32: sums agree to ~1e-6 relative
        assert float(w.sum()) == pytest.approx(s1, abs=2e-5)
        assert float((w * w).sum()) == pytest.approx(s2, abs=2e-5)
        assert float(w.min()) >= 0.0  # LPIPS heads are trained non-negative


def test_weights_file_is_plain_numpy():
    raw = load_numpy_pickle(weights_path("alex"))
    assert raw["AlexNet_0"]["Conv_0"]["kernel"].shape == (11, 11, 3, 64)


def test_lpips_sanity_values():
    rng = np.random.default_rng(0)
    img = rng.random((64, 64, 3)).astype(np.float32)
    assert lpips(img, img) == pytest.approx(0.0, abs=1e-7)
    small = np.clip(img + rng.normal(0, 0.02, img.shape), 0, 1).astype(np.float32)
    large = np.clip(img + rng.normal(0, 0.2, img.shape), 0, 1).astype(np.float32)
    d_small, d_large = lpips(img, small), lpips(img, large)
    assert 0.0 < d_small < d_large
    assert lpips(img, large, "vgg") > 0.0
