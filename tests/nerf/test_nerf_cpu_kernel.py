"""The compiled CPU hash-grid kernel computes exactly what the pure-torch encoding computes."""

from __future__ import annotations

import pytest
import torch

from n3dr.nerf.cpu_kernels import HashEncodeCPU, hashgrid_ext
from n3dr.nerf.encodings import HashEncoding


@pytest.fixture(scope="module")
def enc() -> HashEncoding:
    assert hashgrid_ext() is not None, "scripts/bootstrap builds the kernel; it must load here"
    torch.manual_seed(0)
    # T = 2^12: levels 16, 21, 27 fit densely ((r+1)^3 <= 4096 for r <= 15 only the first) and the
    # rest are hashed, so both index paths are exercised; a large init makes the features non-trivial
    e = HashEncoding(n_levels=8, log2_table_size=12, base_res=15, max_res=300, init_scale=0.5)
    assert 0 < e.n_dense < e.n_levels
    return e


def _points(n: int) -> torch.Tensor:
    x = torch.rand(n, 3)
    x[:4] = torch.tensor([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0], [1.0, 0.0, 0.5], [0.999999, 1e-7, 0.25]])
    return x


def test_forward_matches_torch(enc):
    x = _points(5000)
    with torch.no_grad():
        a = enc(x, use_kernel=True)
        b = enc(x, use_kernel=False)
    assert a.shape == (5000, 16)
    # float32 sums of 8 products in a different order: agreement to ~1e-7 of values ~0.5
    assert float((a - b).abs().max()) < 1e-5


@pytest.mark.parametrize("levels_on", [None, 3.4])
def test_backward_matches_torch(enc, levels_on):
    enc.set_coarse_to_fine(levels_on)
    try:
        x0 = _points(3000)
        g = torch.randn(3000, 16)
        grads = []
        for use in (True, False):
            x = x0.clone().requires_grad_(True)
            enc.table.grad = None
            (enc(x, use_kernel=use) * g).sum().backward()
            grads.append((x.grad.clone(), enc.table.grad.clone()))
        (gx_k, gt_k), (gx_t, gt_t) = grads
        # position gradients reach ~r * |table| ≈ 150; relative agreement 1e-5 (float32 reordering)
        assert float((gx_k - gx_t).abs().max()) <= 1e-5 * float(gx_t.abs().max()) + 1e-6
        assert float((gt_k - gt_t).abs().max()) <= 1e-5 * float(gt_t.abs().max()) + 1e-7
        if levels_on is not None:  # masked levels (4th level on 40 %, 5th.. off) get no table gradient
            T = enc.table_size
            assert float(gt_k[5 * T:].abs().max()) == 0.0
            assert float(gt_k[3 * T:4 * T].abs().max()) > 0.0
    finally:
        enc.set_coarse_to_fine(None)


def test_disabled_kernel_falls_back_to_torch(enc, monkeypatch):
    monkeypatch.setenv("N3DR_NERF_KERNELS", "torch")
    assert hashgrid_ext() is None
    x = _points(100)
    with torch.no_grad():
        y = enc(x)  # pure torch now
    monkeypatch.delenv("N3DR_NERF_KERNELS")
    with torch.no_grad():
        torch.testing.assert_close(enc(x), y, atol=1e-5, rtol=0)


def test_kernel_refuses_bad_inputs(enc):
    with pytest.raises(RuntimeError, match="x must be a contiguous CPU float32"):
        HashEncodeCPU.apply(torch.rand(10, 3, dtype=torch.float64), enc.table, enc.res, enc.level_weights,
                            enc.n_dense, enc.table_size)
    with pytest.raises(RuntimeError, match="table rows must be L"):
        HashEncodeCPU.apply(torch.rand(10, 3), enc.table[:-2], enc.res, enc.level_weights, enc.n_dense, enc.table_size)


@pytest.mark.parametrize("use", [True, False])
def test_no_points_gives_an_empty_encoding(enc, use):
    # a render chunk whose rays all miss the occupied cells has no samples; this crashed once
    y = enc(torch.zeros(0, 3), use_kernel=use)
    assert y.shape == (0, 16)
    y.sum().backward()  # and the backward is a no-op, not an error
