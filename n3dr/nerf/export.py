"""Outputs of a trained model: renders, held-out metrics, orbit video, point cloud, Poisson mesh.

Rendering is chunked (``params.eval_chunk`` rays at a time) and runs under ``no_grad``;
held-out poses are refined with the field frozen before any metric is computed. The slow loops
(video frames, point-cloud views, Poisson) take an optional ``progress`` callable that gets a
start line, a line every :data:`n3dr.nerf.progress.EVERY_S` seconds and a done line.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from n3dr.geometry import CameraIntrinsics, look_at_T_world_cam
from n3dr.nerf.camera_opt import CameraOptimizer
from n3dr.nerf.model import NerfModel, RayGenerator
from n3dr.nerf.progress import PhaseProgress, ProgressFn
from n3dr.session import atomic_write_bytes, atomic_write_image


@torch.no_grad()
def render_image(model: NerfModel, rays: RayGenerator, i: int, hw: tuple[int, int], *,
                 camera_opt: CameraOptimizer | None = None, appearance_idx: int | None = None,
                 chunk: int | None = None) -> dict[str, np.ndarray]:
    """Render image i of a ray generator → rgb (H, W, 3) float, depth (H, W) normalised units, accumulation (H, W)."""
    H, W = hw
    dev = rays.poses.device
    chunk = chunk or model.params.eval_chunk
    vv, uu = torch.meshgrid(torch.arange(H, device=dev), torch.arange(W, device=dev), indexing="ij")
    vv, uu = vv.reshape(-1), uu.reshape(-1)
    out_rgb, out_d, out_a = [], [], []
    for s in range(0, vv.shape[0], chunk):
        v, u = vv[s:s + chunk], uu[s:s + chunk]
        img = torch.full_like(v, i)
        o, d = rays.rays(img, v, u, camera_opt)
        app = None if appearance_idx is None else torch.full_like(v, appearance_idx)
        r = model.render_rays(o, d, app, train=False)
        out_rgb.append(r.rgb.float().clamp(0, 1))
        out_d.append(r.depth.float())
        out_a.append(r.accumulation.float())
    return {
        "rgb": torch.cat(out_rgb).reshape(H, W, 3).cpu().numpy(),
        "depth": torch.cat(out_d).reshape(H, W).cpu().numpy(),
        "accumulation": torch.cat(out_a).reshape(H, W).cpu().numpy(),
    }


def refine_poses(model: NerfModel, images: torch.Tensor, rays: RayGenerator, mode: str, iters: int,
                 lr: float, rays_per_batch: int, generator: torch.Generator,
                 on_iter: Callable[[int], None] | None = None) -> CameraOptimizer:
    """Fit per-image pose corrections of (held-out) images with the field frozen; returns them.

    ``on_iter(k)`` is called after iteration k (1-based), e.g. a :meth:`PhaseProgress.step`.
    """
    n, H, W = images.shape[:3]
    cam = CameraOptimizer(n, mode if mode != "off" else "SO3xR3").to(images.device)  # type: ignore[arg-type]
    opt = torch.optim.Adam([cam.pose_adjustment], lr=lr, eps=1e-15)
    req = [p.requires_grad for p in model.parameters()]
    for p in model.parameters():
        p.requires_grad_(False)
    try:
        for k in range(iters):
            img = torch.randint(0, n, (rays_per_batch,), generator=generator).to(images.device)
            v = torch.randint(0, H, (rays_per_batch,), generator=generator).to(images.device)
            u = torch.randint(0, W, (rays_per_batch,), generator=generator).to(images.device)
            o, d = rays.rays(img, v, u, cam)
            out = model.render_rays(o, d, None, train=False)
            loss = torch.mean((out.rgb - images[img, v, u].float() / 255.0) ** 2)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            if on_iter is not None:
                on_iter(k + 1)
    finally:
        for p, r in zip(model.parameters(), req, strict=True):
            p.requires_grad_(r)
    return cam


def colorize_depth(depth: np.ndarray, acc: np.ndarray) -> np.ndarray:
    """Turbo-coloured depth (H, W, 3) uint8 BGR for viewing; near = warm, unseen = black."""
    import cv2

    valid = acc > 0.5
    d = depth.copy()
    if valid.any():
        lo, hi = np.percentile(d[valid], [1, 99])
        d = (d - lo) / max(hi - lo, 1e-9)
    img = cv2.applyColorMap((255 * (1 - d.clip(0, 1))).astype(np.uint8), cv2.COLORMAP_TURBO)
    img[~valid] = 0
    return img


def save_render(out_dir: Path, stem: str, r: dict[str, np.ndarray], scale: float, all_outputs: bool) -> None:
    """Write ``stem.png`` (RGB) and, with ``all_outputs``, depth (16-bit mm + colour) and accumulation."""
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_image(out_dir / f"{stem}.png", np.ascontiguousarray((r["rgb"][..., ::-1] * 255 + 0.5).astype(np.uint8)))
    if all_outputs:
        depth_mm = np.clip(r["depth"] / scale * 1000.0, 0, 65535).astype(np.uint16)
        atomic_write_image(out_dir / f"{stem}_depth_mm.png", depth_mm)
        atomic_write_image(out_dir / f"{stem}_depth.png", colorize_depth(r["depth"], r["accumulation"]))
        atomic_write_image(out_dir / f"{stem}_accumulation.png", (r["accumulation"].clip(0, 1) * 255 + 0.5).astype(np.uint8))


def orbit_poses_norm(T_train_norm: np.ndarray, n_frames: int, distance: float) -> np.ndarray:
    """Orbit (n_frames, 4, 4) OpenCV poses around the origin at the training cameras' mean elevation."""
    up = -T_train_norm[:, :3, 1].mean(0)
    up /= max(np.linalg.norm(up), 1e-9)
    pos = T_train_norm[:, :3, 3]
    elev = float(np.mean(pos @ up) / max(np.mean(np.linalg.norm(pos, axis=-1)), 1e-9))
    a = np.cross(up, [1.0, 0.0, 0.0])
    if np.linalg.norm(a) < 1e-3:
        a = np.cross(up, [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(up, a)
    h = np.sqrt(max(1.0 - elev**2, 0.0))
    out = []
    for k in range(n_frames):
        phi = 2 * np.pi * k / n_frames
        eye = distance * (h * (np.cos(phi) * a + np.sin(phi) * b) + elev * up)
        out.append(look_at_T_world_cam(eye, np.zeros(3), up))
    return np.stack(out)


def write_orbit_video(model: NerfModel, T_train_norm: np.ndarray, cam: CameraIntrinsics, path: Path,
                      n_frames: int, distance: float, fps: int = 15, progress: ProgressFn | None = None) -> Path:
    """Render an orbit around the object and write it with cv2.VideoWriter (mp4v); ``progress``: lines ``video: …``."""
    import cv2

    from n3dr.nerf.trainer import make_ray_generator

    pin = CameraIntrinsics(cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy)
    poses = orbit_poses_norm(T_train_norm, n_frames, distance)
    rays = make_ray_generator(poses, [pin] * n_frames, model.field.encoding.table.device)
    path.parent.mkdir(parents=True, exist_ok=True)
    ph = PhaseProgress(progress, "video", n_frames, "frames").start(f"{cam.width}x{cam.height} px → {path.name}")
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (cam.width, cam.height))
    try:
        for k in range(n_frames):
            r = render_image(model, rays, k, (cam.height, cam.width))
            vw.write((r["rgb"][..., ::-1] * 255 + 0.5).astype(np.uint8))
            ph.step(k + 1)
    finally:
        vw.release()
    ph.done()
    return path


def multiview_consistency(points: np.ndarray, source_view: np.ndarray, poses: np.ndarray, cams: list[CameraIntrinsics],
                          depths: np.ndarray, accs: np.ndarray, tol: float, min_accumulation: float = 0.5,
                          tol_px: float = 1.5) -> tuple[np.ndarray, np.ndarray]:
    """For points (P, 3) seen in ``source_view`` (P,), count the other views that confirm / contradict them.

    ``poses`` (V, 3, 4) OpenCV camera-to-world, ``cams`` the views' pinhole intrinsics, ``depths`` and
    ``accs`` (V, H, W) their rendered ray distances and accumulations. A point inside view j's image,
    in front of its camera, is *confirmed* by j when j's rendered surface lies within ``tol`` of it
    along j's ray (``tol`` plus ``tol_px`` pixels' footprint at the point's distance: a surface
    seen at a slant moves that much between neighbouring pixels), *contradicted* when j sees past it (an empty pixel, or a surface more than ``tol``
    behind it: j's ray crosses the point's place without stopping); a surface in front of it (the
    point is occluded in j) says nothing. Returns (confirmed, contradicted) counts (P,) int.
    """
    P = len(points)
    conf = np.zeros(P, np.int32)
    contra = np.zeros(P, np.int32)
    V, H, W = depths.shape
    for j in range(V):
        R, c = poses[j, :3, :3], poses[j, :3, 3]
        q = (points - c) @ R  # camera frame
        z = q[:, 2]
        K = cams[j]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = np.floor(K.fx * q[:, 0] / z + K.cx)
            v = np.floor(K.fy * q[:, 1] / z + K.cy)
        inside = (z > 1e-6) & (u >= 0) & (u < W) & (v >= 0) & (v < H) & (source_view != j)
        ii = np.nonzero(inside)[0]
        uu, vv = u[ii].astype(int), v[ii].astype(int)
        dist = np.linalg.norm(points[ii] - c, axis=-1)
        dj, aj = depths[j, vv, uu], accs[j, vv, uu]
        empty = aj <= min_accumulation
        t = tol + tol_px * dist / min(K.fx, K.fy)
        conf[ii] += (~empty & (np.abs(dj - dist) <= t)).astype(np.int32)
        contra[ii] += (empty | (dj > dist + t)).astype(np.int32)
    return conf, contra


def depth_point_cloud(model: NerfModel, rays: RayGenerator, hw: tuple[int, int], views: list[int],
                      camera_opt: CameraOptimizer | None, min_accumulation: float = 0.5,
                      max_points: int = 1_000_000, seed: int = 0, *, cams: list[CameraIntrinsics] | None = None,
                      depth_tol: float = 0.03, box: tuple[np.ndarray, np.ndarray] | None = None,
                      stats: dict | None = None, progress: ProgressFn | None = None,
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points (P, 3), colours (P, 3) and camera centres (P, 3) from rendered median depth, normalised frame.

    Keeps pixels with accumulation > ``min_accumulation`` whose point lies in the inner box (and in
    ``box`` = (lo, hi), the dataset's object box, when given). With ``cams`` (the views' intrinsics)
    a point must also be confirmed by at least one other view and by at least as many as see
    through it (:func:`multiview_consistency`, tolerance ``depth_tol`` normalised units): fog that a
    few training views overfit and surfaces behind it are what that removes. ``stats`` gets counts.
    ``progress``: lines ``point cloud: …`` (views rendered, then the multi-view check).
    """
    pts, cols, eyes, src = [], [], [], []
    depths, accs, poses = [], [], []
    H, W = hw
    filt = "object box" if box is not None else ""
    if cams is not None and len(views) > 1:
        filt += (" + " if filt else "") + "multi-view check"
    ph = PhaseProgress(progress, "point cloud", len(views), "views").start(f"{W}x{H} px" + (f", {filt}" if filt else ""))
    for k, i in enumerate(views):
        r = render_image(model, rays, i, hw, camera_opt=camera_opt, appearance_idx=i)
        with torch.no_grad():
            vv, uu = torch.meshgrid(torch.arange(H), torch.arange(W), indexing="ij")
            dev = rays.poses.device
            img = torch.full((H * W,), i, device=dev)
            o, d = rays.rays(img, vv.reshape(-1).to(dev), uu.reshape(-1).to(dev), camera_opt)
            T = rays.poses[i] if camera_opt is None else camera_opt.apply(rays.poses[i:i + 1], img[:1])[0]
        o, d = o.cpu().numpy(), d.cpu().numpy()
        p = o + d * r["depth"].reshape(-1, 1)
        keep = (r["accumulation"].reshape(-1) > min_accumulation) & (np.abs(p).max(-1) < 1.0)
        if box is not None:
            keep &= np.all((p >= box[0]) & (p <= box[1]), axis=-1)
        pts.append(p[keep])
        cols.append(r["rgb"].reshape(-1, 3)[keep])
        eyes.append(o[keep])
        src.append(np.full(int(keep.sum()), k))
        depths.append(r["depth"])
        accs.append(r["accumulation"])
        poses.append(T.detach().cpu().numpy())
        ph.step(k + 1)
    P, C, E, S = np.concatenate(pts), np.concatenate(cols), np.concatenate(eyes), np.concatenate(src)
    if stats is not None:
        stats["points_opaque"] = int(len(P))
    if cams is not None and len(views) > 1:
        ph.say(f"multi-view check of {len(P)} points against {len(views)} views")
        conf, contra = multiview_consistency(P, S, np.stack(poses), [cams[i] for i in views], np.stack(depths),
                                             np.stack(accs), depth_tol, min_accumulation)
        ok = (conf >= 1) & (conf >= contra)
        P, C, E = P[ok], C[ok], E[ok]
        if stats is not None:
            stats["points_consistent"] = int(ok.sum())
    if len(P) > max_points:
        sel = np.random.default_rng(seed).choice(len(P), max_points, replace=False)
        P, C, E = P[sel], C[sel], E[sel]
    ph.done(f"{len(P)} points")
    return P, C, E


def write_point_cloud_and_mesh(points_w: np.ndarray, colours: np.ndarray, eyes_w: np.ndarray, out_dir: Path,
                               mesh: bool = True, poisson_depth: int = 8, progress: ProgressFn | None = None) -> dict:
    """Statistical outlier removal, normals facing the cameras, ``point_cloud.ply`` and Poisson ``mesh.ply``.

    ``progress``: a start line ``mesh: N points, …`` and a done line (Poisson is one call: no lines between).
    """
    import open3d as o3d

    info: dict = {"points_raw": int(len(points_w))}
    ph = PhaseProgress(progress, "mesh", len(points_w), "points")
    if len(points_w) < 50:
        info["skipped"] = "fewer than 50 opaque points"
        ph.say(f"skipped: {info['skipped']} ({len(points_w)})")
        return info
    ph.start("outlier removal, normals" + (f", Poisson depth {poisson_depth}" if mesh else "") + " → point_cloud.ply"
             + (", mesh.ply" if mesh else ""))
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points_w.astype(np.float64)))
    pcd.colors = o3d.utility.Vector3dVector(colours.astype(np.float64).clip(0, 1))
    pcd, kept = pcd.remove_statistical_outlier(nb_neighbors=20, std_ratio=2.0)
    eyes = eyes_w[np.asarray(kept)]
    pts = np.asarray(pcd.points)
    extent = float(np.linalg.norm(pts.max(0) - pts.min(0))) if len(pts) else 1.0
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.02 * extent, max_nn=30))
    n = np.asarray(pcd.normals)
    flip = np.einsum("ij,ij->i", n, eyes - pts) < 0
    n[flip] *= -1
    pcd.normals = o3d.utility.Vector3dVector(n)
    out_dir.mkdir(parents=True, exist_ok=True)
    o3d.io.write_point_cloud(str(out_dir / "point_cloud.ply"), pcd)
    info["points"] = int(len(pts))
    if mesh and len(pts) >= 100:
        m, dens = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(pcd, depth=poisson_depth)
        dens = np.asarray(dens)
        m.remove_vertices_by_mask(dens < np.quantile(dens, 0.1))
        o3d.io.write_triangle_mesh(str(out_dir / "mesh.ply"), m)
        info["mesh_vertices"] = int(len(m.vertices))
        info["mesh_triangles"] = int(len(m.triangles))
    ph.done(f"{info['points']} points" + (f", {info['mesh_vertices']} mesh vertices" if "mesh_vertices" in info else ""))
    return info


def write_json(path: Path, obj: dict) -> None:
    """``obj`` as indented JSON at ``path``, written atomically (numpy scalars as floats)."""
    atomic_write_bytes(path, json.dumps(obj, indent=2, default=float).encode())
