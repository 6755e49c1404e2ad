"""Reading the planner's inputs: a PLY cloud (open3d) and, optionally, registered cameras (JSON).

Camera JSON accepted (the near-RT SfM writes one of these next to ``sfm/<iteration>/points.ply``):
a list, or an object with a ``cameras`` / ``images`` / ``frames`` list, whose entries carry the
camera centre as ``center_m`` / ``center`` / ``position_m``, or a camera-to-world
``T_world_cam`` (4x4), or COLMAP world-to-camera ``qvec`` (w, x, y, z) + ``tvec``.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

from n3dr.errors import InputError
from n3dr.planning.coverage import CoverageInput


def load_cloud(path: str | Path) -> tuple[np.ndarray, np.ndarray | None]:
    """Points (N, 3) and normals (N, 3) or None from a PLY/PCD/XYZ file (open3d)."""
    import open3d as o3d

    p = Path(path)
    if not p.is_file():
        raise InputError(f"point cloud {p} does not exist")
    if p.stat().st_size == 0:
        raise InputError(f"point cloud {p} is empty")
    with open(p, "rb") as f:
        head = f.read(512)
    if head.startswith(b"ply") and re.search(rb"element vertex 0\s", head):
        # a merge with no points yet: open3d would print "Read PLY failed" on the operator's screen
        return np.zeros((0, 3)), None
    try:
        pc = o3d.io.read_point_cloud(str(p))
    except Exception as e:  # open3d raises RuntimeError on unknown formats
        raise InputError(f"point cloud {p} cannot be read: {e}") from None
    pts = np.asarray(pc.points, dtype=float).copy()
    if len(pts) == 0:
        raise InputError(f"point cloud {p} has no readable points (expected a PLY with x, y, z)")
    normals = np.asarray(pc.normals, dtype=float).copy() if pc.has_normals() else None
    return pts, normals


def _center_of(entry: dict) -> np.ndarray | None:
    for key in ("center_m", "center", "position_m"):
        if key in entry:
            return np.asarray(entry[key], dtype=float).reshape(3)
    if "T_world_cam" in entry:
        return np.asarray(entry["T_world_cam"], dtype=float).reshape(4, 4)[:3, 3]
    if "qvec" in entry and "tvec" in entry:
        from n3dr.geometry import quat_xyzw_to_R

        w, x, y, z = (float(v) for v in entry["qvec"])
        R = quat_xyzw_to_R(np.array([x, y, z, w]))
        return -R.T @ np.asarray(entry["tvec"], dtype=float).reshape(3)
    return None


def load_cameras(path: str | Path) -> np.ndarray:
    """Camera centres (M, 3) from a registered-cameras JSON (formats in the module docstring)."""
    p = Path(path)
    try:
        data = json.loads(p.read_text())
    except FileNotFoundError:
        raise InputError(f"cameras file {p} does not exist") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise InputError(f"cameras file {p} is not valid JSON: {e}") from None
    if isinstance(data, dict):
        for key in ("cameras", "images", "frames"):
            if isinstance(data.get(key), list | dict):
                data = data[key]
                break
    if isinstance(data, dict):
        data = list(data.values())
    if not isinstance(data, list):
        raise InputError(f"cameras file {p}: expected a list of cameras")
    centres = []
    for i, entry in enumerate(data):
        try:
            c = _center_of(entry) if isinstance(entry, dict) else None
        except (ValueError, TypeError):
            c = None
        if c is None:
            raise InputError(f"cameras file {p}: entry {i} has no center_m, T_world_cam or qvec+tvec")
        centres.append(c)
    out = np.array(centres, dtype=float).reshape(-1, 3)
    return out[np.isfinite(out).all(axis=1)]


def load_coverage_input(cloud: str | Path, cameras: str | Path | None = None, iteration: int | None = None) -> CoverageInput:
    """A :class:`CoverageInput` from files."""
    pts, normals = load_cloud(cloud)
    cams = load_cameras(cameras) if cameras is not None else None
    return CoverageInput(points_m=pts, normals=normals, camera_centers_m=cams, iteration=iteration)


def save_cloud(path: str | Path, points_m: np.ndarray, normals: np.ndarray | None = None) -> None:
    """Write a PLY (open3d; binary) — used by tests and the benchmark."""
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points_m, dtype=float)))
    if normals is not None:
        pc.normals = o3d.utility.Vector3dVector(np.asarray(normals, dtype=float))
    if not o3d.io.write_point_cloud(str(path), pc):
        raise InputError(f"cannot write point cloud {path}")
