"""Splat renders of point clouds from virtual cameras placed uniformly around the object.

The paper compares a reconstruction with its reference by rendering both from the same virtual
cameras and scoring the image pairs (PSNR, SSIM, LPIPS). Both clouds go through the same code:

* **Cameras** — ``n_views`` centres on a Fibonacci lattice of the sphere band between
  ``elevation_deg`` (uniform in area: uniform in sin(elevation) and golden-angle azimuths), at the
  distance where the reference's bounding sphere fills ``fill`` of the field of view, each looking
  at the reference's bounding-box centre (OpenCV convention, z up in the world).
* **Splats** — every point is a disc of world radius ``radius_m`` (by default each cloud's own
  median nearest-neighbour spacing, so a uniformly sampled surface renders without holes whatever
  its density; 1.5 × in ``n3dr evaluate``), ``f · radius / depth`` pixels in radius (1 to ``max_radius_px``: at least the pixel and its 4 neighbours), z-buffered: the
  nearest splat wins a pixel. Background black.
* **Shading** — the points' colours when both clouds have them (``"colors"``; both in Rec. 601
  grey, ``"grey"``, when one of them is monochrome), otherwise a
  head-light Lambert grey from normals estimated with open3d (``"normals"``: 0.15 + 0.85 |n · v|),
  which compares shape, not texture.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from n3dr.geometry import CameraIntrinsics, invert_T, look_at_T_world_cam

__all__ = ["RenderSettings", "median_spacing_m", "render_cloud", "shade_normals", "virtual_cameras"]


@dataclass(frozen=True)
class RenderSettings:
    n_views: int = 24
    size_px: int = 192
    hfov_deg: float = 45.0
    elevation_deg: tuple[float, float] = (-15.0, 75.0)
    fill: float = 0.85
    """Fraction of the field of view the reference's bounding sphere fills."""
    max_radius_px: int = 5


def virtual_cameras(center_m: np.ndarray, radius_m: float, settings: RenderSettings) -> tuple[CameraIntrinsics, list[np.ndarray]]:
    """Intrinsics and ``n_views`` OpenCV ``T_world_cam`` (4, 4) poses around a bounding sphere."""
    K = CameraIntrinsics.from_fov(settings.size_px, settings.size_px, np.radians(settings.hfov_deg))
    dist = radius_m / np.sin(0.5 * np.radians(settings.hfov_deg) * settings.fill)
    lo, hi = np.sin(np.radians(settings.elevation_deg[0])), np.sin(np.radians(settings.elevation_deg[1]))
    golden = np.pi * (3.0 - np.sqrt(5.0))
    poses = []
    for i in range(settings.n_views):
        z = lo + (hi - lo) * (i + 0.5) / settings.n_views
        r = np.sqrt(max(0.0, 1.0 - z * z))
        az = golden * i
        eye = np.asarray(center_m) + dist * np.array([r * np.cos(az), r * np.sin(az), z])
        poses.append(look_at_T_world_cam(eye, center_m))
    return K, poses


def median_spacing_m(points: np.ndarray, sample: int = 5000, seed: int = 0) -> float:
    """Median distance from a point to its nearest neighbour (on a seeded sample of the points)."""
    rng = np.random.default_rng(seed)
    q = points if len(points) <= sample else points[rng.choice(len(points), sample, replace=False)]
    d, _ = cKDTree(points).query(q, k=2)
    return float(np.median(d[:, 1]))


def estimate_normals(points: np.ndarray, k: int = 16) -> np.ndarray:
    """Unit normals (N, 3) from open3d's PCA over ``k`` neighbours (sign arbitrary)."""
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(points)))
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(knn=k))
    return np.asarray(pc.normals)


def shade_normals(points: np.ndarray, normals: np.ndarray, eye_m: np.ndarray) -> np.ndarray:
    """Head-light Lambert grey (N, 3) in [0, 1]: 0.15 + 0.85 |n · v|, v the direction to the eye."""
    v = eye_m[None, :] - points
    v /= np.linalg.norm(v, axis=1, keepdims=True) + 1e-12
    g = 0.15 + 0.85 * np.abs(np.sum(normals * v, axis=1))
    return np.repeat(g[:, None], 3, axis=1)


def render_cloud(points: np.ndarray, colors: np.ndarray, T_world_cam: np.ndarray, K: CameraIntrinsics,
                 radius_m: float, max_radius_px: int = 5) -> tuple[np.ndarray, np.ndarray]:
    """Splat ``points`` (N, 3) with ``colors`` (N, 3) into an image: ``(rgb (H, W, 3), depth (H, W))``.

    ``depth`` is +inf where nothing was drawn. Nearest splat per pixel wins (ties by point order).
    """
    H, W = K.height, K.width
    T_cam_world = invert_T(T_world_cam)
    pc = points @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
    front = pc[:, 2] > 1e-6
    pc, col = pc[front], colors[front]
    z = pc[:, 2]
    u = K.fx * pc[:, 0] / z + K.cx
    v = K.fy * pc[:, 1] / z + K.cy
    rad = np.clip(K.fx * radius_m / z, 1.0, max_radius_px)
    ui, vi = np.floor(u).astype(np.int64), np.floor(v).astype(np.int64)
    rmax = int(np.ceil(rad.max())) if len(rad) else 0
    idx_l, z_l, c_l = [], [], []
    for dy in range(-rmax, rmax + 1):
        for dx in range(-rmax, rmax + 1):
            r2 = dx * dx + dy * dy
            sel = rad * rad >= r2 if r2 > 0 else np.ones(len(rad), bool)
            x, y = ui[sel] + dx, vi[sel] + dy
            ok = (x >= 0) & (x < W) & (y >= 0) & (y < H)
            idx_l.append(y[ok] * W + x[ok])
            z_l.append(z[sel][ok])
            c_l.append(np.nonzero(sel)[0][ok])
    rgb = np.zeros((H * W, 3))
    depth = np.full(H * W, np.inf)
    if idx_l:
        idx = np.concatenate(idx_l)
        zz = np.concatenate(z_l)
        ci = np.concatenate(c_l)
        order = np.lexsort((zz, idx))  # by pixel, then depth
        idx, zz, ci = idx[order], zz[order], ci[order]
        first = np.ones(len(idx), bool)
        first[1:] = idx[1:] != idx[:-1]
        rgb[idx[first]] = col[ci[first]]
        depth[idx[first]] = zz[first]
    return rgb.reshape(H, W, 3), depth.reshape(H, W)
