"""Hash grid and SH encodings against slow reference implementations and hand values."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from n3dr.nerf.encodings import (
    PRIMES,
    HashEncoding,
    NaiveHashEncoding,
    coarse_to_fine_weights,
    level_resolutions,
    spherical_harmonics_deg4,
)


def reference_encode(x: np.ndarray, table: np.ndarray, resolutions: list[int], T: int) -> np.ndarray:
    """Slow per-point, per-level, per-corner hash-grid encoding in float64 and Python ints.

    Dense index for levels whose (res+1)^3 vertices fit in T, else the instant-NGP hash.
    """
    L = len(resolutions)
    out = np.zeros((x.shape[0], L, 2))
    for n in range(x.shape[0]):
        for lvl, res in enumerate(resolutions):
            pos = x[n] * res
            lo = np.minimum(np.floor(pos), res - 1).astype(int)
            frac = pos - lo
            for c in range(8):
                o = [(c >> k) & 1 for k in range(3)]
                v = [int(lo[k] + o[k]) for k in range(3)]
                if (res + 1) ** 3 <= T:
                    idx = v[0] + v[1] * (res + 1) + v[2] * (res + 1) ** 2
                else:
                    idx = ((v[0] * PRIMES[0]) ^ (v[1] * PRIMES[1]) ^ (v[2] * PRIMES[2])) % T
                w = 1.0
                for k in range(3):
                    w *= frac[k] if o[k] else 1.0 - frac[k]
                out[n, lvl] += w * table[lvl * T + idx]
    return out.reshape(x.shape[0], 2 * L)


def test_level_resolutions_match_nerfacto_growth():
    # nerfacto: 16 levels from 16 to 2048, b = exp((ln 2048 - ln 16) / 15) = 1.3819
    r = level_resolutions(16, 16, 2048)
    assert r[:6] == [16, 22, 30, 42, 58, 80]
    assert r[-1] == 2048 and r[-2] == 1482


def test_hash_encoding_matches_slow_reference():
    torch.manual_seed(0)
    enc = HashEncoding(n_levels=6, log2_table_size=12, base_res=4, max_res=64, init_scale=1.0)
    # table 4096: levels with (res+1)^3 <= 4096 (res <= 15) are dense, finer ones hashed
    assert 0 < enc.n_dense < 6
    x = torch.rand(40, 3, dtype=torch.float32)
    x[0] = torch.tensor([0.0, 0.0, 0.0])
    x[1] = torch.tensor([1.0, 1.0, 1.0])  # upper boundary uses the last cell
    got = enc(x).detach().double().numpy()
    ref = reference_encode(x.double().numpy(), enc.table.detach().double().numpy(), enc.resolutions, enc.table_size)
    # float32 trilinear blend of O(1) values: errors ~1e-7
    np.testing.assert_allclose(got, ref, atol=2e-6)


def test_hash_encoding_gradient_matches_reference_weights():
    torch.manual_seed(1)
    enc = HashEncoding(n_levels=4, log2_table_size=10, base_res=4, max_res=32, init_scale=1.0)
    x = torch.rand(7, 3)
    g = torch.randn(7, 8)
    (enc(x) * g).sum().backward()
    # reference gradient: d/d table of sum(g * ref(table)) = ref applied to unit tables, linear in table
    T = enc.table_size
    grad = enc.table.grad.double().numpy()
    # check a few table rows by finite differences of the (linear) reference
    rows = np.unique(np.nonzero(np.abs(grad).sum(1))[0])[:12]
    base = enc.table.detach().double().numpy()
    for r in rows:
        for f in range(2):
            t2 = base.copy()
            t2[r, f] += 1.0
            d = reference_encode(x.double().numpy(), t2, enc.resolutions, T) - reference_encode(x.double().numpy(), base, enc.resolutions, T)
            assert (d * g.double().numpy()).sum() == pytest.approx(grad[r, f], abs=1e-5)


def test_naive_encoding_equals_fast_one_on_hashed_levels():
    torch.manual_seed(2)
    fast = HashEncoding(8, 2, 12, 8, 256, init_scale=1.0)
    naive = NaiveHashEncoding(8, 2, 12, 8, 256, init_scale=1.0)
    naive.table.data.copy_(fast.table.data)
    x = torch.rand(200, 3)
    a = fast(x).view(200, 8, 2)[:, fast.n_dense:]
    b = naive(x).view(200, 8, 2)[:, fast.n_dense:]
    torch.testing.assert_close(a, b, atol=1e-6, rtol=0)


def test_coarse_to_fine_weights_by_hand():
    w = coarse_to_fine_weights(4, 1.5)
    # level 0 fully on (a = 1), level 1 half way (a = 0.5 → 0.5), levels 2, 3 off
    torch.testing.assert_close(w, torch.tensor([1.0, 0.5, 0.0, 0.0]), atol=1e-6, rtol=0)
    assert torch.all(coarse_to_fine_weights(4, 4.0) == 1.0)


def test_spherical_harmonics_hand_values_and_orthonormality():
    z = spherical_harmonics_deg4(torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64))[0]
    assert z[0] == pytest.approx(0.5 / math.sqrt(math.pi))
    assert z[2] == pytest.approx(math.sqrt(3 / (4 * math.pi)))
    assert z[6] == pytest.approx(math.sqrt(5 / (16 * math.pi)) * 2)  # 3 z^2 - 1 = 2
    assert z[12] == pytest.approx(math.sqrt(7 / (16 * math.pi)) * 2)  # 5 z^3 - 3 z = 2
    # Monte-Carlo over a Fibonacci sphere: (4π / N) Σ Y_i Y_j = δ_ij
    n = 20000
    i = np.arange(n) + 0.5
    phi = np.arccos(1 - 2 * i / n)
    theta = math.pi * (1 + 5**0.5) * i
    d = np.stack([np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)], -1)
    Y = spherical_harmonics_deg4(torch.from_numpy(d)).numpy()
    G = 4 * math.pi * Y.T @ Y / n
    np.testing.assert_allclose(G, np.eye(16), atol=2e-3)  # quadrature error of 20k points


@pytest.mark.parametrize("degree", [1, 2, 4])
def test_view_sh_degree_sets_how_much_the_colour_can_depend_on_the_view(degree):
    """Degree 1 feeds only the constant SH band: the colour of a point is the same from every
    direction (to float precision); higher degrees let it vary, and the colour MLP's input is
    degree² SH values + the geometry feature."""
    from n3dr.nerf.field import NerfactoField

    torch.manual_seed(0)
    field = NerfactoField(n_images=3, n_levels=4, log2_table_size=10, max_res=64, appearance_dim=0,
                          view_sh_degree=degree)
    assert field.color_mlp[0].in_features == degree * degree + field.geo_feat_dim
    x = torch.rand(1, 3).expand(64, 3) * 0.5
    d = torch.nn.functional.normalize(torch.randn(64, 3), dim=-1)
    with torch.no_grad():
        _, rgb = field(x, d, None)
    spread = float((rgb.max(dim=0).values - rgb.min(dim=0).values).max())
    if degree == 1:
        assert spread < 1e-6
    else:
        assert spread > 1e-4  # a random colour MLP is not constant in a 4- or 16-value input


def test_view_sh_degree_out_of_range_is_refused():
    from n3dr.nerf.field import NerfactoField

    with pytest.raises(ValueError, match="view_sh_degree"):
        NerfactoField(n_images=1, n_levels=2, log2_table_size=8, max_res=16, view_sh_degree=5)
