"""``fuse_session``: every image of a session with a world-frame camera pose (interface 5).

1. read the session (a torn journal or frames.jsonl tail is tolerated and reported); images
   that do not decode are left out with their reason;
2. the SfM model (:mod:`n3dr.fusion.sfm`);
3. a robust Sim3 from the SfM camera centres to the UAV-reported camera positions
   (``T_world_body · T_body_cam``), alternating with the camera-mount estimate
   (:mod:`n3dr.fusion.mount`) three times, since the UAV's camera position depends on the
   mount; degenerate centres take the rotation from the recorded yaw/attitude;
4. poses: the aligned SfM pose where SfM registered the image (a registered image farther than
   the inlier threshold from its UAV position keeps it only if the SfM track is the smoother of
   the two there — a positioning glitch — else it counts as mis-registered), otherwise the UAV pose ∘ the
   fleet's mount, its position corrected by the SfM-vs-UAV offset the same UAV showed within
   ``bias_window_s`` (Loco's slowly drifting bias); ``pose_source`` picks sfm / uav / fused;
5. the object: ``orbit.json`` (the mission's measured box) and the object's cluster in the
   aligned sparse cloud (:func:`n3dr.planning.orbit.object_box_from_cloud`).

Steps 3-4 are :func:`fuse_frames`: any list of frame records with any SfM model of them (a
``pycolmap.Reconstruction`` or a :class:`~n3dr.fusion.sfm.SessionModel`), e.g. the chosen
subset of an experiment cell (:mod:`n3dr.evaluate.cell`); :func:`fuse_session` adds steps 1, 2
and 5 around it.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from n3dr.errors import SessionError
from n3dr.fusion.config import FusionConfig
from n3dr.fusion.mount import MountEstimate, estimate_mount
from n3dr.fusion.sim3 import (
    FusionError,
    Sim3,
    Sim3Fit,
    is_degenerate,
    robust_sim3,
    sim3_with_orientations,
)
from n3dr.geometry import CameraIntrinsics, body_to_camera_mount, make_T, quat_xyzw_to_R, rpy_to_R
from n3dr.session import FrameRecord, Session

if TYPE_CHECKING:
    from n3dr.fusion.sfm import SessionModel

PoseSourceName = Literal["sfm", "uav", "fused"]
# OptiTrack is accurate to a few mm: at 3 cm a near-RT model deformed by ~2 cm (re-solved
# mid-flight) passed as all-inlier and pulled every centre 18 mm off (docs/fusion.md, stop 19)
AUTO_THRESHOLD_M = {"optitrack": 0.01, "sim": 0.01, "loco": 0.30}


@dataclass
class FusedFrame:
    """One image taken, with its world-frame camera pose (OpenCV camera → world, metres)."""

    file: str
    """Path relative to the session folder (frames.jsonl ``file``)."""
    uav: int
    T_world_cam: np.ndarray
    source: Literal["sfm", "uav"]
    registered: bool
    """SfM registered this image (its aligned SfM pose exists, whatever ``source`` is)."""
    index: int = 0
    t_capture: float = 0.0
    camera: CameraIntrinsics | None = None
    residual_m: float | None = None
    """Registered images: distance between the aligned SfM centre and the UAV-reported camera position."""
    outlier: bool = False
    """Registered, but its aligned SfM centre is farther than the threshold from its UAV position."""


@dataclass
class FramePoses:
    """What :func:`fuse_frames` found for a list of frames (the object box needs the session: :func:`fuse_session`)."""

    pose_source: PoseSourceName
    frames: list[FusedFrame]
    """Capture order; frames without a pose in ``pose_source`` are in ``skipped`` instead."""
    skipped: list[dict]
    sim3: Sim3
    alignment: str
    residuals_per_uav: dict[int, dict]
    mount: MountEstimate
    threshold_m: float
    positioning: str
    sparse_points_m: np.ndarray | None
    """The model's points in the world frame (None when nothing was aligned)."""
    sparse_colours: np.ndarray | None

    def poses(self) -> dict[str, np.ndarray]:
        """``file`` (the record's) → ``T_world_cam``."""
        return {f.file: f.T_world_cam for f in self.frames}

    def counts(self) -> dict[str, int]:
        """Frames by pose source (``sfm``/``uav``), plus ``outliers`` and ``skipped``."""
        out = {"sfm": 0, "uav": 0}
        for f in self.frames:
            out[f.source] += 1
        return {**out, "outliers": sum(f.outlier for f in self.frames), "skipped": len(self.skipped)}


