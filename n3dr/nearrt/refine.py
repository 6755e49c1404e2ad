"""The refiner's job: global bundle adjustment of a snapshot of the live model.

Runs in its own process so the owner (:mod:`~n3dr.nearrt.live`) never holds a merge behind a
global BA; the owner adopts the result by image and point id.
"""

from __future__ import annotations

import shutil
import time
from pathlib import Path

import numpy as np
import pycolmap

from n3dr.nearrt.colmap import T_world_cam_of, quiet_colmap_info
from n3dr.nearrt.jobs import RefineJob, RefineResult


def refine_snapshot(job: RefineJob) -> RefineResult:
    """Refiner job: bundle-adjust a snapshot of the live model (every pose and point).

    Plain BA, no retriangulation, so point ids are kept and the owner can copy the result
    back (:meth:`LiveModel.adopt`); intrinsics fixed (they are refined by the owner's own
    BAs, and the cameras are not copied back); afterwards the model is put back in
    the snapshot's frame (similarity fit of the camera centres) because plain BA has a
    free gauge. Writes ``job.out_dir`` (COLMAP binary).
    """
    t0 = time.perf_counter()
    rec = pycolmap.Reconstruction(job.in_dir)
    err0 = float(rec.compute_mean_reprojection_error()) if rec.num_points3D() else float("nan")
    ids = sorted(rec.reg_image_ids())
    before = np.array([T_world_cam_of(rec.image(i))[:3, 3] for i in ids])
    o = pycolmap.BundleAdjustmentOptions()
    o.refine_focal_length = False
    o.refine_extra_params = False
    o.refine_principal_point = False
    o.print_summary = False
    o.ceres.solver_options.num_threads = 1
    o.ceres.solver_options.max_num_iterations = int(job.max_iterations)
    o.ceres.solver_options.max_solver_time_in_seconds = float(job.max_time_s)
    with quiet_colmap_info():  # its heading and timer lines ignore minloglevel
        pycolmap.bundle_adjustment(rec, o)
    after = np.array([T_world_cam_of(rec.image(i))[:3, 3] for i in ids])
    if len(ids) >= 3:
        sim = pycolmap.estimate_sim3d(after, before)
        if sim is not None:
            rec.transform(sim)
    err1 = float(rec.compute_mean_reprojection_error()) if rec.num_points3D() else float("nan")
    out = Path(job.out_dir)
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    rec.write(str(out))
    return RefineResult(job.out_dir, len(ids), err0, err1, time.perf_counter() - t0)
