"""Ray samplers: piecewise initial sampler, PDF resampling, proposal annealing, occupancy grid.

Shapes: R rays; ``edges`` (R, S + 1) are sorted interval boundaries (ray distances in the
normalised scene frame along unit directions).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from n3dr.nerf.field import to_unit_cube


def _stratify(u: Tensor, jitter: bool, generator: torch.Generator | None) -> Tensor:
    """Jitter edges u (R, K) inside the span of their neighbouring midpoints (stratified)."""
    if not jitter:
        return u
    mids = 0.5 * (u[:, 1:] + u[:, :-1])
    lo = torch.cat([u[:, :1], mids], dim=-1)
    hi = torch.cat([mids, u[:, -1:]], dim=-1)
    r = torch.rand(u.shape, generator=generator, device=u.device, dtype=u.dtype)
    return lo + (hi - lo) * r


def piecewise_edges(near: Tensor, far: Tensor, n: int, split_dist: float, *, jitter: bool = False,
                    generator: torch.Generator | None = None) -> Tensor:
    """Initial sampler: uniform in distance up to ``split_dist``, linear in disparity beyond.

    The spacing ``g(t) = t / (2 s)`` for ``t < s`` and ``1 - s / (2 t)`` beyond (s = split_dist)
    is sampled uniformly between g(near) and g(far); near, far (R,) → edges (R, n + 1).
    """
    s = float(split_dist)

    def g(t: Tensor) -> Tensor:
        return torch.where(t < s, t / (2.0 * s), 1.0 - s / (2.0 * t.clamp_min(1e-9)))

    def g_inv(u: Tensor) -> Tensor:
        return torch.where(u < 0.5, 2.0 * s * u, s / (2.0 * (1.0 - u).clamp_min(1e-9)))

    steps = torch.linspace(0.0, 1.0, n + 1, device=near.device, dtype=near.dtype)
    g0, g1 = g(near)[:, None], g(far)[:, None]
    u = _stratify(g0 + (g1 - g0) * steps[None, :], jitter, generator)
    return g_inv(u)


def pdf_edges(edges: Tensor, weights: Tensor, n: int, *, jitter: bool = False, padding: float = 0.01,
              generator: torch.Generator | None = None, eps: float = 1e-5) -> Tensor:
    """Resample n intervals (R, n + 1) from the histogram (edges (R, P+1), weights (R, P)).

    Inverse-CDF sampling of ``weights + padding`` with one jitter per ray (``use_single_jitter``).
    """
    w = weights.detach() + padding
    w_sum = w.sum(dim=-1, keepdim=True)
    w = w + torch.relu(eps - w_sum) / w.shape[-1]
    pdf = w / w.sum(dim=-1, keepdim=True)
    cdf = torch.cat([torch.zeros_like(pdf[:, :1]), torch.cumsum(pdf, dim=-1).clamp(max=1.0)], dim=-1)
    k = n + 1
    R = edges.shape[0]
    if jitter:
        u = torch.linspace(0.0, 1.0 - 1.0 / k, k, device=edges.device, dtype=edges.dtype)[None, :]
        u = u + torch.rand((R, 1), generator=generator, device=edges.device, dtype=edges.dtype) / k
    else:
        u = torch.linspace(0.0, 1.0, k, device=edges.device, dtype=edges.dtype)[None, :].expand(R, k)
        u = u.contiguous()
    idx = torch.searchsorted(cdf.contiguous(), u, right=True)
    below = (idx - 1).clamp(0, cdf.shape[-1] - 1)
    above = idx.clamp(0, cdf.shape[-1] - 1)
    c0, c1 = torch.gather(cdf, -1, below), torch.gather(cdf, -1, above)
    b0, b1 = torch.gather(edges, -1, below), torch.gather(edges, -1, above)
    t = ((u - c0) / (c1 - c0).clamp_min(1e-9)).clamp(0.0, 1.0)
    out = b0 + t * (b1 - b0)
    return torch.sort(out.detach(), dim=-1).values


def anneal_weights(weights: Tensor, progress: float, anneal_progress: float, slope: float = 10.0) -> Tensor:
    """Proposal weight annealing ``w ** a``, ``a = b x / ((b - 1) x + 1)``, x = progress / anneal_progress."""
    x = min(max(progress / max(anneal_progress, 1e-9), 0.0), 1.0)
    a = (slope * x) / ((slope - 1.0) * x + 1.0)
    return weights**a if a < 1.0 else weights


class OccupancyGrid(nn.Module):
    """Instant-NGP-style occupancy grid over the contracted unit cube (res³ cells).

    Keeps an exponential moving average of the density in every cell; a cell is occupied when
    its density times ``step_len`` (an alpha proxy) exceeds ``min(alpha_threshold, mean)``, then
    the mask is dilated by one cell. Until the first update every cell is occupied.
    """

    def __init__(self, res: int = 128, alpha_threshold: float = 0.01, decay: float = 0.95,
                 step_len: float = 0.01, box_half: float | None = None) -> None:
        super().__init__()
        self.res = res
        # None: the grid spans the contracted cube; else it spans the scene box ‖x‖∞ ≤ box_half
        self.box_half = box_half
        self.alpha_threshold = alpha_threshold
        self.decay = decay
        self.step_len = step_len
        self.register_buffer("density_ema", torch.zeros(res, res, res))
        self.register_buffer("occupied", torch.ones(res, res, res, dtype=torch.bool))
        self.register_buffer("n_updates", torch.zeros((), dtype=torch.long))

    def cell_index(self, u: Tensor) -> Tensor:
        """Flat cell index (N,) of unit-cube points u (N, 3)."""
        c = (u * self.res).long().clamp(0, self.res - 1)
        return (c[:, 0] * self.res + c[:, 1]) * self.res + c[:, 2]

    def query(self, x: Tensor) -> Tensor:
        """Occupancy (N,) bool of normalised scene points x (N, 3)."""
        return self.occupied.reshape(-1)[self.cell_index(self.to_unit(x))]

    def density_at(self, x: Tensor) -> Tensor:
        """The grid's density estimate (N,) at normalised scene points x (N, 3), zero in empty cells.

        Before the first update every cell is occupied with an unknown density: 1 everywhere.
        """
        c = self.cell_index(self.to_unit(x))
        occ = self.occupied.reshape(-1)[c]
        if int(self.n_updates) == 0:
            return occ.float()
        return torch.where(occ, self.density_ema.reshape(-1)[c], torch.zeros((), device=x.device))

    def to_unit(self, x: Tensor) -> Tensor:
        """Scene points (N, 3) → grid coordinates in [0, 1]^3 (contracted cube or scene box)."""
        if self.box_half is None:
            return to_unit_cube(x)
        return (x / self.box_half + 1.0) * 0.5

    def from_unit(self, u: Tensor) -> Tensor:
        """Inverse of :meth:`to_unit`: grid coordinates (N, 3) → scene points."""
        if self.box_half is None:
            return inverse_unit_cube(u)
        return (u * 2.0 - 1.0) * self.box_half

    @torch.no_grad()
    def update(self, density_fn, inv_contract, fraction: float = 0.25,
               generator: torch.Generator | None = None, chunk: int = 1 << 16, occupied_too: bool = False) -> float:
        """Re-estimate a random ``fraction`` of the cells (all on the first call); returns occupancy.

        ``density_fn`` maps scene points (N, 3) to densities (N,); ``inv_contract`` maps unit-cube
        points to scene points. ``occupied_too``: also re-estimate as many cells drawn from the
        occupied ones (nerfacc's way), so fog that training has cleared leaves the grid quickly
        instead of waiting for a uniform draw to reach it.
        """
        dev = self.density_ema.device
        n_cells = self.res**3
        if int(self.n_updates) == 0:
            cells = torch.arange(n_cells, device=dev)
        else:
            n = int(n_cells * fraction)
            cells = torch.randint(0, n_cells, (n,), generator=generator, device=dev)
            if occupied_too:
                occ_idx = self.occupied.view(-1).nonzero().squeeze(-1)
                if occ_idx.numel():
                    pick = torch.randint(0, occ_idx.numel(), (min(n, occ_idx.numel()),), generator=generator, device=dev)
                    cells = torch.cat([cells, occ_idx[pick]])
        r = self.res
        ijk = torch.stack([cells // (r * r), (cells // r) % r, cells % r], dim=-1).float()
        jit = torch.rand(ijk.shape, generator=generator, device=dev)
        u = (ijk + jit) / r
        dens = torch.cat([density_fn(inv_contract(u[i:i + chunk])) for i in range(0, u.shape[0], chunk)])
        flat = self.density_ema.view(-1)
        flat[cells] = torch.maximum(flat[cells] * self.decay, dens.float())
        a = self.density_ema * self.step_len
        thr = min(self.alpha_threshold, float(a.mean()))
        occ = (a > thr).float()[None, None]
        self.occupied.copy_(F.max_pool3d(occ, 3, stride=1, padding=1)[0, 0] > 0)
        self.n_updates += 1
        return float(self.occupied.float().mean())


def inverse_unit_cube(u: Tensor) -> Tensor:
    """Inverse of :func:`~n3dr.nerf.field.to_unit_cube`: unit-cube points (N, 3) → scene points."""
    y = u * 4.0 - 2.0
    n = y.abs().amax(dim=-1, keepdim=True).clamp_min(1e-9)
    # ‖y‖ = 2 - 1/‖x‖  ⇒  ‖x‖ = 1 / (2 - ‖y‖)
    nx = 1.0 / (2.0 - n).clamp_min(1e-3)
    return torch.where(n <= 1.0, y, y / n * nx)


def box_edges(o: Tensor, d: Tensor, half: float, n: int, near: float, *, jitter: bool = False,
              generator: torch.Generator | None = None) -> tuple[Tensor, Tensor]:
    """Uniform edges (R, n + 1) over each ray's chord through the box ‖x‖∞ ≤ half, and hit (R,) bool.

    Rays o, d (R, 3) (unit d); the chord starts no closer than ``near``. A ray that misses the box
    gets zero-length intervals at ``near`` (hit False). Jitter is stratified per interval.
    """
    inv = 1.0 / torch.where(d.abs() < 1e-9, torch.full_like(d, 1e-9), d)
    ta, tb = (-half - o) * inv, (half - o) * inv
    tn = torch.minimum(ta, tb).amax(dim=-1).clamp_min(near)
    tf = torch.maximum(ta, tb).amin(dim=-1)
    hit = tf > tn
    tf = torch.where(hit, tf, tn)
    steps = torch.linspace(0.0, 1.0, n + 1, device=o.device, dtype=o.dtype)
    u = _stratify(steps[None, :].expand(o.shape[0], n + 1).contiguous(), jitter, generator)
    return tn[:, None] + (tf - tn)[:, None] * u, hit


def compact_occupied(edges: Tensor, occupied: Tensor, max_samples: int, *, spread: bool = True) -> tuple[Tensor, Tensor, Tensor]:
    """Keep at most ``max_samples`` occupied intervals of each ray.

    edges (R, S+1), occupied (R, S) bool → t0, t1 (R, K) and valid (R, K) bool, with K ≤
    max_samples the largest count kept on any ray; unused slots are zero-length at the far end.
    A ray with more occupied intervals than ``max_samples`` keeps, with ``spread``, every s-th
    one (s = ceil(occupied / max_samples)) stretched over s intervals, so its samples still span
    the whole occupied stretch (early in training nearly every cell is occupied); without
    ``spread`` it keeps the first ``max_samples``.
    """
    R, S = occupied.shape
    rank = torch.cumsum(occupied.long(), dim=-1)
    if spread:
        n_occ = rank[:, -1:] if S else torch.zeros(R, 1, dtype=torch.long, device=edges.device)
        stride = torch.clamp((n_occ + max_samples - 1) // max_samples, min=1)  # (R, 1)
        keep = occupied & ((rank - 1) % stride == 0)
        slot_all = (rank - 1) // stride
    else:
        stride = torch.ones(R, 1, dtype=torch.long, device=edges.device)
        keep = occupied & (rank <= max_samples)
        slot_all = rank - 1
    K = max(int(keep.sum(dim=-1).max()) if R else 0, 1)
    far = edges[:, -1:].expand(R, K)
    t0 = far.clone()
    t1 = far.clone()
    valid = torch.zeros(R, K, dtype=torch.bool, device=edges.device)
    rr, ss = torch.nonzero(keep, as_tuple=True)
    slot = slot_all[rr, ss]
    a, b = edges[rr, ss], edges[rr, ss + 1]
    t0[rr, slot] = a
    t1[rr, slot] = torch.minimum(a + (b - a) * stride[rr, 0].to(edges.dtype), edges[rr, -1])
    valid[rr, slot] = True
    return t0, t1, valid


def subdivide_intervals(t0: Tensor, t1: Tensor, valid: Tensor, k: int) -> tuple[Tensor, Tensor, Tensor]:
    """Split every interval [t0, t1) (R, K) into ``k`` equal ones → t0, t1, valid (R, K·k), in ray order.

    A finer quadrature of the same samples' span: each sub-interval is valid where its parent was.
    """
    if k <= 1:
        return t0, t1, valid
    R, K = t0.shape
    f = torch.arange(k + 1, device=t0.device, dtype=t0.dtype) / k  # (k + 1,)
    e = t0[..., None] + (t1 - t0)[..., None] * f  # (R, K, k + 1)
    return (e[..., :-1].reshape(R, K * k), e[..., 1:].reshape(R, K * k),
            valid[..., None].expand(R, K, k).reshape(R, K * k))