@dataclass
class FusionResult:
    """What :func:`fuse_session` found; ``frames`` in capture order."""

    session_dir: Path
    pose_source: PoseSourceName
    frames: list[FusedFrame]
    sim3: Sim3
    """SfM model frame → world."""
    alignment: str
    """``positions``, ``positions+orientation`` (degenerate centres, rotation from the yaw) or ``none`` (nothing registered)."""
    residuals_per_uav: dict[int, dict]
    mount: MountEstimate
    object_center_m: np.ndarray
    object_radius_m: float
    object_bbox_m: np.ndarray
    """(2, 3) min and max corner."""
    object_source: str
    n_taken: int
    skipped: list[dict] = field(default_factory=list)
    """Images left out: ``{"file", "reason"}``."""
    problems: list[str] = field(default_factory=list)
    """Torn or corrupt session records that were tolerated."""
    positioning: str = "unknown"
    threshold_m: float = 0.0
    sfm_source: str = "none"
    model_dir: Path | None = None
    sparse_points_m: np.ndarray | None = None
    """Aligned (world-frame) sparse cloud (P, 3)."""
    sparse_colours: np.ndarray | None = None
    timings_s: dict[str, float] = field(default_factory=dict)

    @property
    def n_registered(self) -> int:
        return sum(f.registered for f in self.frames)

    def summary(self) -> dict:
        """JSON-ready summary (``fusion.json``)."""
        src: dict[str, int] = {}
        for f in self.frames:
            src[f.source] = src.get(f.source, 0) + 1
        return {
            "session": str(self.session_dir), "pose_source": self.pose_source, "images_taken": self.n_taken,
            "images_used": len(self.frames), "registered": self.n_registered, "frames_by_source": src,
            "alignment": self.alignment, "sim3": self.sim3.to_dict(), "threshold_m": self.threshold_m,
            "positioning": self.positioning, "residuals_per_uav": {str(k): v for k, v in self.residuals_per_uav.items()},
            "mount": self.mount.to_dict(), "object_center_m": self.object_center_m.tolist(),
            "object_radius_m": self.object_radius_m, "object_bbox_m": self.object_bbox_m.tolist(),
            "object_source": self.object_source, "skipped": self.skipped, "problems": self.problems,
            "sfm_source": self.sfm_source, "model_dir": str(self.model_dir) if self.model_dir else None,
            "timings_s": self.timings_s,
        }


# ----------------------------------------------------------------------------- pieces


def body_pose(rec: FrameRecord) -> np.ndarray | None:
    """``T_world_body`` (4, 4) of a frame record (full attitude when recorded, else level at its yaw)."""
    if rec.pose is None:
        return None
    p = rec.pose
    R = quat_xyzw_to_R(np.asarray(p.quat_xyzw)) if p.quat_xyzw is not None else rpy_to_R(0.0, 0.0, p.yaw_rad)
    return make_T(R, np.asarray(p.position_m, float))


def configured_mount(session: Session) -> np.ndarray:
    """``T_body_cam`` from the session's ``config.json`` (mission.camera.mount_pitch_down_rad; level forward when absent)."""
    try:
        pitch = float(session.read_config()["mission"]["camera"].get("mount_pitch_down_rad", 0.0))
    except (SessionError, KeyError, TypeError, ValueError):
        pitch = 0.0
    return body_to_camera_mount(pitch)


