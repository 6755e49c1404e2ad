"""Input encodings: multi-resolution hash grid (vectorised over levels) and spherical harmonics.

The hash grid follows instant-NGP: level ``l`` has resolution ``floor(base_res * b**l)`` with
``b = exp((ln max_res - ln base_res) / (L - 1))``; a level whose ``(res + 1)**3`` vertices fit
the table is indexed densely (no collisions), finer levels are hashed with
``(x * 1) ^ (y * 2654435761) ^ (z * 805459861) mod T``. All levels and all 8 corners are
processed by one gather on a complex64 view of the table, so each vertex's two features move
as one 8-byte element forward (gather) and backward (``index_add_``).

:class:`NaiveHashEncoding` is the per-level, per-corner, all-levels-hashed way (the pure-torch
fallback of nerfstudio); it is kept for the benchmark only.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from n3dr.nerf.cpu_kernels import HashEncodeCPU, hashgrid_ext

PRIMES = (1, 2654435761, 805459861)
# The same primes as int32 two's complement: products wrap like uint32 and the low log2(T)
# bits (all we keep, T a power of two) are identical to the uint32 hash.
_PRIMES_I32 = tuple(p - (1 << 32) if p >= (1 << 31) else p for p in PRIMES)


def level_resolutions(n_levels: int, base_res: int, max_res: int) -> list[int]:
    """Grid resolution of each level, ``floor(base_res * b**l)``, coarse to fine."""
    if n_levels == 1:
        return [int(base_res)]
    b = math.exp((math.log(max_res) - math.log(base_res)) / (n_levels - 1))
    return [int(math.floor(base_res * b**lvl + 1e-6)) for lvl in range(n_levels)]


def coarse_to_fine_weights(n_levels: int, progress_levels: float) -> Tensor:
    """BARF-style level weights (L,): level ``l`` ramps 0→1 as ``progress_levels`` goes l→l+1.

    ``w_l = (1 - cos(pi * clamp(progress_levels - l, 0, 1))) / 2`` (BARF eq. 14, on hash
    levels): ``progress_levels = k`` means the k coarsest levels are fully on.
    """
    lv = torch.arange(n_levels, dtype=torch.float32)
    a = (progress_levels - lv).clamp(0.0, 1.0)
    return (1.0 - torch.cos(math.pi * a)) / 2.0


class HashEncoding(nn.Module):
    """Multi-resolution hash grid encoding of points in [0, 1]^3.

    Args:
        n_levels: number of levels L.
        features_per_level: F; must be 2 (the complex64 trick).
        log2_table_size: log2 of entries per level T.
        base_res: coarsest resolution.
        max_res: finest resolution.
        init_scale: table initialised uniformly in ±init_scale.
    """

    def __init__(self, n_levels: int = 16, features_per_level: int = 2, log2_table_size: int = 19,
                 base_res: int = 16, max_res: int = 2048, init_scale: float = 1e-3) -> None:
        super().__init__()
        if features_per_level != 2:
            raise ValueError("HashEncoding stores two features per level as one complex64 element")
        self.n_levels = n_levels
        self.table_size = 1 << log2_table_size
        self.resolutions = level_resolutions(n_levels, base_res, max_res)
        T = self.table_size
        dense = [(r + 1) ** 3 <= T for r in self.resolutions]
        self.n_dense = sum(dense)
        if any(dense[self.n_dense:]):
            raise ValueError("level resolutions must increase")
        self.register_buffer("res", torch.tensor(self.resolutions, dtype=torch.int32), persistent=False)
        self.register_buffer("dense", torch.tensor(dense, dtype=torch.bool), persistent=False)
        self.register_buffer("offsets", torch.arange(n_levels, dtype=torch.int32) * T, persistent=False)
        corners = torch.tensor([[(c >> 0) & 1, (c >> 1) & 1, (c >> 2) & 1] for c in range(8)], dtype=torch.int32)
        self.register_buffer("corners", corners, persistent=False)
        self.table = nn.Parameter(torch.empty(n_levels * T, 2).uniform_(-init_scale, init_scale))
        self.register_buffer("level_weights", torch.ones(n_levels), persistent=False)

    @property
    def n_output_dims(self) -> int:
        return 2 * self.n_levels

    def set_coarse_to_fine(self, progress_levels: float | None) -> None:
        """Mask hash levels BARF-style; ``None`` unlocks every level."""
        if progress_levels is None:
            self.level_weights.fill_(1.0)
        else:
            self.level_weights.copy_(coarse_to_fine_weights(self.n_levels, progress_levels))

    def corner_indices_and_weights(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """Table rows (N, L, 8) int32 and trilinear weights (N, L, 8) of points x (N, 3) in [0, 1].

        Corner c = (bit0, bit1, bit2) of its index selects the upper vertex along x, y, z.
        Dense levels (a prefix: the coarse ones) use ``x + y (r+1) + z (r+1)^2``, the others the hash.
        """
        N = x.shape[0]
        pos = x[:, None, :] * self.res[None, :, None].to(x.dtype)  # (N, L, 3)
        base_f = torch.minimum(torch.floor(pos), (self.res - 1)[None, :, None].to(x.dtype)).clamp_min(0.0)
        frac = pos - base_f
        base = base_f.to(torch.int32)
        # per-axis lower/upper vertex (N, L, 3, 2) and weights (N, L, 3, 2)
        v = torch.stack([base, base + 1], dim=-1)
        w = torch.stack([1.0 - frac, frac], dim=-1)
        wx, wy, wz = w[:, :, 0], w[:, :, 1], w[:, :, 2]
        wts = (wz[:, :, :, None, None] * wy[:, :, None, :, None] * wx[:, :, None, None, :]).reshape(N, self.n_levels, 8)
        nd = self.n_dense
        parts = []
        if nd > 0:
            r1 = (self.res[:nd] + 1)[None, :, None]
            vx, vy, vz = v[:, :nd, 0], v[:, :nd, 1] * r1, v[:, :nd, 2] * (r1 * r1)
            parts.append((vz[:, :, :, None, None] + vy[:, :, None, :, None] + vx[:, :, None, None, :]).reshape(N, nd, 8))
        if nd < self.n_levels:
            vx = v[:, nd:, 0] * _PRIMES_I32[0]
            vy = v[:, nd:, 1] * _PRIMES_I32[1]
            vz = v[:, nd:, 2] * _PRIMES_I32[2]
            h = (vz[:, :, :, None, None] ^ vy[:, :, None, :, None] ^ vx[:, :, None, None, :]) & (self.table_size - 1)
            parts.append(h.reshape(N, self.n_levels - nd, 8))
        idx = (parts[0] if len(parts) == 1 else torch.cat(parts, dim=1)) + self.offsets[None, :, None]
        return idx, wts

    def forward(self, x: Tensor, use_kernel: bool | None = None) -> Tensor:
        """Encode points x (N, 3) in [0, 1]^3 → features (N, 2 L), levels coarse to fine.

        On the CPU the compiled kernel (:mod:`n3dr.nerf.cpu_kernels`) computes the same thing
        when it is available (``use_kernel=None``: whenever it is; False forces pure torch).
        """
        x = x.float()
        if x.shape[0] == 0:  # e.g. a chunk of rays that all miss the occupied cells
            return x.new_zeros((0, 2 * self.n_levels)) + 0.0 * self.table.sum()
        if use_kernel is not False and x.device.type == "cpu" and self.table.dtype == torch.float32:
            if hashgrid_ext() is not None:
                return HashEncodeCPU.apply(x, self.table, self.res, self.level_weights, self.n_dense, self.table_size)
            if use_kernel:
                raise RuntimeError("the CPU hash-grid kernel is unavailable")
        idx, w = self.corner_indices_and_weights(x)
        table_c = torch.view_as_complex(self.table)  # (L T,) complex64: one 8-byte element per vertex
        # index_select's backward is index_add_ (fast); advanced indexing would use index_put_
        g = torch.view_as_real(table_c.index_select(0, idx.reshape(-1)).reshape(idx.shape))  # (N, L, 8, 2)
        feats = (g * w[..., None]).sum(dim=2) * self.level_weights[None, :, None]  # (N, L, 2)
        return feats.reshape(x.shape[0], 2 * self.n_levels)


class NaiveHashEncoding(nn.Module):
    """Reference/baseline hash grid: every level hashed, one gather per level and corner.

    This is how nerfstudio's pure-torch fallback computes the encoding (int64 arithmetic,
    row gathers of a (L T, F) table, trilinear blend, a Python loop over levels). Same
    interface as :class:`HashEncoding`; used by ``scripts/bench_nerf.py``.
    """

    def __init__(self, n_levels: int = 16, features_per_level: int = 2, log2_table_size: int = 19,
                 base_res: int = 16, max_res: int = 2048, init_scale: float = 1e-3) -> None:
        super().__init__()
        self.n_levels = n_levels
        self.F = features_per_level
        self.table_size = 1 << log2_table_size
        self.resolutions = level_resolutions(n_levels, base_res, max_res)
        self.table = nn.Parameter(torch.empty(n_levels * self.table_size, features_per_level).uniform_(-init_scale, init_scale))

    @property
    def n_output_dims(self) -> int:
        return self.F * self.n_levels

    def forward(self, x: Tensor) -> Tensor:
        out = []
        for lvl, res in enumerate(self.resolutions):
            pos = x * res
            lo = torch.floor(pos).long().clamp(0, res - 1)
            frac = pos - lo
            acc = 0.0
            for c in range(8):
                o = torch.tensor([(c >> 0) & 1, (c >> 1) & 1, (c >> 2) & 1], device=x.device)
                v = lo + o
                h = (v[:, 0] * PRIMES[0]) ^ (v[:, 1] * PRIMES[1]) ^ (v[:, 2] * PRIMES[2])
                h = h % self.table_size + lvl * self.table_size
                w = torch.where(o.bool(), frac, 1.0 - frac).prod(dim=-1, keepdim=True)
                acc = acc + self.table[h] * w
            out.append(acc)
        return torch.cat(out, dim=-1)


def spherical_harmonics_deg4(d: Tensor) -> Tensor:
    """Real SH basis up to degree 4 (exclusive; 16 values) of unit directions d (N, 3) → (N, 16).

    Same ordering and constants as tiny-cuda-nn's ``SphericalHarmonics`` with degree 4.
    """
    x, y, z = d.unbind(-1)
    xx, yy, zz = x * x, y * y, z * z
    return torch.stack([
        torch.full_like(x, 0.28209479177387814),
        -0.48860251190291987 * y,
        0.48860251190291987 * z,
        -0.48860251190291987 * x,
        1.0925484305920792 * x * y,
        -1.0925484305920792 * y * z,
        0.94617469575755997 * zz - 0.31539156525251999,
        -1.0925484305920792 * x * z,
        0.54627421529603959 * (xx - yy),
        0.59004358992664352 * y * (-3.0 * xx + yy),
        2.8906114426405538 * x * y * z,
        0.45704579946446572 * y * (1.0 - 5.0 * zz),
        0.3731763325901154 * z * (5.0 * zz - 3.0),
        0.45704579946446572 * x * (1.0 - 5.0 * zz),
        1.4453057213202769 * z * (xx - yy),
        0.59004358992664352 * x * (-xx + 3.0 * yy),
    ], dim=-1)
