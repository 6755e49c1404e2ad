"""The virtual camera: open3d ``RaycastingScene`` renderer (CPU) and AI-deck sensor effects.

Rendering is pure: ``Renderer.render(T_world_cam)`` casts one ray per pixel (OpenCV pinhole,
pixel centres at +0.5), looks up each hit's texel through barycentric UVs (or interpolates
vertex colours) and shades it with a fixed Lambert light plus ambient. The sensor model
(:func:`apply_sensor`) then adds exposure, motion blur along the image-plane motion, Gaussian
noise, and converts to the streamer's formats (grey, raw Bayer BG, JPEG).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from n3dr.geometry import CameraIntrinsics
from n3dr.sim.scenes import Scene

_LIGHT_DIR = np.array([0.3, -0.4, 0.87]) / np.linalg.norm([0.3, -0.4, 0.87])
_AMBIENT = 0.45


@dataclass
class RenderResult:
    """One rendered view.

    ``rgb`` (H, W, 3) float32 linear 0..255; ``depth_m`` (H, W) float32 distance along the
    optical axis (inf where nothing is hit); ``object_mask`` (H, W) bool, pixels on the object.
    """

    rgb: np.ndarray
    depth_m: np.ndarray
    object_mask: np.ndarray


class Renderer:
    """Ray-casting renderer of one scene for one camera model. Not thread-safe; one per thread."""

    def __init__(self, scene: Scene, intrinsics: CameraIntrinsics, *, nthreads: int = 1) -> None:
        import open3d as o3d

        self.scene = scene
        self.intrinsics = intrinsics
        self.nthreads = int(nthreads)
        self._rc = o3d.t.geometry.RaycastingScene(nthreads=self.nthreads)
        # Per part: texture, per-corner UVs, per-triangle Lambert shade, optional vertex colours.
        self._part_data: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None, bool]] = []
        for k, p in enumerate(scene.parts):
            m = o3d.t.geometry.TriangleMesh()
            m.vertex.positions = o3d.core.Tensor(p.vertices.astype(np.float32))
            m.triangle.indices = o3d.core.Tensor(p.triangles.astype(np.int32))
            gid = self._rc.add_triangles(m)
            if gid != k:
                raise RuntimeError("open3d geometry ids are not sequential")
            V = p.vertices[p.triangles]
            nrm = np.cross(V[:, 1] - V[:, 0], V[:, 2] - V[:, 0])
            nrm /= np.linalg.norm(nrm, axis=1, keepdims=True) + 1e-12
            shade = (_AMBIENT + (1 - _AMBIENT) * np.abs(nrm @ _LIGHT_DIR)).astype(np.float32)
            vc = (p.vertex_colors[p.triangles] * 255.0).astype(np.float32) if p.vertex_colors is not None else None
            self._part_data.append((p.texture, p.uvs.astype(np.float32), shade, vc, p.is_object))
        K = intrinsics
        u, v = np.meshgrid(np.arange(K.width) + 0.5, np.arange(K.height) + 0.5)
        d = np.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy, np.ones_like(u)], -1).reshape(-1, 3)
        self._dirs_cam = d.astype(np.float32)  # z = 1, so t_hit is depth along the axis
        self._rays = np.empty((d.shape[0], 6), np.float32)

    def render(self, T_world_cam: np.ndarray) -> RenderResult:
        """Render the view from ``T_world_cam`` (4, 4), OpenCV camera-to-world."""
        import open3d as o3d

        K = self.intrinsics
        R = np.asarray(T_world_cam[:3, :3], np.float32)
        rays = self._rays
        rays[:, :3] = np.asarray(T_world_cam[:3, 3], np.float32)
        np.matmul(self._dirs_cam, R.T, out=rays[:, 3:])
        ans = self._rc.cast_rays(o3d.core.Tensor.from_numpy(rays), nthreads=self.nthreads)
        depth = ans["t_hit"].numpy()
        gid = ans["geometry_ids"].numpy()
        pid = ans["primitive_ids"].numpy()
        bary = ans["primitive_uvs"].numpy()
        n = rays.shape[0]
        rgb = np.zeros((n, 3), np.float32)
        obj = np.zeros(n, bool)
        # one pass per scene part (a handful): gather its triangles' UVs, look up texels, shade
        for k, (tex, uvs, shade, vc, is_obj) in enumerate(self._part_data):
            sel = np.flatnonzero(gid == k)
            if sel.size == 0:
                continue
            prim = pid[sel]
            b1, b2 = bary[sel, 0:1], bary[sel, 1:2]
            if vc is not None:
                c = vc[prim]
                col = c[:, 0] + b1 * (c[:, 1] - c[:, 0]) + b2 * (c[:, 2] - c[:, 0])
            else:
                uvp = uvs[prim]
                uv = uvp[:, 0] + b1 * (uvp[:, 1] - uvp[:, 0]) + b2 * (uvp[:, 2] - uvp[:, 0])
                th, tw = tex.shape[:2]
                x = np.floor(uv[:, 0] * tw).astype(np.int32) % tw
                y = np.floor((1.0 - uv[:, 1]) * th).astype(np.int32) % th
                col = tex[y, x]
            rgb[sel] = col * shade[prim, None]
            if is_obj:
                obj[sel] = True
        H, W = K.height, K.width
        return RenderResult(rgb.reshape(H, W, 3), depth.reshape(H, W), obj.reshape(H, W))


# ----------------------------------------------------------------------------- sensor model


def to_grey(rgb: np.ndarray) -> np.ndarray:
    """(H, W, 3) RGB → (H, W) luminance (Rec. 601), same dtype family (float32)."""
    return rgb[..., 0] * 0.299 + rgb[..., 1] * 0.587 + rgb[..., 2] * 0.114


def motion_blur(img: np.ndarray, shift_px: np.ndarray) -> np.ndarray:
    """Box blur along the image-plane motion ``shift_px`` (2,) pixels during the exposure."""
    import cv2

    L = float(np.hypot(*shift_px))
    if L < 0.75:
        return img
    n = int(min(31, np.ceil(L))) | 1
    k = np.zeros((n, n), np.float32)
    c = n // 2
    dx, dy = shift_px / L
    for s in np.linspace(-L / 2, L / 2, 4 * n):
        x, y = int(round(c + s * dx)), int(round(c + s * dy))
        if 0 <= x < n and 0 <= y < n:
            k[y, x] = 1.0
    k /= k.sum()
    return cv2.filter2D(img, -1, k, borderType=cv2.BORDER_REPLICATE)


def image_motion_px(intrinsics: CameraIntrinsics, T_world_cam: np.ndarray, velocity_mps: np.ndarray,
                    yaw_rate_rps: float, depth_m: float, exposure_s: float) -> np.ndarray:
    """Approximate image-plane shift (2,) pixels of the scene at ``depth_m`` during ``exposure_s``
    for a camera translating at ``velocity_mps`` (3,) world and yawing at ``yaw_rate_rps``."""
    v_cam = np.asarray(T_world_cam[:3, :3]).T @ np.asarray(velocity_mps, float)
    du = -intrinsics.fx * v_cam[0] / max(depth_m, 0.1)
    dv = -intrinsics.fy * v_cam[1] / max(depth_m, 0.1)
    du += intrinsics.fx * yaw_rate_rps  # yaw left (positive) moves the scene right in the image
    return np.array([du, dv]) * exposure_s


def apply_sensor(rgb: np.ndarray, *, mode: str, rng: np.random.Generator | None, noise_std: float = 0.0,
                 exposure_gain: float = 1.0, blur_shift_px: np.ndarray | None = None) -> np.ndarray:
    """Rendered linear RGB (H, W, 3) float 0..255 → the camera's 8-bit image.

    ``mode`` "bw" → (H, W) uint8 grey; "rgb" → (H, W, 3) uint8 **RGB**. Noise is Gaussian with
    ``noise_std`` grey levels drawn from ``rng`` (required when ``noise_std > 0``).
    """
    img = rgb * float(exposure_gain)
    if mode == "bw":
        img = to_grey(img)
    elif mode != "rgb":
        raise ValueError(f"camera mode must be 'bw' or 'rgb', not {mode!r}")
    if blur_shift_px is not None:
        img = motion_blur(np.ascontiguousarray(img, np.float32), np.asarray(blur_shift_px, float))
    if noise_std > 0:
        if rng is None:
            raise ValueError("apply_sensor: noise needs an explicit rng")
        img = img + rng.normal(0.0, noise_std, img.shape).astype(np.float32)
    return np.clip(img + 0.5, 0, 255).astype(np.uint8)


def rgb_to_bayer_bg(rgb: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 RGB → (H, W) uint8 raw Bayer mosaic that ``cv2.COLOR_BayerBG2BGR`` decodes
    (the colour AI-deck's raw format, as the Bitcraze viewer decodes it)."""
    h, w = rgb.shape[:2]
    out = np.empty((h, w), np.uint8)
    # OpenCV's "BG" names the 2x2 tile starting at (1, 1): R at (0, 0), G at (0, 1)/(1, 0), B at (1, 1).
    out[0::2, 0::2] = rgb[0::2, 0::2, 0]
    out[0::2, 1::2] = rgb[0::2, 1::2, 1]
    out[1::2, 0::2] = rgb[1::2, 0::2, 1]
    out[1::2, 1::2] = rgb[1::2, 1::2, 2]
    return out