def usable_frames(session: Session) -> tuple[list[FrameRecord], list[dict], list[str]]:
    """Frame records whose image decodes, in capture order; skipped ones with reasons; record problems."""
    import cv2

    recs, problems = session.read_frames()
    j = session.read_journal()
    if j.torn_line is not None:
        problems.append(f"journal.jsonl: torn last line ignored ({len(j.torn_line)} bytes; the session was cut short)")
    keep, skipped = [], []
    for r in sorted(recs, key=lambda r: (r.t_capture, r.uav, r.index)):
        img = cv2.imread(str(session.resolve(r.file)), cv2.IMREAD_UNCHANGED)
        if img is None or min(img.shape[:2]) < 8:
            skipped.append({"file": r.file, "reason": "image does not decode"})
            continue
        keep.append(r)
    return keep, skipped, problems


def residual_stats(res: np.ndarray, inl: np.ndarray) -> dict:
    return {"n": int(len(res)), "inliers": int(inl.sum()),
            "rmse_m": float(np.sqrt(np.mean(res**2))) if len(res) else None,
            "rmse_inliers_m": float(np.sqrt(np.mean(res[inl] ** 2))) if inl.any() else None,
            "median_m": float(np.median(res)) if len(res) else None, "max_m": float(res.max()) if len(res) else None}


def align_and_mount(T_sfm: np.ndarray, T_body: np.ndarray, uav: np.ndarray, mount0: np.ndarray, cfg: FusionConfig,
                    threshold_m: float, rounds: int = 3) -> tuple[Sim3Fit, MountEstimate]:
    """Alternate the Sim3 (SfM centres → UAV camera positions) and the fleet's camera mount.

    Args: ``T_sfm`` (N, 4, 4) SfM poses, ``T_body`` (N, 4, 4) UAV body poses, ``uav`` (N,) ids, ``mount0`` the configured mount.
    """
    mount = estimate_mount(T_body[:0], T_sfm[:0], uav[:0], fallback=mount0)
    fit: Sim3Fit | None = None
    for _ in range(rounds):
        dst = (T_body @ mount.T_body_cam)[:, :3, 3]
        src = T_sfm[:, :3, 3]
        if is_degenerate(src, cfg.min_spread_ratio) or is_degenerate(dst, cfg.min_spread_ratio):
            R_dst = (T_body @ mount.T_body_cam)[:, :3, :3]
            fit = sim3_with_orientations(src, dst, T_sfm[:, :3, :3], R_dst, threshold_m=threshold_m)
            break  # the mount rotation cannot be separated from the alignment's: keep the configured one
        fit = robust_sim3(src, dst, threshold_m=threshold_m, iterations=cfg.ransac_iterations, seed=cfg.seed,
                          min_spread_ratio=cfg.min_spread_ratio)
        T_w = fit.sim.apply_poses(T_sfm)
        inl = fit.inliers
        mount = estimate_mount(T_body[inl], T_w[inl], uav[inl], max_angle_deg=cfg.mount_max_angle_deg,
                               max_offset_m=cfg.mount_max_offset_m, fallback=mount0)
    assert fit is not None
    return fit, mount


def local_offset(t: float, uav: int, times: np.ndarray, uavs: np.ndarray, offsets: np.ndarray, window_s: float) -> np.ndarray:
    """Median (3,) of the SfM-minus-UAV offsets of ``uav``'s registered images within ±``window_s`` of ``t`` (zeros if none)."""
    if window_s <= 0 or len(times) == 0:
        return np.zeros(3)
    sel = (uavs == uav) & (np.abs(times - t) <= window_s)
    if sel.sum() < 2:
        return np.zeros(3)
    return np.median(offsets[sel], axis=0)


