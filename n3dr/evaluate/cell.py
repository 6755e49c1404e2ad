"""One cell of an experiment grid: pick viewpoints from the pool, reconstruct, score.

A cell is (object, strategy, UAVs, regions R, image budget). It is independent of every other
cell (it reads only the shared, immutable capture pool) and returns one row per (phase, pose
source) it was asked for:

1. **Viewpoints** — ``static``: the first ``uavs`` UAVs' pool images evenly spaced along their
   orbit, ``budget`` in all. ``algorithm1`` / ``gain`` (dynamic): a static seed of
   ``seed_images`` images (or ``seed_fraction × budget``), then the real planner in a loop
   (:func:`n3dr.planning.policies.decide` on the cloud seen so far, with R regions): each UAV
   gets the unused pool images of the region it is sent to, nearest the chosen waypoint first,
   ``step_images`` per decision, until the budget is spent or the planner says "covered". The
   planning clouds are triangulated from the pool's verified matches with the UAV (positioning)
   poses — the same prior poses near-RT SfM starts from — so no SfM runs inside the loop.
2. **Near-RT** — pycolmap incremental mapping of the chosen images from their features and
   matches, with the UAV positions as priors (metric, world frame): the SfM sparse cloud.
3. **Poses** for the non-RT phase — the fusion package's :func:`n3dr.fusion.fuse.fuse_frames`
   on the chosen images and the cell's near-RT reconstruction (:func:`cell_poses`): ``sfm`` the
   registered images' SfM poses after the fusion's Sim3, ``fused`` a pose for every image.
4. **Non-RT** — :mod:`n3dr.evaluate.nonrt`: the reconstruction from the chosen images and
   poses — our NeRF (``nonrt = "nerf"``, ``nerf_minutes`` of training) or the triangulation
   stand-in (``"triangulation"``, the default: a NeRF per cell is minutes of CPU).
5. **Scores** — :func:`_metrics_row`: the cloud cropped to the object's box plus a coarse
   margin (the positioning bias shifts the whole world-frame cloud), aligned to the true object
   surface, cropped to the box plus ``crop_margin_m``, then
   :func:`n3dr.evaluate.report.evaluate_clouds`.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from n3dr.evaluate.pool import Pool, PoolImage

__all__ = ["CellResult", "CellSettings", "CellSpec", "run_cell", "select_viewpoints"]

STRATEGIES = ("static", "algorithm1", "gain")
PHASES = ("near-rt", "non-rt")
POSE_SOURCES = ("sfm", "fused")
PROTOCOL = 4
"""Version of what a cell measures, part of the experiment's settings hash (a finished cell of an
older protocol is redone, not resumed). 2: poses from :func:`n3dr.fusion.fuse.fuse_frames`, the
tight crop after the alignment; 3: a rigid pre-alignment of the coarse crop (a scaled one shrank it);
4: the dynamic strategies' static seed can be a fixed number of images (``seed_images``)."""


@dataclass(frozen=True)
class CellSpec:
    object: str
    strategy: str
    uavs: int
    regions: int
    budget: int

    @property
    def id(self) -> str:
        return f"{self.object}_{self.strategy}_u{self.uavs}_r{self.regions}_b{self.budget}"


@dataclass(frozen=True)
class CellSettings:
    """What every cell of one experiment shares."""

    combos: tuple[tuple[str, str], ...] = (("near-rt", "sfm"), ("non-rt", "sfm"), ("non-rt", "fused"))
    seed_fraction: float = 0.4
    seed_images: int | None = None
    """Dynamic strategies' static seed: this many images whatever the budget (None: seed_fraction × budget)."""
    step_images: int = 4
    crop_margin_m: float = 0.03
    coarse_margin_m: float = 0.15
    reference_points: int = 30_000
    evaluation: dict[str, Any] = field(default_factory=dict)
    """Overrides of :class:`~n3dr.evaluate.config.EvaluationConfig` (e.g. fewer render views)."""
    nonrt_max_reproj_px: float = 2.0
    nonrt_min_angle_deg: float = 3.0
    nonrt_voxel_m: float = 0.003
    nonrt: str = "triangulation"
    """The non-RT reconstruction: ``nerf`` or ``triangulation`` (:mod:`n3dr.evaluate.nonrt`)."""
    nerf_minutes: float = 3.0
    """``nonrt = "nerf"``: training minutes per (cell, pose source)."""
    nerf_iters: int | None = None
    """``nonrt = "nerf"``: also stop after this many steps (whichever comes first)."""


