"""Fields: the nerfacto field, the proposal density fields and the background model.

Positions arrive in the normalised scene frame (object near the origin, see
:mod:`n3dr.nerf.data`), are L∞-contracted (:func:`contract_linf`) into the ball of radius 2,
mapped to [0, 1]^3 by ``(x + 2) / 4`` and hash-encoded.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from n3dr.nerf.encodings import HashEncoding, spherical_harmonics_deg4


def contract_linf(x: Tensor) -> Tensor:
    """Mip-NeRF 360 scene contraction with the L∞ norm, (..., 3) → (..., 3) in [-2, 2].

    ``x`` is kept when ``‖x‖∞ ≤ 1``, else mapped to ``(2 - 1/‖x‖∞) · x/‖x‖∞``.
    """
    n = x.abs().amax(dim=-1, keepdim=True)
    safe = n.clamp_min(1e-9)
    return torch.where(n <= 1.0, x, (2.0 - 1.0 / safe) * (x / safe))


def to_unit_cube(x: Tensor) -> Tensor:
    """Contract and map normalised scene points (..., 3) into [0, 1]^3."""
    return (contract_linf(x) + 2.0) / 4.0


class _TruncExp(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x):  # type: ignore[override]
        ctx.save_for_backward(x)
        return torch.exp(x)

    @staticmethod
    def backward(ctx, g):  # type: ignore[override]
        (x,) = ctx.saved_tensors
        return g * torch.exp(x.clamp(max=15.0))


def trunc_exp(x: Tensor) -> Tensor:
    """exp(x) whose gradient uses exp(min(x, 15)) so that large densities do not blow up."""
    return _TruncExp.apply(x)


def mlp(n_in: int, width: int, n_hidden_layers: int, n_out: int) -> nn.Sequential:
    """ReLU MLP with ``n_hidden_layers`` hidden layers of ``width`` and a linear output."""
    layers: list[nn.Module] = []
    d = n_in
    for _ in range(n_hidden_layers):
        layers += [nn.Linear(d, width), nn.ReLU(inplace=True)]
        d = width
    layers.append(nn.Linear(d, n_out))
    return nn.Sequential(*layers)


class DensityField(nn.Module):
    """Proposal density field: a small hash grid and MLP giving density only."""

    def __init__(self, n_levels: int = 5, log2_table_size: int = 17, base_res: int = 16,
                 max_res: int = 128, width: int = 16, n_hidden_layers: int = 1,
                 average_init_density: float = 1.0) -> None:
        super().__init__()
        self.encoding = HashEncoding(n_levels, 2, log2_table_size, base_res, max_res)
        self.mlp = mlp(self.encoding.n_output_dims, width, n_hidden_layers, 1)
        self.average_init_density = average_init_density

    def density(self, x: Tensor) -> Tensor:
        """Density (N,) of normalised scene points x (N, 3); zero outside the contracted cube."""
        u = to_unit_cube(x)
        raw = self.mlp(self.encoding(u)).squeeze(-1)
        return self.average_init_density * trunc_exp(raw - 1.0)


class NerfactoField(nn.Module):
    """Nerfacto field: hash grid → density MLP (density + geometry feature) → colour MLP.

    The colour MLP sees SH(direction) up to ``view_sh_degree`` (exclusive: 4 → 16 values, the
    nerfacto default; 1 → a constant, i.e. colour independent of the view), the geometry feature
    and a per-image appearance embedding (the mean embedding when no image index is given).
    """

    def __init__(self, n_images: int, n_levels: int = 16, log2_table_size: int = 19,
                 base_res: int = 16, max_res: int = 2048, geo_feat_dim: int = 15,
                 hidden_dim: int = 64, n_hidden_layers: int = 1, hidden_dim_color: int = 64,
                 n_hidden_layers_color: int = 2, appearance_dim: int = 32,
                 average_init_density: float = 0.01, view_sh_degree: int = 4) -> None:
        super().__init__()
        if not 1 <= view_sh_degree <= 4:
            raise ValueError(f"view_sh_degree must be 1..4, got {view_sh_degree}")
        self.n_sh = view_sh_degree * view_sh_degree
        self.encoding = HashEncoding(n_levels, 2, log2_table_size, base_res, max_res)
        self.geo_feat_dim = geo_feat_dim
        self.base_mlp = mlp(self.encoding.n_output_dims, hidden_dim, n_hidden_layers, 1 + geo_feat_dim)
        self.appearance_dim = appearance_dim
        self.appearance = nn.Embedding(max(n_images, 1), appearance_dim) if appearance_dim > 0 else None
        if self.appearance is not None:
            nn.init.normal_(self.appearance.weight, std=0.01)
        self.color_mlp = mlp(self.n_sh + geo_feat_dim + appearance_dim, hidden_dim_color, n_hidden_layers_color, 3)
        self.average_init_density = average_init_density

    def density_and_feature(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """Density (N,) and geometry feature (N, G) of normalised scene points x (N, 3)."""
        h = self.base_mlp(self.encoding(to_unit_cube(x)))
        return self.average_init_density * trunc_exp(h[:, 0] - 1.0), h[:, 1:]

    def density(self, x: Tensor) -> Tensor:
        """Density (N,) only."""
        return self.density_and_feature(x)[0]

    def appearance_of(self, image_idx: Tensor | None, n: int, device: torch.device) -> Tensor | None:
        """Appearance embeddings (n, A) for image indices (n,), or the mean embedding."""
        if self.appearance is None:
            return None
        if image_idx is None:
            return self.appearance.weight.mean(dim=0, keepdim=True).expand(n, -1)
        return self.appearance(image_idx)

    def forward(self, x: Tensor, d: Tensor, image_idx: Tensor | None) -> tuple[Tensor, Tensor]:
        """Density (N,) and colour (N, 3) of points x (N, 3) seen along unit directions d (N, 3)."""
        density, feat = self.density_and_feature(x)
        parts = [spherical_harmonics_deg4(d)[:, : self.n_sh], feat]
        app = self.appearance_of(image_idx, x.shape[0], x.device)
        if app is not None:
            parts.append(app)
        rgb = torch.sigmoid(self.color_mlp(torch.cat(parts, dim=-1)))
        return density, rgb


class BackgroundModel(nn.Module):
    """Environment colour as a function of the ray direction: SH(d) → small MLP → RGB (N, 3)."""

    def __init__(self, width: int = 32) -> None:
        super().__init__()
        self.mlp = mlp(16, width, 1, 3)

    def forward(self, d: Tensor) -> Tensor:
        return torch.sigmoid(self.mlp(spherical_harmonics_deg4(d)))


def sphere_exit_points(o: Tensor, d: Tensor, radius: float) -> Tensor:
    """Where rays leave the sphere ‖x‖ = radius about the origin: (R, 3) from origins o (R, 3), unit d (R, 3).

    The larger root of ‖o + t d‖ = radius; for an origin outside the sphere whose ray misses it the
    discriminant is clamped to zero, giving the ray's point of closest approach to the centre (off
    the sphere; the shells lie beyond the cameras, so this does not arise in training).
    """
    b = (o * d).sum(-1)
    c = (o * o).sum(-1) - radius * radius
    t = -b + torch.sqrt(torch.clamp(b * b - c, min=0.0))
    return o + d * t[:, None]


class ShellBackground(nn.Module):
    """Background with parallax: colour from where the ray crosses concentric spheres (R, 3) → RGB.

    A room's walls seen from an orbit move against each other between views; a function of the ray
    direction alone (:class:`BackgroundModel`) can only blur them, and box-only sampling then fills
    the object's box with fog to explain them. Here each ray's exit point through every shell of
    ``radii`` (normalised scene units, about the scene centre; the cameras are at
    ``camera_distance``) is hash-encoded (one small grid per shell, the point mapped from the
    sphere into [0, 1]³); the features of all shells and SH(d) go through one small MLP, which picks
    per direction the shell nearest the true depth — a multi-sphere image of the surroundings with
    one grid look-up per shell and ray instead of samples along it (NeRF++'s outer volume reduced
    to a few shells).
    """

    def __init__(self, radii: tuple[float, ...] = (4.0, 8.0, 16.0), n_levels: int = 8, log2_table_size: int = 15,
                 base_res: int = 16, max_res: int = 512, width: int = 64) -> None:
        super().__init__()
        if not radii or any(r <= 0 for r in radii):
            raise ValueError(f"background shells need positive radii, got {radii}")
        self.radii = tuple(float(r) for r in radii)
        self.encodings = nn.ModuleList(HashEncoding(n_levels, 2, log2_table_size, base_res, max_res) for _ in self.radii)
        n_in = sum(e.n_output_dims for e in self.encodings) + 16
        self.mlp = mlp(n_in, width, 1, 3)

    def forward(self, o: Tensor, d: Tensor) -> Tensor:
        feats = [spherical_harmonics_deg4(d)]
        for r, enc in zip(self.radii, self.encodings, strict=True):
            u = (sphere_exit_points(o, d, r) / r + 1.0) * 0.5  # on the sphere → inside [0, 1]^3
            feats.append(enc(u.clamp(0.0, 1.0)))
        return torch.sigmoid(self.mlp(torch.cat(feats, dim=-1)))