def object_box(session: Session, points_m: np.ndarray | None) -> tuple[np.ndarray, float, np.ndarray, str]:
    """(centre (3,), bounding-sphere radius, bbox (2, 3), source) of the object.

    The mission's ``orbit.json`` box when the object was measured (``source`` config/cloud),
    re-centred on the aligned sparse cloud ``points_m`` when that fits it clearly better
    (:func:`n3dr.fusion.boxfit.fit_box_offset`: with Loco the fused frame carries the UAVs' bias,
    several centimetres, and the NeRF's crop to the measured box would cut the object); an
    unknown object (``fixed``) or a session without orbit.json takes the object's cluster in the
    aligned sparse cloud, bounded by the plan's sphere prior.
    """
    from n3dr.errors import InputError
    from n3dr.fusion.boxfit import fit_box_offset
    from n3dr.planning.orbit import object_box_from_cloud, read_orbit_plan

    plan = None
    path = session.path / "orbit.json"
    if path.exists():
        try:
            plan = read_orbit_plan(path)
        except InputError:
            plan = None
    if plan is not None and plan.object_size_m is not None and plan.source != "fixed":
        c = np.asarray(plan.center_m, float)
        half = 0.5 * np.asarray(plan.object_size_m, float)
        src = f"orbit.json ({plan.source})"
        if points_m is not None and len(points_m):
            fit = fit_box_offset(points_m, c, half)  # the positioning bias shifts the fused frame
            if fit.applied:
                c = c + fit.offset_m
                src += ", re-centred on the sparse cloud by (" + ", ".join(f"{100 * v:+.1f}" for v in fit.offset_m) + ") cm"
        return c, float(np.linalg.norm(half)), np.stack([c - half, c + half]), src
    if points_m is not None and len(points_m) >= 20:
        oc = np.asarray(plan.center_m, float) if plan is not None else np.median(points_m, axis=0)
        search = 0.8 * plan.radius_m if plan is not None else 0.5
        rf = 1.5 * plan.object_radius_m if plan is not None else 0.5
        box = object_box_from_cloud(points_m, orbit_center_m=oc, search_radius_m=search, r_filter_m=rf)
        if box is not None:
            c, size = box
            half = 0.5 * size
            r = float(np.linalg.norm(half))
            if plan is not None:
                r = min(r, 2.0 * plan.object_radius_m)
            return c, r, np.stack([c - half, c + half]), "sparse cloud cluster"
    if plan is not None:
        c = np.asarray(plan.center_m, float)
        r = float(plan.object_radius_m)
        return c, r, np.stack([c - r, c + r]), "orbit.json (sphere prior)"
    raise FusionError(f"{session.path}: no orbit.json and no object cluster in the sparse cloud: the object's "
                      "position is unknown (fly with a mission that writes orbit.json)")


# ----------------------------------------------------------------------------- the whole


def uav_positions(recs: list[FrameRecord], T_body: list[np.ndarray | None], mount: Any) -> np.ndarray:
    """(N, 3) camera centres the positioning system gives each frame (NaN rows without a UAV pose)."""
    out = np.full((len(recs), 3), np.nan)
    for i, T in enumerate(T_body):
        if T is not None:
            out[i] = (T @ mount.T_body_cam)[:3, 3]
    return out


def stamp_lags_s(recs: list[FrameRecord], reg_idx: list[int], offsets_m: np.ndarray, inliers: np.ndarray,
                 centres_m: np.ndarray) -> dict[int, float | None]:
    """Per UAV, the lag of the image stamps behind the exposures that the aligned residuals show
    (:mod:`n3dr.fusion.timing`; velocities from all of that UAV's positioned frames)."""
    from n3dr.fusion.timing import stamp_lag_s, velocities_mps

    t = np.array([r.t_capture for r in recs], float)
    uav = np.array([r.uav for r in recs])
    vel = np.full((len(recs), 3), np.nan)
    for k in set(uav.tolist()):
        idx = np.where((uav == k) & np.isfinite(centres_m[:, 0]))[0]
        idx = idx[np.argsort(t[idx], kind="stable")]
        if len(idx) >= 2:
            vel[idx] = velocities_mps(t[idx], centres_m[idx])
    reg = np.asarray(reg_idx, int)
    out: dict[int, float | None] = {}
    for k in set(uav[reg].tolist()):
        m = (uav[reg] == k) & inliers
        out[k] = stamp_lag_s(offsets_m[m], vel[reg[m]])
    return out


