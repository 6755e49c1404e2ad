"""The NeRF model: field + sampler (proposal networks or occupancy grid) + background + cameras.

:meth:`NerfModel.render_rays` takes rays in the normalised scene frame and returns a
:class:`RenderOutput`; :meth:`NerfModel.losses` turns it into the training loss terms.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from torch import Tensor, nn

from n3dr.nerf import losses as L
from n3dr.nerf.camera_opt import CameraOptimizer
from n3dr.nerf.field import BackgroundModel, DensityField, NerfactoField, ShellBackground
from n3dr.nerf.presets import NerfParams
from n3dr.nerf.renderer import composite, expected_depth, median_depth, render_weights
from n3dr.nerf.samplers import (
    OccupancyGrid,
    anneal_weights,
    box_edges,
    compact_occupied,
    pdf_edges,
    piecewise_edges,
    subdivide_intervals,
)


@dataclass
class RenderOutput:
    """Per-ray outputs (R, ...) and what the losses need."""

    rgb: Tensor  # (R, 3)
    accumulation: Tensor  # (R,)
    depth: Tensor  # (R,) median ray distance, normalised units
    expected_depth: Tensor  # (R,)
    weights: Tensor  # (R, S)
    t0: Tensor  # (R, S)
    t1: Tensor  # (R, S)
    edges: Tensor | None = None  # (R, S+1) when contiguous (proposal sampler)
    prop_edges: list[Tensor] = field(default_factory=list)
    prop_weights: list[Tensor] = field(default_factory=list)
    n_samples: int = 0


class NerfModel(nn.Module):
    """Nerfacto-style model; ``params`` fixes its architecture, ``n_images`` its embeddings."""

    def __init__(self, params: NerfParams, n_images: int, camera_opt: str = "SO3xR3") -> None:
        super().__init__()
        p = params
        self.params = p
        self.field = NerfactoField(
            n_images, p.n_levels, p.log2_table_size, p.base_res, p.max_res, p.geo_feat_dim,
            p.hidden_dim, 1, p.hidden_dim_color, 2, p.appearance_dim, p.average_init_density,
            p.view_sh_degree,
        )
        self.proposals = nn.ModuleList()
        self.occupancy: OccupancyGrid | None = None
        if p.sampler == "proposal":
            for mr in p.prop_max_res[: len(p.n_prop_samples)]:
                self.proposals.append(DensityField(p.prop_n_levels, p.prop_log2_table_size, p.base_res, mr, p.prop_width, 1))
        else:
            # alpha proxy: density over one field step inside the inner box
            if p.occ_box is None:
                step = 2.0 * (p.camera_distance + 1.0) / p.occ_candidates
            else:
                step = 2.0 * p.occ_box / p.occ_candidates
            self.occupancy = OccupancyGrid(p.occ_res, 0.01, 0.95, step, box_half=p.occ_box)
        # unbounded mode: a coarse grid over the contracted cube for what lies outside the box
        self.outer: OccupancyGrid | None = None
        if self.occupancy is not None and p.occ_box is not None and p.occ_outer:
            self.outer = OccupancyGrid(p.occ_outer_res, 0.01, 0.95, 2.0 * p.occ_box / p.occ_candidates, box_half=None)
        self.background: nn.Module | None = None
        if p.background == "mlp":
            self.background = BackgroundModel()
        elif p.background == "shells":
            self.background = ShellBackground(tuple(p.camera_distance * f for f in p.background_shells))
        # gauge-fixed: the corrections cannot move the rig as a whole (see camera_opt.py)
        self.camera_opt = CameraOptimizer(n_images, camera_opt, gauge_fix=True)  # type: ignore[arg-type]

    # -- parameter groups -------------------------------------------------------------
    def param_groups(self) -> dict[str, list[nn.Parameter]]:
        """Named groups: ``fields`` (field + background), ``proposal_networks``, ``camera_opt``."""
        groups = {"fields": list(self.field.parameters()) + (list(self.background.parameters()) if self.background else [])}
        if len(self.proposals):
            groups["proposal_networks"] = list(self.proposals.parameters())
        if self.camera_opt.mode != "off":
            groups["camera_opt"] = [self.camera_opt.pose_adjustment]
        return groups

    def set_coarse_to_fine(self, progress_levels: float | None) -> None:
        self.field.encoding.set_coarse_to_fine(progress_levels)

    # -- sampling -------------------------------------------------------------------
    def _initial_edges(self, R: int, n: int, device, jitter: bool, gen) -> Tensor:
        p = self.params
        near = torch.full((R,), p.near, device=device)
        far = torch.full((R,), p.far, device=device)
        return piecewise_edges(near, far, n, p.camera_distance + 1.0, jitter=jitter, generator=gen)

    def _sample_proposal(self, o: Tensor, d: Tensor, progress: float, train: bool, gen, update_props: bool):
        p = self.params
        R = o.shape[0]
        edges = self._initial_edges(R, p.n_prop_samples[0], o.device, train, gen)
        prop_edges, prop_weights = [], []
        # the proposal networks only place samples: no pose gradient flows through them
        o, d = o.detach(), d.detach()
        n_next = list(p.n_prop_samples[1:]) + [p.n_field_samples]
        for prop, n in zip(self.proposals, n_next, strict=True):
            mid = 0.5 * (edges[:, 1:] + edges[:, :-1])
            x = o[:, None, :] + d[:, None, :] * mid[..., None]
            with torch.set_grad_enabled(update_props and torch.is_grad_enabled()):
                dens = prop.density(x.reshape(-1, 3)).reshape(R, -1)
                w, _ = render_weights(dens, edges[:, 1:] - edges[:, :-1])
            prop_edges.append(edges)
            prop_weights.append(w)
            w_a = anneal_weights(w.detach(), progress, p.anneal_progress, p.anneal_slope) if train else w.detach()
            edges = pdf_edges(edges, w_a, n, jitter=train, generator=gen)
        return edges, prop_edges, prop_weights

    # -- rendering ------------------------------------------------------------------
    def render_rays(self, o: Tensor, d: Tensor, image_idx: Tensor | None, *, progress: float = 1.0,
                    train: bool = False, generator: torch.Generator | None = None,
                    update_props: bool = True) -> RenderOutput:
        """Render rays with origins o (R, 3) and unit directions d (R, 3) in the normalised frame."""
        p = self.params
        R = o.shape[0]
        prop_edges: list[Tensor] = []
        prop_weights: list[Tensor] = []
        edges = None
        if self.occupancy is None:
            edges, prop_edges, prop_weights = self._sample_proposal(o, d, progress, train, generator, update_props)
            t0, t1 = edges[:, :-1], edges[:, 1:]
            valid = None
        else:
            cand, occ, hit = self._occupied_candidates(o, d, train, generator)
            t0, t1, valid = compact_occupied(cand, occ, p.occ_max_samples, spread=p.occ_spread)
            if self.outer is not None:
                t0, t1, valid = self._add_outer_samples(o, d, t0, t1, valid, train, generator,
                                                        cand[:, 0], cand[:, -1], hit)
            if train and p.occ_ert_transmittance > 0.0:
                valid = self._early_termination(o, d, t0, t1, valid, p.occ_ert_transmittance)
            elif not train and p.occ_eval_subdivide > 1:
                # renders: a finer quadrature of the field than the training's jittered candidates
                # (their midpoints alias a surface thinner than one candidate interval), over the
                # stretch before the ray's transmittance falls below 1e-4 (a density-only pass)
                valid = self._early_termination(o, d, t0, t1, valid, 1e-4)
                t0, t1, valid = subdivide_intervals(t0, t1, valid, p.occ_eval_subdivide)
        S = t0.shape[1]
        mid = 0.5 * (t0 + t1)
        x = (o[:, None, :] + d[:, None, :] * mid[..., None]).reshape(-1, 3)
        dirs = d[:, None, :].expand(R, S, 3).reshape(-1, 3)
        idx = None if image_idx is None else image_idx[:, None].expand(R, S).reshape(-1)
        if valid is None:
            dens, rgb = self.field(x, dirs, idx)
            dens, rgb = dens.reshape(R, S), rgb.reshape(R, S, 3)
        else:
            vf = valid.reshape(-1)
            dens_v, rgb_v = self.field(x[vf], dirs[vf], None if idx is None else idx[vf])
            dens = torch.zeros(R * S, dtype=dens_v.dtype, device=o.device)
            rgb = torch.zeros(R * S, 3, dtype=rgb_v.dtype, device=o.device)
            dens = dens.index_put((vf.nonzero().squeeze(-1),), dens_v)
            rgb = rgb.index_put((vf.nonzero().squeeze(-1),), rgb_v)
            dens, rgb = dens.reshape(R, S), rgb.reshape(R, S, 3)
        weights, _ = render_weights(dens.float(), (t1 - t0))
        bg = self._background(o, d, rgb, weights)
        out_rgb, acc = composite(rgb.float(), weights, bg)
        return RenderOutput(
            rgb=out_rgb, accumulation=acc, depth=median_depth(weights, mid),
            expected_depth=expected_depth(weights, mid), weights=weights, t0=t0, t1=t1, edges=edges,
            prop_edges=prop_edges, prop_weights=prop_weights,
            n_samples=int(valid.sum()) if valid is not None else R * S,
        )

    def _occupied_candidates(self, o: Tensor, d: Tensor, train: bool, gen) -> tuple[Tensor, Tensor, Tensor | None]:
        """Candidate edges (R, C + 1) along the rays o, d (R, 3), their occupancy (R, C) bool, box hit (R,) or None.

        Candidates span the whole ray, or with ``occ_box`` only its chord through the object box
        (the background model covers the rest); occupancy is false off the chord.
        """
        p = self.params
        assert self.occupancy is not None
        if p.occ_box is None:
            cand, hit = self._initial_edges(o.shape[0], p.occ_candidates, o.device, train, gen), None
        else:
            cand, hit = box_edges(o.detach(), d.detach(), p.occ_box, p.occ_candidates, p.near, jitter=train, generator=gen)
        mid = 0.5 * (cand[:, 1:] + cand[:, :-1])
        x = o[:, None, :] + d[:, None, :] * mid[..., None]
        occ = self.occupancy.query(x.reshape(-1, 3)).reshape(o.shape[0], -1)
        return cand, (occ if hit is None else occ & hit[:, None]), hit

    @torch.no_grad()
    def hits_occupied(self, o: Tensor, d: Tensor) -> Tensor:
        """(R,) bool: the ray o, d (R, 3) crosses an occupied cell of the (inner) occupancy grid.

        Every ray does when the model has no grid or the grid has not been estimated yet.
        """
        if self.occupancy is None or int(self.occupancy.n_updates) == 0:
            return torch.ones(o.shape[0], dtype=torch.bool, device=o.device)
        return self._occupied_candidates(o, d, False, None)[1].any(dim=-1)

    @torch.no_grad()
    def _add_outer_samples(self, o: Tensor, d: Tensor, t0: Tensor, t1: Tensor, valid: Tensor, train: bool,
                           gen, t_in: Tensor, t_out: Tensor, hit: Tensor | None) -> tuple[Tensor, Tensor, Tensor]:
        """Unbounded mode: merge occupied samples outside the object box into (R, K) t0, t1, valid.

        Candidates from ``occ_outer_near_frac`` of the camera's distance to the centre to ``far``
        (uniform to ``camera_distance + 1``, linear in disparity beyond: :func:`piecewise_edges`), kept where the contracted-space grid is occupied and the
        point lies outside the box (the inner grid owns the box); at most ``occ_outer_max_samples``
        per ray, spread over the occupied stretch, clipped to the box's chord ``[t_in, t_out]`` (R,)
        on rays that ``hit`` it (R,) so that the two sets never overlap. The result is sorted along the ray.
        """
        p = self.params
        assert self.outer is not None and p.occ_box is not None
        R = o.shape[0]
        # no samples right in front of a camera: that space is flown through (a UAV's clearance),
        # and fog there is how a NeRF overfits single views
        near = (p.occ_outer_near_frac * o.detach().norm(dim=-1)).clamp_min(p.near)
        far = torch.full((R,), p.far, device=o.device)
        cand = piecewise_edges(near, far, p.occ_outer_candidates, p.camera_distance + 1.0, jitter=train, generator=gen)
        mid = 0.5 * (cand[:, 1:] + cand[:, :-1])
        x = (o.detach()[:, None, :] + d.detach()[:, None, :] * mid[..., None]).reshape(-1, 3)
        outside = x.abs().amax(dim=-1) > p.occ_box
        if p.occ_outer_pdf:
            # the outer grid as a proposal: weights of its density along the ray (what lies behind a
            # wall gets none), K intervals by inverse CDF, so samples gather where the rays end
            dens = (self.outer.density_at(x) * outside).reshape(R, -1)
            w, _ = render_weights(dens, cand[:, 1:] - cand[:, :-1])
            edges = pdf_edges(cand, w, p.occ_outer_max_samples, jitter=train, generator=gen)
            t0o, t1o = edges[:, :-1], edges[:, 1:]
            vo = (dens > 0).any(dim=-1, keepdim=True).expand_as(t0o).clone()
        else:
            occ = self.outer.query(x) & outside
            t0o, t1o, vo = compact_occupied(cand, occ.reshape(R, -1), p.occ_outer_max_samples, spread=True)
        if hit is not None:  # spread intervals are stretched: keep them off the box's chord
            h, a, b = hit[:, None], t_in[:, None], t_out[:, None]
            vo = vo & ~(h & (t0o >= a) & (t1o <= b))  # wholly inside the chord: the box samples cover it
            t1o = torch.where(h & (t0o < a), torch.minimum(t1o, a), t1o)
            t0o = torch.where(h & (t0o < b) & (t1o > b), torch.maximum(t0o, b), t0o)
        t0o, t1o = torch.where(vo, t0o, t1o), t1o  # unused slots: zero length
        t0, t1, valid = torch.cat([t0, t0o], -1), torch.cat([t1, t1o], -1), torch.cat([valid, vo], -1)
        order = torch.argsort(torch.where(valid, t0, torch.full_like(t0, float("inf"))), dim=-1)
        return t0.gather(-1, order), t1.gather(-1, order), valid.gather(-1, order)

    @torch.no_grad()
    def _early_termination(self, o: Tensor, d: Tensor, t0: Tensor, t1: Tensor, valid: Tensor,
                           min_transmittance: float) -> Tensor:
        """Drop samples behind the point where a ray's transmittance falls below ``min_transmittance``.

        A density-only pass (no gradient) over the candidate samples (R, K); the samples it drops
        would get weights < ``min_transmittance`` and cost a full forward and backward pass each.
        The pass walks the samples front to back in chunks of :data:`ERT_CHUNK` columns and
        evaluates a chunk only on the rays still transparent before it: a ray that has met an opaque
        surface drops everything behind it, so the field is never asked for those densities (the
        same mask as one pass over every sample, up to the rounding of the running sum; on the
        printed block 2 minutes in, a third of the one pass's samples lay behind the termination
        point). Valid samples come first in each row (:func:`compact_occupied`), so most rays end
        within the first chunk.
        """
        R, K = valid.shape
        keep = torch.zeros_like(valid)
        if K == 0:
            return keep
        max_depth = -math.log(min_transmittance)
        depth = torch.zeros(R, device=o.device)  # optical depth in front of the current chunk
        o, d = o.detach(), d.detach()
        rows = torch.nonzero(valid[:, 0], as_tuple=True)[0]
        for c0 in range(0, K, ERT_CHUNK):
            if rows.numel() == 0:
                break
            c1 = min(c0 + ERT_CHUNK, K)
            v = valid[rows, c0:c1]  # (r, c)
            a, b = t0[rows, c0:c1], t1[rows, c0:c1]
            x = o[rows, None, :] + d[rows, None, :] * (0.5 * (a + b))[..., None]
            dens = torch.zeros(v.shape, device=o.device)
            dens[v] = self.field.density(x[v]).float()
            sd = dens * (b - a)
            before = depth[rows, None] + torch.cumsum(sd, dim=-1) - sd
            keep[rows, c0:c1] = v & (before < max_depth)
            depth[rows] += sd.sum(dim=-1)
            # go on with the rays still transparent that have samples behind this chunk
            if c1 < K:
                rows = rows[(depth[rows] < max_depth) & valid[rows, c1]]
        return keep

    def _background(self, o: Tensor, d: Tensor, rgb: Tensor, weights: Tensor) -> Tensor:
        kind = self.params.background
        if kind == "mlp":
            assert self.background is not None
            return self.background(d)
        if kind == "shells":
            assert self.background is not None
            return self.background(o, d)
        if kind == "white":
            return torch.ones(3, device=d.device)
        if kind == "black":
            return torch.zeros(3, device=d.device)
        return rgb[:, -1, :].float()  # last_sample

    def losses(self, out: RenderOutput, target: Tensor, with_interlevel: bool) -> dict[str, Tensor]:
        """Loss terms: ``rgb`` (MSE), ``interlevel`` (proposal), ``distortion``."""
        p = self.params
        terms = {"rgb": L.rgb_loss(out.rgb, target)}
        if with_interlevel and out.prop_weights and out.edges is not None and p.interlevel_weight > 0:
            terms["interlevel"] = p.interlevel_weight * L.interlevel_loss(out.edges, out.weights, out.prop_edges, out.prop_weights)
        if p.distortion_weight > 0:
            t0, t1 = out.t0, out.t1
            if self.outer is not None:  # outer intervals reach hundreds of units: measure in bounded distance
                s = p.camera_distance + 1.0
                t0, t1 = (torch.where(t < s, t, 2.0 * s - s * s / t.clamp_min(1e-9)) for t in (t0, t1))
            terms["distortion"] = p.distortion_weight * L.distortion_loss(t0, t1, out.weights)
        return terms

    @torch.no_grad()
    def update_occupancy(self, generator: torch.Generator | None = None) -> float | None:
        """Refresh the occupancy grid (occupancy sampler only); returns the occupied fraction."""
        if self.occupancy is None:
            return None
        p = self.params
        if self.outer is not None:
            self.outer.update(self.field.density, self.outer.from_unit, p.occ_update_fraction, generator,
                              occupied_too=p.occ_update_occupied)
        return self.occupancy.update(self.field.density, self.occupancy.from_unit, p.occ_update_fraction, generator,
                                     occupied_too=p.occ_update_occupied)


ERT_CHUNK = 48
"""Samples per ray evaluated at a time by :meth:`NerfModel._early_termination`. Printed block, cpu
preset, 2 minutes in (up to 96 samples per ray, ~20 of them in front of the termination point),
median step time over 24 alternating rounds of 5 steps in one process: one pass 141.7 ms, chunks of
48 136.1 ms, chunks of 16 139.3 ms (each chunk is a separate field call with its own fixed costs)."""


class RayGenerator(nn.Module):
    """Rays of pixels of a fixed image set, through (optionally refined) normalised poses.

    poses (N, 3, 4) OpenCV camera-to-normalised-world; dirmaps (M, H, W, 3) camera-frame
    directions (z = 1), ``dirmap_index`` (N,) which map each image uses.
    """

    def __init__(self, poses: Tensor, dirmaps: Tensor, dirmap_index: Tensor) -> None:
        super().__init__()
        self.register_buffer("poses", poses.float())
        self.register_buffer("dirmaps", dirmaps.float())
        self.register_buffer("dirmap_index", dirmap_index.long())

    def rays(self, img: Tensor, v: Tensor, u: Tensor, camera_opt: CameraOptimizer | None) -> tuple[Tensor, Tensor]:
        """Origins and unit directions (R, 3) of pixels (v, u) (R,) of images img (R,)."""
        T = self.poses[img]
        if camera_opt is not None:
            T = camera_opt.apply(T, img)
        dc = self.dirmaps[self.dirmap_index[img], v, u]  # (R, 3)
        dw = (T[:, :, :3] @ dc[:, :, None]).squeeze(-1)
        return T[:, :, 3], dw / dw.norm(dim=-1, keepdim=True)
