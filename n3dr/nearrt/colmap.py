"""pycolmap helpers shared by the near-RT pipeline and the offline (non-RT) SfM.

Camera conversion from :class:`~n3dr.nearrt.jobs.CameraSpec`, COLMAP poses as ``T_world_cam``
(OpenCV camera → world), the incremental-mapping options for our settings, the outputs of a
merge (``model/``, ``points.ply``, ``cameras.json``) and a from-scratch incremental solve.
The modules of :mod:`n3dr.nearrt` that touch pycolmap are this one, :mod:`~n3dr.nearrt.features`
(worker jobs), :mod:`~n3dr.nearrt.refine` (the refiner's BA), :mod:`~n3dr.nearrt.align`
(Sim3 to the UAV positions) and :mod:`~n3dr.nearrt.live` (the owner's live model).
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pycolmap

from n3dr.nearrt.config import SfmConfig
from n3dr.nearrt.jobs import CameraSpec

with contextlib.suppress(Exception):  # keep COLMAP's glog chatter out of the terminal
    pycolmap.logging.minloglevel = 2  # type: ignore[attr-defined]

_GLOG_INFO = re.compile(rb"I\d{8} \d{2}:\d{2}:\d{2}\.\d+ +\d+ [\w.]+:\d+\] ")
"""A glog INFO line's prefix (``I20261217 13:31:39.567464 140162218863488 bundle_adjustment.cc:46] ``)."""


@contextlib.contextmanager
def quiet_colmap_info() -> Iterator[None]:
    """Drop COLMAP's INFO lines written to the process's stderr inside the block, keep the rest.

    ``pycolmap.bundle_adjustment`` (pycolmap 4.2) prints its heading and timer as glog INFO lines
    whatever ``pycolmap.logging.minloglevel`` or ``GLOG_minloglevel`` say; they would land in the
    middle of ``n3dr reconstruct``'s log and on the mission dashboard. File descriptor 2 goes to a
    temporary file for the block; afterwards every line that is not an INFO line (warnings,
    errors, anything written to the descriptor) is written back in order. Nothing is lost when the
    block raises. Without a file descriptor 2 the block runs as is.
    """
    fd = 2  # glog writes to the descriptor, whatever sys.stderr is
    try:
        os.fstat(fd)
    except OSError:  # no stderr at all
        yield
        return
    with contextlib.suppress(Exception):
        sys.stderr.flush()
    saved = os.dup(fd)
    with tempfile.TemporaryFile() as tmp:
        os.dup2(tmp.fileno(), fd)
        try:
            yield
        finally:
            with contextlib.suppress(Exception):
                sys.stderr.flush()
            os.dup2(saved, fd)
            os.close(saved)
            tmp.seek(0)
            kept = b"".join(line for line in tmp.read().splitlines(keepends=True) if not _GLOG_INFO.match(line))
            if kept:
                os.write(fd, kept)


def camera_from_spec(spec: CameraSpec, camera_id: int = 0) -> Any:
    """A ``pycolmap.Camera`` for the intrinsics of ``spec`` (prior focal length when known)."""
    cam = pycolmap.Camera.create_from_model_name(camera_id, spec.model, 1.0, spec.width, spec.height)
    cam.params = np.asarray(spec.params, dtype=np.float64)
    cam.has_prior_focal_length = spec.known
    return cam


def pipeline_options(cfg: SfmConfig, *, refine_intrinsics: bool, use_priors: bool) -> Any:
    """``IncrementalPipelineOptions`` for our settings (single-threaded, ~320 px images)."""
    o = pycolmap.IncrementalPipelineOptions()
    o.num_threads = 1
    o.extract_colors = True
    o.multiple_models = False
    o.min_num_matches = int(cfg.verify_min_inliers)
    o.ba_refine_focal_length = refine_intrinsics
    o.ba_refine_extra_params = refine_intrinsics
    o.ba_refine_principal_point = False
    o.use_prior_position = bool(use_priors)
    o.use_robust_loss_on_prior_position = True
    o.ba_local_max_refinements = int(cfg.local_ba_max_refinements)
    o.mapper.num_threads = 1
    o.mapper.init_min_num_inliers = int(cfg.init_min_num_inliers)
    o.mapper.init_min_tri_angle = float(cfg.init_min_tri_angle_deg)
    o.mapper.abs_pose_min_num_inliers = int(cfg.abs_pose_min_num_inliers)
    o.mapper.abs_pose_refine_focal_length = refine_intrinsics
    o.mapper.abs_pose_refine_extra_params = refine_intrinsics
    return o


def ransac_options(max_error: float) -> Any:
    r = pycolmap.RANSACOptions()
    r.max_error = float(max_error)
    return r