def inlier_threshold_m(cfg: FusionConfig, positioning: str) -> float:
    """The Sim3 RANSAC inlier distance: ``cfg.inlier_threshold_m``, or by positioning system when ``auto``."""
    return AUTO_THRESHOLD_M.get(positioning, 0.3) if cfg.inlier_threshold_m == "auto" else float(cfg.inlier_threshold_m)


def fuse_frames(recs: list[FrameRecord], keys: list[str], model: SessionModel | Any | None, *, mount0: np.ndarray,
                pose_source: PoseSourceName = "fused", cfg: FusionConfig | None = None, positioning: str | None = None,
                name: str = "frames", log: Callable[[str], None] | None = None) -> FramePoses:
    """World-frame camera poses of the frames ``recs`` from the SfM model ``model`` (steps 3-4 of the module doc).

    ``recs`` in capture order, ``keys[i]`` the model's image name of ``recs[i]``; ``model`` a
    :class:`~n3dr.fusion.sfm.SessionModel`, a ``pycolmap.Reconstruction`` or None (nothing
    registered); ``mount0`` the configured ``T_body_cam``; ``positioning`` picks the automatic
    inlier threshold (default: the records' most common pose source). Images the model does not
    hold are unregistered; images without a pose in the chosen source are in ``skipped``.
    ``name`` prefixes error messages. :func:`fuse_session` is this on a whole session.
    """
    from n3dr.fusion.sfm import SessionModel, model_from_reconstruction

    cfg = cfg or FusionConfig()
    log = log or (lambda s: None)
    if len(keys) != len(recs):
        raise ValueError(f"{len(recs)} frame records but {len(keys)} image keys")
    if model is not None and not isinstance(model, SessionModel):
        model = model_from_reconstruction(model, None, "given")
    positioning = positioning or _positioning(recs)
    threshold = inlier_threshold_m(cfg, positioning)
    skipped: list[dict] = []
    T_body = [body_pose(r) for r in recs]
    reg_idx = [i for i, k in enumerate(keys) if model is not None and k in model.poses and T_body[i] is not None]
    sim, alignment = Sim3.identity(), "none"
    mount = estimate_mount(np.zeros((0, 4, 4)), np.zeros((0, 4, 4)), np.zeros(0, int), fallback=mount0)
    residual = {}
    T_aligned: dict[int, np.ndarray] = {}
    if model is not None and reg_idx:
        Ts = np.stack([model.poses[keys[i]] for i in reg_idx])
        Tb = np.stack([T_body[i] for i in reg_idx])
        u = np.array([recs[i].uav for i in reg_idx])
        try:
            fit, mount = align_and_mount(Ts, Tb, u, mount0, cfg, threshold)
        except FusionError as e:
            raise FusionError(f"{e.message}; {len(reg_idx)} SfM-registered images carry a UAV position "
                              "(record more of the orbit, or use --pose-source uav)") from None
        sim, alignment = fit.sim, fit.method
        T_w = sim.apply_poses(Ts)
        pred = (Tb @ mount.T_body_cam)[:, :3, 3]
        res = np.linalg.norm(T_w[:, :3, 3] - pred, axis=1)
        inl = res < threshold
        lag = stamp_lags_s(recs, reg_idx, T_w[:, :3, 3] - pred, inl, uav_positions(recs, T_body, mount))
        for k in sorted(set(u.tolist())):
            residual[k] = residual_stats(res[u == k], inl[u == k]) | {"stamp_lag_s": lag.get(k)}
        for j, i in enumerate(reg_idx):
            T_aligned[i] = T_w[j]
        offsets, times, uavs = (T_w[:, :3, 3] - pred)[inl], np.array([recs[i].t_capture for i in reg_idx])[inl], u[inl]
    else:
        offsets, times, uavs = np.zeros((0, 3)), np.zeros(0), np.zeros(0, int)
        if pose_source == "sfm":
            raise FusionError(f"{name}: SfM registered no image with a UAV position, so --pose-source sfm has no pose "
                              "(use --pose-source uav or fused)")
        log("fusion: SfM registered no image with a UAV position: UAV poses with the configured camera mount")
    # registered images without a UAV position: aligned with the Sim3 as well
    if model is not None:
        for i, k in enumerate(keys):
            if i not in T_aligned and k in model.poses and alignment != "none":
                T_aligned[i] = sim.apply_poses(model.poses[k])

    sfm_c = {i: T[:3, 3] for i, T in T_aligned.items()}
    uav_c = {i: (T_body[i] @ mount.T_body_cam)[:3, 3] for i in range(len(recs)) if T_body[i] is not None}
    frames: list[FusedFrame] = []
    for i, r in enumerate(recs):
        reg = i in T_aligned
        T_uav = None
        if T_body[i] is not None:
            T_uav = T_body[i] @ mount.T_body_cam
        res_i = None
        if reg and T_uav is not None:
            res_i = float(np.linalg.norm(T_aligned[i][:3, 3] - T_uav[:3, 3]))
        outlier = res_i is not None and res_i >= threshold
        # fused: a registered image far from its UAV position is either mis-registered by SfM or a
        # positioning glitch (UWB multipath): the track that jumps away from its neighbours is wrong
        trust_sfm = reg and (not outlier or _sfm_track_smoother(i, recs, sfm_c, uav_c, threshold))
        if pose_source == "sfm" or (pose_source == "fused" and trust_sfm):
            if not reg:
                skipped.append({"file": r.file, "reason": "not registered by SfM (pose source sfm)"})
                continue
            T, src = T_aligned[i], "sfm"
        else:
            if T_uav is None:
                if reg:
                    T, src = T_aligned[i], "sfm"
                else:
                    skipped.append({"file": r.file, "reason": "no UAV position and not registered by SfM"})
                    continue
            else:
                T = T_uav.copy()
                if pose_source == "fused":
                    T[:3, 3] += local_offset(r.t_capture, r.uav, times, uavs, offsets, cfg.bias_window_s)
                src = "uav"
        frames.append(FusedFrame(r.file, r.uav, T, src, reg, r.index, r.t_capture, r.camera, res_i, outlier))  # type: ignore[arg-type]
    if not frames:
        raise FusionError(f"{name}: none of the {len(recs)} images has a pose (no UAV positions, nothing registered)")
    pts = cols = None
    if model is not None and alignment != "none" and len(model.points_m):
        pts, cols = sim.apply_points(model.points_m), model.colours
    return FramePoses(pose_source, frames, skipped, sim, alignment, residual, mount, threshold, positioning, pts, cols)