@dataclass
class CellResult:
    spec: CellSpec
    rows: list[dict[str, Any]]
    selection: list[str]
    planning: list[dict[str, Any]]
    elapsed_s: float

    def to_dict(self) -> dict[str, Any]:
        return {"spec": asdict(self.spec), "id": self.spec.id, "rows": self.rows, "selection": self.selection,
                "planning": self.planning, "elapsed_s": self.elapsed_s}


# ----------------------------------------------------------------------------- viewpoints

def _evenly(seq: list[PoolImage], n: int) -> list[PoolImage]:
    if n >= len(seq):
        return list(seq)
    idx = np.floor(np.arange(n) * len(seq) / n).astype(int)
    return [seq[i] for i in idx]


def _by_uav(pool: Pool, uavs: int) -> list[list[PoolImage]]:
    return [sorted((im for im in pool.images if im.uav == u), key=lambda im: im.order) for u in range(uavs)]


def select_static(pool: Pool, uavs: int, budget: int) -> list[PoolImage]:
    """``budget`` images of the first ``uavs`` UAVs, evenly spaced along each one's orbit."""
    per = [budget // uavs + (1 if u < budget % uavs else 0) for u in range(uavs)]
    out: list[PoolImage] = []
    for u, seq in enumerate(_by_uav(pool, uavs)):
        out += _evenly(seq, per[u])
    return out


def _keypoints(im: PoolImage, cache: dict[str, np.ndarray]) -> np.ndarray:
    if im.key not in cache:
        with np.load(im.features) as z:
            cache[im.key] = np.asarray(z["keypoints"][:, :2], np.float64)
    return cache[im.key]


def triangulate_pairs(images: list[PoolImage], poses: dict[str, np.ndarray], pool: Pool,
                      matches: dict[tuple[str, str], tuple[np.ndarray, Any]], kp_cache: dict[str, np.ndarray], *,
                      max_reproj_px: float, min_angle_deg: float) -> np.ndarray:
    """Points (N, 3) triangulated (linear, two views) from every verified pool pair among ``images``
    whose both poses are in ``poses``; kept when in front of both cameras, reprojecting within
    ``max_reproj_px`` in both and seen under at least ``min_angle_deg``."""
    import cv2

    K = pool.camera.K
    keys = {im.key: im for im in images if im.key in poses}
    out = []
    for (ka, kb), (_, tvg) in matches.items():
        if ka not in keys or kb not in keys:
            continue
        inl = np.asarray(tvg.inlier_matches)
        if len(inl) < 8:
            continue
        xa = _keypoints(keys[ka], kp_cache)[inl[:, 0]]
        xb = _keypoints(keys[kb], kp_cache)[inl[:, 1]]
        Ta, Tb = np.linalg.inv(poses[ka]), np.linalg.inv(poses[kb])  # cam ← world
        Pa, Pb = K @ Ta[:3], K @ Tb[:3]
        X = cv2.triangulatePoints(Pa, Pb, xa.T, xb.T)
        X = (X[:3] / X[3]).T
        ok = np.isfinite(X).all(axis=1)
        for T, P, x in ((Ta, Pa, xa), (Tb, Pb, xb)):
            pc = X @ T[:3, :3].T + T[:3, 3]
            proj = X @ P[:, :3].T + P[:, 3]
            with np.errstate(divide="ignore", invalid="ignore"):
                err = np.linalg.norm(proj[:, :2] / proj[:, 2:3] - x, axis=1)
            ok &= (pc[:, 2] > 0.05) & (err < max_reproj_px)
        ca, cb = poses[ka][:3, 3], poses[kb][:3, 3]
        ra, rb = X - ca, X - cb
        cosang = np.sum(ra * rb, axis=1) / (np.linalg.norm(ra, axis=1) * np.linalg.norm(rb, axis=1) + 1e-12)
        ok &= cosang < math.cos(math.radians(min_angle_deg))
        out.append(X[ok])
    return np.concatenate(out) if out else np.zeros((0, 3))


def seed_size(spec: CellSpec, settings: CellSettings) -> int:
    """Images of a dynamic cell's static seed: ``seed_images`` (or ``seed_fraction`` of the
    budget), at least two per UAV (the paper's bootstrap), at most the budget."""
    want = settings.seed_images if settings.seed_images is not None else int(round(settings.seed_fraction * spec.budget))
    return max(2 * spec.uavs, min(spec.budget, want))


def _planner_settings(pool: Pool, spec: CellSpec, policy: str):
    from n3dr.config import load_config
    from n3dr.planning.policies import settings_from_config

    cfg = load_config("sim")
    cfg = cfg.model_copy(update={
        "mission": cfg.mission.model_copy(update={"regions": spec.regions, "n_uavs": spec.uavs}),
        "planning": cfg.planning.model_copy(update={"policy": policy}),
    })
    return settings_from_config(cfg, pool.orbit)


def select_viewpoints(pool: Pool, spec: CellSpec, settings: CellSettings,
                      matches: dict, kp_cache: dict) -> tuple[list[PoolImage], list[dict[str, Any]]]:
    """The cell's viewpoints and the planner's log (one record per decision)."""
    from n3dr.planning.assignment import UavState
    from n3dr.planning.coverage import CoverageInput
    from n3dr.planning.errors import PlanningError
    from n3dr.planning.policies import decide

    if spec.strategy == "static":
        return select_static(pool, spec.uavs, spec.budget), []
    n_seed = seed_size(spec, settings)
    chosen = select_static(pool, spec.uavs, n_seed)
    used = {im.key for im in chosen}
    ps = _planner_settings(pool, spec, spec.strategy)
    c = np.asarray(pool.orbit.center_m, float)
    log: list[dict[str, Any]] = []
    while len(chosen) < spec.budget:
        poses = {im.key: im.T_world_cam_uav for im in chosen}
        cloud = triangulate_pairs(chosen, poses, pool, matches, kp_cache, max_reproj_px=4.0, min_angle_deg=2.0)
        last = {}
        for im in chosen:
            last[im.uav] = im
        states = [UavState(u, tuple(float(v) for v in last[u].position_m), float(last[u].yaw_rad)) for u in range(spec.uavs)]
        cams = np.array([im.position_m for im in chosen])
        rec: dict[str, Any] = {"images": len(chosen), "points": int(len(cloud))}
        dec = None
        if len(cloud) >= 20:
            try:
                dec = decide(CoverageInput(cloud, None, cams), states, ps)
            except PlanningError as e:  # e.g. no safe assignment: keep flying the orbit this step
                rec["planner_error"] = e.message
        if dec is not None:
            rec.update(terminate=dec.terminate, regions=[p.region for p in dec.plans],
                       scores=[round(float(r.score), 4) for r in dec.regions])
        log.append(rec)
        if dec is not None and dec.terminate:
            break
        targets = ([(p.uav, p.region, math.atan2(p.position_m[1] - c[1], p.position_m[0] - c[0]) % (2 * math.pi))
                    for p in dec.plans] if dec is not None else [])
        if not targets:  # no decision (too few points, or the planner refused): continue the static sweep
            rest = [im for im in select_static(pool, spec.uavs, spec.budget) if im.key not in used]
            if not rest:
                break
            new = rest[:settings.step_images * spec.uavs]
        else:
            new = []
            for u, k, az in targets:
                cand = [im for im in pool.images if im.uav == u and im.key not in used]
                in_k = [im for im in cand if _region_of(im.azimuth_rad, ps.geom) == k] or cand
                in_k.sort(key=lambda im: (abs((im.azimuth_rad - az + math.pi) % (2 * math.pi) - math.pi), im.order))
                new += in_k[:settings.step_images]
        new = new[:spec.budget - len(chosen)]
        if not new:
            break
        chosen += new
        used |= {im.key for im in new}
    return chosen, log


def _region_of(az: float, geom) -> int:
    return int(((az - geom.offset_rad) % (2 * math.pi)) // geom.sector_rad) % geom.regions


# ----------------------------------------------------------------------------- reconstruction

def near_rt_sfm(pool: Pool, images: list[PoolImage], matches: dict, work: Path) -> tuple[Any, float]:
    """pycolmap incremental mapping of ``images`` from the pool's features and verified matches,
    UAV positions as priors: ``(Reconstruction or None, elapsed_s)``."""
    import pycolmap

    from n3dr.config import load_config
    from n3dr.nearrt.colmap import camera_from_spec, solve_from_scratch
    from n3dr.nearrt.jobs import CameraSpec

    cfg = load_config("sim").sfm
    work.mkdir(parents=True, exist_ok=True)
    db_path = work / "database.db"
    if db_path.exists():
        db_path.unlink()
    db = pycolmap.Database.open(str(db_path))
    cid = db.write_camera(camera_from_spec(CameraSpec.from_intrinsics(pool.camera)))
    rig = pycolmap.Rig()
    rig.add_ref_sensor(pycolmap.sensor_t(pycolmap.SensorType.CAMERA, cid))
    rig_id = db.write_rig(rig)
    ids: dict[str, int] = {}
    for im in images:
        iid = db.write_image(pycolmap.Image(name=im.key, camera_id=cid))
        data_id = pycolmap.data_t(pycolmap.sensor_t(pycolmap.SensorType.CAMERA, cid), iid)
        frame = pycolmap.Frame()
        frame.rig_id = rig_id
        frame.add_data_id(data_id)
        db.write_frame(frame)
        pp = pycolmap.PosePrior()
        pp.corr_data_id = data_id
        pp.position = np.asarray(im.position_m, dtype=np.float64)
        pp.position_covariance = np.eye(3) * cfg.prior_std_for(pool.spec.positioning) ** 2
        pp.coordinate_system = pycolmap.PosePriorCoordinateSystem.CARTESIAN
        db.write_pose_prior(pp)
        with np.load(im.features) as z:
            db.write_keypoints(iid, np.ascontiguousarray(z["keypoints"]))
            db.write_descriptors(iid, pycolmap.FeatureDescriptors(pycolmap.FeatureExtractorType.SIFT, np.ascontiguousarray(z["descriptors"])))
        ids[im.key] = iid
    for (ka, kb), (m, tvg) in matches.items():
        if ka in ids and kb in ids:
            db.write_matches(ids[ka], ids[kb], m)
            db.write_two_view_geometry(ids[ka], ids[kb], tvg)
    db.close()
    pycolmap.set_random_seed(0)  # COLMAP's RANSAC PRNG is process-global: reseed so a cell's model
    # does not depend on which cells ran before it in the same process (local vs Ray workers)
    return solve_from_scratch(db_path, pool.session / "images", work / "sparse", cfg, refine_intrinsics=False, use_priors=True)


def pool_frames(pool: Pool, images: list[PoolImage]) -> tuple[list[Any], list[str]]:
    """The pool session's frame records of ``images`` in capture order, and their SfM keys."""
    from n3dr.fusion.sfm import image_key
    from n3dr.session import Session

    session = Session.open(pool.session)
    recs, _ = session.read_frames()
    want = {im.key for im in images}
    by_key = {image_key(session, r.file): r for r in recs}
    missing = want - by_key.keys()
    if missing:
        raise ValueError(f"{pool.session}: frames.jsonl has no record of {sorted(missing)[:3]}")
    chosen = sorted((by_key[k] for k in want), key=lambda r: (r.t_capture, r.uav, r.index))
    return chosen, [image_key(session, r.file) for r in chosen]


def cell_poses(pool: Pool, images: list[PoolImage], rec: Any, source: str
               ) -> tuple[dict[str, np.ndarray], dict[str, Any], np.ndarray | None]:
    """Camera poses (OpenCV ``T_world_cam``, by image key) of the chosen images for the non-RT phase,
    what the fusion did (``fusion_*`` columns of the row), and the aligned sparse cloud (N, 3)
    (None without an alignment).

    The fusion package's own code (:func:`n3dr.fusion.fuse.fuse_frames`) on the chosen images'
    frame records and the cell's near-RT reconstruction ``rec``, with the default
    :class:`~n3dr.fusion.config.FusionConfig` and the pool session's camera mount: a robust
    Sim3 of the SfM centres onto the UAV camera positions (alternating with the mount estimate),
    then ``sfm``: the aligned SfM pose of every registered image (unregistered ones are dropped);
    ``fused``: the aligned SfM pose where SfM registered the image and agrees with the UAV track
    (or the UAV track glitched), else the UAV pose ∘ the estimated mount corrected by the same
    UAV's local SfM-vs-UAV offset. A fusion that cannot align (too few registered images with a
    UAV position) leaves ``sfm`` without poses and ``fused`` with the UAV poses.
    """
    from n3dr.fusion.fuse import configured_mount, fuse_frames
    from n3dr.fusion.sim3 import FusionError
    from n3dr.session import Session

    if source not in POSE_SOURCES:
        raise ValueError(f"unknown pose source {source!r}")
    recs, keys = pool_frames(pool, images)
    mount0 = configured_mount(Session.open(pool.session))
    note: dict[str, Any] = {"fusion_alignment": "none", "fusion_scale": float("nan"), "fusion_from_uav": 0,
                            "fusion_outliers": 0, "fusion_error": ""}
    try:
        fp = fuse_frames(recs, keys, rec, mount0=mount0, pose_source=source)  # type: ignore[arg-type]
    except FusionError as e:
        note["fusion_error"] = e.message
        if source == "sfm":
            return {}, note, None
        fp = fuse_frames(recs, keys, None, mount0=mount0, pose_source=source)  # type: ignore[arg-type]
    n = fp.counts()
    note.update(fusion_alignment=fp.alignment, fusion_scale=float(fp.sim3.scale) if fp.alignment != "none" else float("nan"),
                fusion_from_uav=n["uav"], fusion_outliers=n["outliers"])
    key_of = dict(zip((r.file for r in recs), keys, strict=True))
    return {key_of[f]: T for f, T in fp.poses().items()}, note, fp.sparse_points_m


def _crop(points: np.ndarray, box: tuple[np.ndarray, np.ndarray], margin: float) -> np.ndarray:
    lo, hi = box[0] - margin, box[1] + margin
    return points[np.all((points >= lo) & (points <= hi), axis=1)] if len(points) else points


def _metrics_row(cloud: np.ndarray, ref: np.ndarray, ev_cfg, box: tuple[np.ndarray, np.ndarray],
                 settings: CellSettings) -> dict[str, Any]:
    """Scores of a world-frame ``cloud`` against ``ref``: cropped to the object box + ``coarse_margin_m``
    (room for the positioning system's bias: the whole cloud is shifted with the UAV positions it was
    placed by), moved onto ``ref`` by a rigid ICP (:func:`~n3dr.evaluate.align.rigid_prealign`: the
    cloud is metric; a scaled alignment of the cluttered coarse crop shrinks it), cropped again to
    the box + ``crop_margin_m`` and scored by :func:`~n3dr.evaluate.report.evaluate_clouds`, which
    aligns the tight crop with ``ev_cfg.registration`` (the paper's similarity search)."""
    from n3dr.evaluate.align import apply_similarity, rigid_prealign
    from n3dr.evaluate.report import evaluate_clouds

    nan = float("nan")
    keys = ["hausdorff_m", "wasserstein_m", "chamfer_m", "psnr", "ssim", "lpips"]
    for t in ev_cfg.thresholds_m:
        keys += [f"accuracy_{t:g}", f"completeness_{t:g}", f"fscore_{t:g}"]
    coarse = _crop(cloud, box, max(settings.coarse_margin_m, settings.crop_margin_m))
    row: dict[str, Any] = {"points_coarse": int(len(coarse)), "align_shift_m": nan}
    tight = coarse
    if len(coarse) >= 20 and ev_cfg.registration != "none":
        aligned = apply_similarity(rigid_prealign(coarse, ref, seed=ev_cfg.seed), coarse)
        row["align_shift_m"] = float(np.linalg.norm(np.mean(aligned - coarse, axis=0)))
        tight = _crop(aligned, box, settings.crop_margin_m)
    elif ev_cfg.registration == "none":
        tight = _crop(coarse, box, settings.crop_margin_m)
    row["points"] = int(len(tight))
    if len(tight) < 20:
        row.update({k: nan for k in keys}, status="too few points")
        return row
    m, _ = evaluate_clouds(tight, ref, ev_cfg, keep_renders=0)
    row.update(hausdorff_m=m["hausdorff"]["symmetric_m"], wasserstein_m=m["wasserstein"]["value_m"],
               chamfer_m=m["chamfer"]["mean_m"], psnr=m["psnr"]["mean"], ssim=m["ssim"]["mean"], lpips=m["lpips"]["mean"],
               status="ok")
    for t in ev_cfg.thresholds_m:
        k = f"{t:g}"
        row[f"accuracy_{k}"], row[f"completeness_{k}"], row[f"fscore_{k}"] = m["accuracy"][k], m["completeness"][k], m["fscore"][k]
    return row


def run_cell(pool: Pool, spec: CellSpec, settings: CellSettings, work_dir: Path) -> CellResult:
    """Run one cell (see the module doc); ``work_dir`` holds its SfM database and model."""
    import open3d as o3d

    from n3dr.evaluate.config import EvaluationConfig
    from n3dr.evaluate.nonrt import NONRT_METHODS, nerf_cloud, triangulation_cloud

    if settings.nonrt not in NONRT_METHODS:
        raise ValueError(f"cells.nonrt must be one of {NONRT_METHODS}, got {settings.nonrt!r}")
    t0 = time.perf_counter()
    ev_cfg = EvaluationConfig(**{"registration": "none", **settings.evaluation})
    matches = pool.load_matches()
    kp_cache: dict[str, np.ndarray] = {}
    images, log = select_viewpoints(pool, spec, settings, matches, kp_cache)
    rng = np.random.default_rng(ev_cfg.seed)
    ref = np.asarray(o3d.io.read_point_cloud(str(pool.truth_points_path)).points)
    if len(ref) > settings.reference_points:
        ref = ref[np.sort(rng.choice(len(ref), settings.reference_points, replace=False))]
    rec, sfm_s = near_rt_sfm(pool, images, matches, Path(work_dir) / spec.id)
    n_reg = 0 if rec is None else int(rec.num_reg_images())
    rows = []
    base = {"cell": spec.id, **asdict(spec), "images": len(images),
            "images_uav0": sum(im.uav == 0 for im in images), "planning_steps": len(log),
            "stopped_early": bool(log and log[-1].get("terminate", False)), "registered": n_reg}
    for phase, source in settings.combos:
        note = {"fusion_alignment": "", "fusion_scale": float("nan"), "fusion_from_uav": 0, "fusion_outliers": 0,
                "fusion_error": ""}
        if phase == "near-rt":
            cloud = (np.array([p.xyz for p in rec.points3D.values()]) if rec is not None and rec.num_points3D() else np.zeros((0, 3)))
            n_posed = n_reg
        else:
            poses, note, sparse = cell_poses(pool, images, rec, source)
            if settings.nonrt == "nerf" and len(poses) >= 2:
                cloud, nerf_note = nerf_cloud(pool, images, poses, settings, Path(work_dir) / spec.id, source, sparse)
                note.update(nerf_note)
            elif settings.nonrt == "nerf":
                cloud = np.zeros((0, 3))
            else:
                cloud = triangulation_cloud(pool, images, poses, matches, kp_cache, settings)
            n_posed = len(poses)
        rows.append({**base, "phase": phase, "poses": source, "posed": n_posed, **note,
                     **_metrics_row(cloud, ref, ev_cfg, pool.object_box_m, settings)})
    return CellResult(spec, rows, [im.key for im in images], log, time.perf_counter() - t0)