def T_world_cam_of(image: Any) -> np.ndarray:
    """The 4x4 camera → world pose (OpenCV camera) of a registered ``pycolmap.Image``."""
    cfw = image.cam_from_world()
    R = np.asarray(cfw.rotation.matrix())
    t = np.asarray(cfw.translation)
    T = np.eye(4)
    T[:3, :3] = R.T
    T[:3, 3] = -R.T @ t
    return T



def write_model_outputs(
    rec: Any,
    out_dir: Path,
    *,
    uav_of: dict[str, int],
    prior_of: dict[str, np.ndarray],
    frame: str,
    extra: dict[str, Any] | None = None,
    cloud: tuple[np.ndarray, np.ndarray] | None = None,
) -> None:
    """Write ``out_dir/model/`` (COLMAP binary), ``points.ply`` and ``cameras.json``.

    ``points.ply`` holds every point of ``rec``, or ``cloud`` = (xyz (N, 3), rgb (N, 3) uint8)
    when given (the object's points, :mod:`~n3dr.nearrt.objectcloud`).

    ``cameras.json`` lists every registered image with ``T_world_cam`` (4x4, OpenCV
    camera → world), its centre, UAV, prior and the number of 3D points it sees.
    """
    out_dir = Path(out_dir)
    model_dir = out_dir / "model"
    tmp = out_dir / ".model.tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True, exist_ok=True)
    rec.write(str(tmp))
    shutil.rmtree(model_dir, ignore_errors=True)
    os.replace(tmp, model_dir)
    if cloud is not None:
        from n3dr.nearrt.objectcloud import write_ply

        write_ply(out_dir / "points.ply", cloud[0], cloud[1])
    else:
        ply_tmp = out_dir / ".points.tmp.ply"
        rec.export_PLY(str(ply_tmp))
        os.replace(ply_tmp, out_dir / "points.ply")
    cams = []
    for iid in sorted(rec.reg_image_ids()):
        im = rec.image(iid)
        T = T_world_cam_of(im)
        c = rec.camera(im.camera_id)
        cams.append(
            {
                "name": im.name,
                "image_id": int(iid),
                "uav": int(uav_of.get(im.name, 0)),
                "T_world_cam": T.tolist(),
                "center_m": T[:3, 3].tolist(),
                "prior_m": prior_of[im.name].tolist() if im.name in prior_of else None,
                "num_points3D": int(im.num_points3D),
                "camera": {"model": c.model.name, "width": int(c.width), "height": int(c.height), "params": [float(p) for p in c.params]},
            }
        )
    doc = {"frame": frame, "convention": "OpenCV camera, T_world_cam maps camera to world", "cameras": cams, **(extra or {})}
    data = json.dumps(doc, indent=1).encode()
    j_tmp = out_dir / ".cameras.tmp.json"
    j_tmp.write_bytes(data)
    os.replace(j_tmp, out_dir / "cameras.json")


def read_model_summary(model_dir: str | os.PathLike[str]) -> dict[str, Any]:
    """Registered image names → camera centres (world), plus counts, of a COLMAP model folder."""
    rec = pycolmap.Reconstruction(str(model_dir))
    centres = {rec.image(i).name: T_world_cam_of(rec.image(i))[:3, 3] for i in rec.reg_image_ids()}
    return {
        "num_reg": rec.num_reg_images(),
        "num_points": rec.num_points3D(),
        "mean_reproj_error_px": float(rec.compute_mean_reprojection_error()) if rec.num_points3D() else float("nan"),
        "centres": centres,
    }


def solve_from_scratch(
    db_path: str | os.PathLike[str],
    image_root: str | os.PathLike[str],
    out_dir: str | os.PathLike[str],
    cfg: SfmConfig,
    *,
    image_names: list[str] | None = None,
    refine_intrinsics: bool,
    use_priors: bool,
) -> tuple[Any | None, float]:
    """``pycolmap.incremental_mapping`` from scratch on the database (optionally on a subset).

    Returns ``(largest Reconstruction or None, elapsed_s)``; the model is metric and in the
    prior frame when ``use_priors`` (COLMAP aligns it to the priors itself).
    """
    t0 = time.perf_counter()
    opts = pipeline_options(cfg, refine_intrinsics=refine_intrinsics, use_priors=use_priors)
    opts.multiple_models = True
    if image_names:
        opts.image_names = list(image_names)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    recs = pycolmap.incremental_mapping(str(db_path), str(image_root), str(out), opts)
    best = max(recs.values(), key=lambda r: r.num_reg_images(), default=None)
    return best, time.perf_counter() - t0