def fuse_session(session_dir: str | Path, *, pose_source: PoseSourceName = "fused", model_dir: str | Path | None = None,
                 cfg: FusionConfig | None = None, sfm_cfg=None, work_dir: str | Path | None = None,
                 log: Callable[[str], None] | None = None) -> FusionResult:
    """World-frame camera poses for every usable image of a session (interface 5).

    ``model_dir``: a COLMAP model to use instead of finding/running one (names relative to
    ``SESSION/images``). ``work_dir``: where a non-RT SfM run goes (default ``SESSION/nerf/sfm``).
    ``pose_source="sfm"`` leaves out images SfM did not register (listed in ``skipped``).
    Raises :class:`FusionError` (one line) when the session has no usable image or no pose can be made.
    """
    from n3dr.fusion.sfm import image_key, read_model, session_model
    from n3dr.nearrt.config import SfmConfig

    cfg = cfg or FusionConfig()
    log = log or (lambda s: None)
    t0 = time.perf_counter()
    session = Session.open(Path(session_dir))
    recs, skipped, problems = usable_frames(session)
    n_taken = len(recs) + len(skipped)
    for p in problems:
        log(f"session: {p}")
    if not recs:
        raise FusionError(f"{session.path}: no usable images ({n_taken} frame records with a readable image)")
    positioning = _positioning(recs)
    log(f"session {session.path.name}: {len(recs)} usable of {n_taken} images, positioning {positioning}, pose source {pose_source}")
    keys = [image_key(session, r.file) for r in recs]
    timings: dict[str, float] = {"read_s": time.perf_counter() - t0}

    t1 = time.perf_counter()
    if model_dir is not None:
        model = read_model(Path(model_dir), "given")
    else:
        model = session_model(session, keys, sfm_cfg or SfmConfig(), cfg, Path(work_dir or session.nerf_dir / "sfm"), log=log)
    timings["sfm_s"] = time.perf_counter() - t1

    t2 = time.perf_counter()
    fp = fuse_frames(recs, keys, model, mount0=configured_mount(session), pose_source=pose_source, cfg=cfg,
                     positioning=positioning, name=str(session.path), log=log)
    c, r, bbox, osrc = object_box(session, fp.sparse_points_m)
    timings["fusion_s"] = time.perf_counter() - t2
    return FusionResult(session.path, pose_source, fp.frames, fp.sim3, fp.alignment, fp.residuals_per_uav, fp.mount, c, r,
                        bbox, osrc, n_taken, skipped + fp.skipped, problems, positioning, fp.threshold_m,
                        model.source if model else "none", model.model_dir if model else None, fp.sparse_points_m,
                        fp.sparse_colours, timings)


def track_deviation(i: int, recs: list[FrameRecord], centres: dict[int, np.ndarray], side: int = 2) -> float | None:
    """Distance (m) of ``centres[i]`` from the prediction of the same UAV's neighbouring frames with a centre.

    Up to ``side`` neighbours before and after ``i`` (at least one on each side, else None) are fit
    by a polynomial in time (cubic for 2 + 2, linear for 1 + 1), which follows the orbit's curvature
    between sparse images. ``recs`` in capture order.
    """
    u = recs[i].uav
    if i not in centres:
        return None
    before = [j for j in range(i - 1, -1, -1) if recs[j].uav == u and j in centres][:side]
    after = [j for j in range(i + 1, len(recs)) if recs[j].uav == u and j in centres][:side]
    if not before or not after:
        return None
    nb = before[::-1] + after
    t = np.array([recs[j].t_capture for j in nb]) - recs[i].t_capture
    scale = max(float(np.abs(t).max()), 1e-9)
    X = np.stack([centres[j] for j in nb])
    deg = min(len(nb) - 1, 3)
    V = np.vander(t / scale, deg + 1)
    coef, *_ = np.linalg.lstsq(V, X, rcond=None)
    return float(np.linalg.norm(centres[i] - coef[-1]))  # the fit at t = t_i (the constant term)


def _sfm_track_smoother(i: int, recs: list[FrameRecord], sfm_c: dict, uav_c: dict, threshold_m: float) -> bool:
    """A positioning glitch: the UAV track jumps here by more than half the inlier threshold (beyond its
    own noise) while the SfM track stays within it. Otherwise — both smooth (a run of mis-registered
    images moved together) or both jumping (a gap, a ring change) — the UAV pose is trusted."""
    d_sfm, d_uav = track_deviation(i, recs, sfm_c), track_deviation(i, recs, uav_c)
    return d_sfm is not None and d_uav is not None and d_uav > 0.5 * threshold_m and d_sfm < 0.5 * threshold_m


def _positioning(recs: list[FrameRecord]) -> str:
    counts: dict[str, int] = {}
    for r in recs:
        if r.pose is not None:
            counts[r.pose.source] = counts.get(r.pose.source, 0) + 1
    return max(counts, key=lambda k: counts[k]) if counts else "unknown"


def centre_errors(result: FusionResult, truth_frames: dict[str, np.ndarray]) -> np.ndarray:
    """Distances (N,) between fused camera centres and true ones (``truth_frames``: file → T_world_cam)."""
    out = [np.linalg.norm(f.T_world_cam[:3, 3] - truth_frames[f.file][:3, 3]) for f in result.frames if f.file in truth_frames]
    return np.asarray(out, float)


def read_truth_frames(session_dir: Path) -> dict[str, np.ndarray]:
    """``truth/frames.jsonl`` of a simulated session: file → true T_world_cam (4, 4)."""
    from n3dr.session import read_jsonl

    return {d["file"]: np.asarray(d["T_world_cam"], float) for d in read_jsonl(Path(session_dir) / "truth" / "frames.jsonl").records}

