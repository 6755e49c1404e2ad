"""Everything that touches pycolmap (the only module of n3dr that imports it).

Three groups of functions:

* **worker jobs** (run in the pool's processes, ``num_threads=1`` everywhere):
  :func:`extract_features` (decode → check → preprocess → SIFT → ``.npz``) and
  :func:`match_image` (brute-force SIFT matching + two-view verification → ``.pkl``);
* **the owner** (:class:`LiveModel`, one per pipeline, in its own process): holds the
  COLMAP database and the live reconstruction, writes features/matches/priors into the
  database, registers new images (PnP, triangulation, local BA), bootstraps from the two
  offset front images, aligns the model to the UAV positions (Sim3), runs global
  refinement as the model grows, re-solves from scratch only when the model breaks,
  and writes each merge (``model/``, ``points.ply``, ``cameras.json``);
* **offline helpers**: :func:`solve_from_scratch` (the baseline and the fallback),
  :func:`read_model_summary`.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import pickle
import shutil
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pycolmap

from n3dr.errors import InputError
from n3dr.nearrt.config import PreprocessConfig, SfmConfig
from n3dr.nearrt.jobs import (
    CameraSpec,
    ExtractJob,
    FeatureResult,
    ImageItem,
    MatchJob,
    MatchResult,
    MergeReport,
    RegisterReport,
)
from n3dr.nearrt.matching import match_descriptors
from n3dr.nearrt.preprocess import apply_chain, image_quality_problem, to_gray

log = logging.getLogger(__name__)

with contextlib.suppress(Exception):  # keep COLMAP's glog chatter out of the terminal
    pycolmap.logging.minloglevel = 2  # type: ignore[attr-defined]


# ----------------------------------------------------------------------------- worker side

_EXTRACTORS: dict[tuple[Any, ...], Any] = {}


def _extractor(max_image_size_px: int, max_num_features: int, first_octave: int, peak_threshold: float) -> Any:
    key = (max_image_size_px, max_num_features, first_octave, peak_threshold)
    ex = _EXTRACTORS.get(key)
    if ex is None:
        opts = pycolmap.FeatureExtractionOptions()
        opts.num_threads = 1
        opts.use_gpu = False
        opts.max_image_size = int(max_image_size_px)
        opts.sift.max_num_features = int(max_num_features)
        opts.sift.first_octave = int(first_octave)
        opts.sift.peak_threshold = float(peak_threshold)
        ex = pycolmap.FeatureExtractor.create(opts, pycolmap.Device.cpu)
        _EXTRACTORS[key] = ex
    return ex


def read_image_file(path: str | os.PathLike[str]) -> np.ndarray:
    """Decode an image file to uint8 (H, W) or (H, W, 3) BGR; :class:`InputError` if unreadable."""
    p = Path(path)
    try:
        data = np.fromfile(p, dtype=np.uint8)
    except OSError as e:
        raise InputError(f"cannot read {p}: {e.strerror or e}") from None
    img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if img is None:
        raise InputError(f"{p.name} is not a readable image")
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    if img.ndim == 3 and img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2BGR)
    if img.dtype != np.uint8 or img.ndim not in (2, 3):
        raise InputError(f"{p.name}: unsupported pixel format {img.dtype} {img.shape}")
    return img


def extract_features(job: ExtractJob) -> FeatureResult:
    """Worker job: decode, reject bad images, preprocess, SIFT; features go to ``job.feature_path``.

    Never raises on bad input: the reason comes back in ``FeatureResult.skip_reason``.
    """
    t0 = time.perf_counter()
    s = job.settings

    def skipped(reason: str, w: int = 0, h: int = 0, digest: str = "") -> FeatureResult:
        return FeatureResult(job.key, None, 0, w, h, digest, reason, time.perf_counter() - t0)

    try:
        img = read_image_file(job.image_path)
    except InputError as e:
        return skipped(f"unreadable: {e.message}")
    h, w = img.shape[:2]
    digest = hashlib.blake2b(img.tobytes(), digest_size=16).hexdigest() + f"-{w}x{h}"
    if min(h, w) < 16:
        return skipped(f"image too small ({w}x{h})", w, h, digest)
    problem = image_quality_problem(to_gray(img), blank_std_max=s.blank_std_max, black_mean_max=s.black_mean_max)
    if problem:
        return skipped(problem, w, h, digest)
    pre = apply_chain(img, PreprocessConfig(**s.preprocess))
    gray = np.ascontiguousarray(to_gray(pre))
    kp, desc = _extractor(s.max_image_size_px, s.max_num_features, s.first_octave, s.peak_threshold).extract_from_uint8_array(gray)
    kpm = np.ascontiguousarray(pycolmap.keypoints_to_matrix(kp), dtype=np.float32)
    d = np.ascontiguousarray(desc.data, dtype=np.uint8)
    if len(kpm) > s.max_num_features:
        # SIFT's own limit is not applied on this path (2393 features seen on 324x244
        # frames with a 1024 limit): keep the largest-scale ones, as COLMAP does.
        keep = np.sort(np.argsort(-kpm[:, 2], kind="stable")[: s.max_num_features])
        kpm, d = np.ascontiguousarray(kpm[keep]), np.ascontiguousarray(d[keep])
    if len(kpm) < s.min_features:
        return skipped(f"featureless: {len(kpm)} SIFT features < {s.min_features}", w, h, digest)
    out = Path(job.feature_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp.npz")
    np.savez(tmp, keypoints=kpm, descriptors=d, size=np.array([w, h]))
    os.replace(tmp, out)
    return FeatureResult(job.key, str(out), len(kpm), w, h, digest, None, time.perf_counter() - t0)


def _load_features(path: str) -> tuple[np.ndarray, np.ndarray]:
    with np.load(path) as z:
        return np.ascontiguousarray(z["keypoints"]), np.ascontiguousarray(z["descriptors"])


def _camera(spec: CameraSpec, camera_id: int = 0) -> Any:
    cam = pycolmap.Camera.create_from_model_name(camera_id, spec.model, 1.0, spec.width, spec.height)
    cam.params = np.asarray(spec.params, dtype=np.float64)
    cam.has_prior_focal_length = spec.known
    return cam


def match_image(job: MatchJob) -> MatchResult:
    """Worker job: match the new image against ``job.others`` and verify each pair.

    Writes ``[(other_key, new_key, matches (M, 2) uint32, TwoViewGeometry), ...]`` to
    ``job.out_path`` (pickle); only pairs with at least ``min_inliers`` verified matches.
    """
    t0 = time.perf_counter()
    kp_new, d_new = _load_features(job.feature_path)
    cam_new = _camera(job.camera)
    tvo = pycolmap.TwoViewGeometryOptions()
    tvo.min_num_inliers = int(job.settings.min_inliers)
    tvo.ransac.max_error = float(job.settings.max_error_px)
    pairs: list[tuple[str, str, np.ndarray, Any]] = []
    for other_key, other_path, other_cam in job.others:
        try:
            kp_o, d_o = _load_features(other_path)
        except (OSError, ValueError, KeyError):
            continue
        matches = match_descriptors(d_o, d_new)
        if len(matches) < job.settings.min_inliers:
            continue
        tvg = pycolmap.estimate_two_view_geometry(
            _camera(other_cam), kp_o[:, :2].astype(np.float64), cam_new, kp_new[:, :2].astype(np.float64),
            np.ascontiguousarray(matches, dtype=np.uint32), tvo,
        )
        if len(tvg.inlier_matches) < job.settings.min_inliers:
            continue
        pairs.append((other_key, job.key, np.asarray(matches, dtype=np.uint32), tvg))
    out = Path(job.out_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    with open(tmp, "wb") as f:
        pickle.dump(pairs, f, protocol=pickle.HIGHEST_PROTOCOL)
    os.replace(tmp, out)
    return MatchResult(job.key, str(out), len(job.others), len(pairs), time.perf_counter() - t0)


# ----------------------------------------------------------------------------- options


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
    o.mapper.num_threads = 1
    o.mapper.init_min_num_inliers = int(cfg.init_min_num_inliers)
    o.mapper.init_min_tri_angle = float(cfg.init_min_tri_angle_deg)
    o.mapper.abs_pose_min_num_inliers = int(cfg.abs_pose_min_num_inliers)
    o.mapper.abs_pose_refine_focal_length = refine_intrinsics
    o.mapper.abs_pose_refine_extra_params = refine_intrinsics
    return o


def _ransac(max_error: float) -> Any:
    r = pycolmap.RANSACOptions()
    r.max_error = float(max_error)
    return r


# ----------------------------------------------------------------------------- outputs


def _T_world_cam(image: Any) -> np.ndarray:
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
) -> None:
    """Write ``out_dir/model/`` (COLMAP binary), ``points.ply`` and ``cameras.json``.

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
    ply_tmp = out_dir / ".points.tmp.ply"
    rec.export_PLY(str(ply_tmp))
    os.replace(ply_tmp, out_dir / "points.ply")
    cams = []
    for iid in sorted(rec.reg_image_ids()):
        im = rec.image(iid)
        T = _T_world_cam(im)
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
    centres = {rec.image(i).name: _T_world_cam(rec.image(i))[:3, 3] for i in rec.reg_image_ids()}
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


# ----------------------------------------------------------------------------- the owner


class LiveModel:
    """The single owner of the COLMAP database and of the live reconstruction.

    All state needed to resume is on disk under ``work_dir``: ``database.db``,
    ``images.jsonl`` (UAV of each image) and ``live/`` (the model of the last merge).
    A new ``LiveModel`` on the same folder (after the owner process died) picks up there.
    """

    def __init__(self, work_dir: str | os.PathLike[str], image_root: str | os.PathLike[str], cfg: SfmConfig) -> None:
        self.work_dir = Path(work_dir)
        self.work_dir.mkdir(parents=True, exist_ok=True)
        self.image_root = Path(image_root)
        self.cfg = cfg
        self.db_path = self.work_dir / "database.db"
        self.db = pycolmap.Database.open(str(self.db_path))
        self.rec: Any | None = None
        self._cam_ids: dict[tuple[Any, ...], int] = {}
        self._rig_of_cam: dict[int, int] = {}
        self._known_intrinsics = True
        self.id_of: dict[str, int] = {}
        self.uav_of: dict[str, int] = {}
        self.prior_of: dict[str, np.ndarray] = {}
        self.order: list[str] = []
        self.pending: dict[int, int] = {}
        self.given_up: set[int] = set()
        self.ready: set[int] = set()
        self._cache: Any | None = None
        self._cache_dirty = True
        self._global_num_reg = 0
        self._resolved_at = 0
        self._requeued_at = 0
        self._auto_init_at = 0
        self._merges = 0
        self._restore()

    # -- persistence
    def _restore(self) -> None:
        idx = self.work_dir / "images.jsonl"
        if idx.exists():
            for line in idx.read_text().splitlines():
                try:
                    d = json.loads(line)
                except ValueError:
                    continue
                self.uav_of[d["key"]] = int(d["uav"])
                if d.get("prior_m") is not None:
                    self.prior_of[d["key"]] = np.asarray(d["prior_m"], dtype=float)
                if not d.get("known", True):
                    self._known_intrinsics = False
        for im in self.db.read_all_images():
            self.id_of[im.name] = im.image_id
            self.order.append(im.name)
        for cam in self.db.read_all_cameras():
            spec_key = ("restored", cam.camera_id)
            self._cam_ids[spec_key] = cam.camera_id
        for rig in self.db.read_all_rigs():
            for sid in rig.sensor_ids():
                self._rig_of_cam[sid.id] = rig.rig_id
        live = self.work_dir / "live"
        if (live / "images.bin").exists():
            self.rec = pycolmap.Reconstruction(str(live))
        registered = set(self.rec.reg_image_ids()) if self.rec is not None else set()
        for iid in self.id_of.values():
            if iid not in registered and self.db.exists_keypoints(iid):
                self.pending[iid] = 0
                self.ready.add(iid)

    def _camera_id(self, spec: CameraSpec) -> int:
        key = spec.key()
        cid = self._cam_ids.get(key)
        if cid is None:
            for cam in self.db.read_all_cameras():  # restored owner: find the same camera
                if cam.model.name == spec.model and cam.width == spec.width and np.allclose(cam.params, spec.params):
                    cid = cam.camera_id
                    break
        if cid is None:
            cid = self.db.write_camera(_camera(spec))
            rig = pycolmap.Rig()
            rig.add_ref_sensor(pycolmap.sensor_t(pycolmap.SensorType.CAMERA, cid))
            self._rig_of_cam[cid] = self.db.write_rig(rig)
        self._cam_ids[key] = cid
        if not spec.known:
            self._known_intrinsics = False
        return cid

    # -- ingestion
    def add_image(self, item: ImageItem) -> int:
        """Write an image (camera, frame, keypoints, descriptors, prior) into the database. Idempotent."""
        iid = self.id_of.get(item.key)
        if iid is None:
            cid = self._camera_id(item.camera)
            image = pycolmap.Image(name=item.key, camera_id=cid)
            iid = self.db.write_image(image)
            data_id = pycolmap.data_t(pycolmap.sensor_t(pycolmap.SensorType.CAMERA, cid), iid)
            frame = pycolmap.Frame()
            frame.rig_id = self._rig_of_cam[cid]
            frame.add_data_id(data_id)
            self.db.write_frame(frame)
            if item.prior_m is not None and self.cfg.use_pose_priors:
                pp = pycolmap.PosePrior()
                pp.corr_data_id = data_id
                pp.position = np.asarray(item.prior_m, dtype=np.float64)
                pp.position_covariance = np.eye(3) * self.cfg.prior_std_m**2
                pp.coordinate_system = pycolmap.PosePriorCoordinateSystem.CARTESIAN
                self.db.write_pose_prior(pp)
            self.id_of[item.key] = iid
            self.order.append(item.key)
            with open(self.work_dir / "images.jsonl", "a") as f:
                f.write(json.dumps({"key": item.key, "uav": item.uav, "prior_m": list(item.prior_m) if item.prior_m else None, "known": item.camera.known}) + "\n")
        self.uav_of[item.key] = item.uav
        if item.prior_m is not None and self.cfg.use_pose_priors:
            self.prior_of[item.key] = np.asarray(item.prior_m, dtype=float)
        if not item.camera.known:
            self._known_intrinsics = False
        if not self.db.exists_keypoints(iid):
            kp, d = _load_features(item.feature_path)
            self.db.write_keypoints(iid, kp)
            self.db.write_descriptors(iid, pycolmap.FeatureDescriptors(pycolmap.FeatureExtractorType.SIFT, d))
        if self.rec is None or not self.rec.exists_image(iid) or not self.rec.image(iid).has_pose:
            self.pending.setdefault(iid, 0)
        self._cache_dirty = True
        return iid

    def add_matches(self, path: str | None, key: str | None = None) -> int:
        """Write the verified pairs of a match job's file into the database; returns pairs written.

        ``key`` (the new image of the match job) becomes ready for registration; images
        are only tried once their matches are in.
        """
        if key is not None and key in self.id_of:
            self.ready.add(self.id_of[key])
        if path is None:
            return 0
        with open(path, "rb") as f:
            pairs = pickle.load(f)
        n = 0
        for key1, key2, matches, tvg in pairs:
            i1, i2 = self.id_of.get(key1), self.id_of.get(key2)
            if i1 is None or i2 is None or i1 == i2 or self.db.exists_matches(i1, i2):
                continue
            self.db.write_matches(i1, i2, matches)
            self.db.write_two_view_geometry(i1, i2, tvg)
            n += 1
        if n:
            self._cache_dirty = True
        return n

    # -- mapping
    def _opts(self) -> Any:
        # Unknown intrinsics are refined only once the model has enough views: a two-view
        # BA that refines focal and distortion drifts to bogus values (observed on fox).
        unknown = (not self._known_intrinsics) and self._num_reg() >= 10
        refine = unknown or self.cfg.refine_known_intrinsics
        return pipeline_options(self.cfg, refine_intrinsics=refine, use_priors=bool(self.prior_of))

    def _mapper(self) -> Any:
        if self._cache is None or self._cache_dirty:
            co = pycolmap.DatabaseCacheOptions()
            co.min_num_matches = int(self.cfg.verify_min_inliers)
            self._cache = pycolmap.DatabaseCache.create(self.db, co)
            self._cache_dirty = False
        return pycolmap.IncrementalMapper(self._cache)

    def _preferred_pair(self) -> tuple[int, int] | None:
        """The first ("front") images of the two UAVs, when two UAVs have images."""
        firsts: dict[int, int] = {}
        for name in self.order:
            u = self.uav_of.get(name, 0)
            if u not in firsts and self.id_of[name] in self.pending and self.id_of[name] in self.ready:
                firsts[u] = self.id_of[name]
        if len(firsts) >= 2:
            a, b = sorted(firsts)[:2]
            return firsts[a], firsts[b]
        return None

    def _bootstrap(self, mapper: Any, opts: Any) -> bool:
        mopts = opts.get_mapper()
        rec = pycolmap.Reconstruction()
        mapper.begin_reconstruction(rec)
        init = None
        pair = self._preferred_pair()
        if pair is not None and all(self._cache.exists_image(i) for i in pair):
            mopts.init_min_tri_angle = float(self.cfg.init_min_tri_angle_deg)
            try:  # the two front images may not overlap (UAVs starting apart): fall back
                rel = mapper.estimate_initial_two_view_geometry(mopts, pair[0], pair[1])
            except (IndexError, KeyError, ValueError, RuntimeError):
                rel = None
            if rel is not None:
                init = (pair, rel)
        mopts.init_min_tri_angle = float(self.cfg.init_auto_min_tri_angle_deg)
        if init is None:
            init = self._first_image_pair(mapper, mopts)
        n_ready = len([i for i in self.pending if i in self.ready])
        if init is None and n_ready >= 2 * max(self._auto_init_at, 4):
            # COLMAP's exhaustive search tries many pairs: only as the images double
            self._auto_init_at = n_ready
            found = mapper.find_initial_image_pair(mopts, -1, -1)
            if found is not None:
                init = found
        if init is None:
            mapper.end_reconstruction(True)
            return False
        (i1, i2), rel = init
        mapper.register_initial_image_pair(mopts, i1, i2, rel)
        tri = opts.get_triangulation()
        mapper.triangulate_image(tri, i1)
        mapper.triangulate_image(tri, i2)
        mapper.adjust_global_bundle(mopts, opts.get_global_bundle_adjustment())
        mapper.filter_points(mopts)
        mapper.filter_frames(mopts)
        if rec.num_reg_images() == 0 or rec.num_points3D() == 0:
            mapper.end_reconstruction(True)
            return False
        for i in (i1, i2):
            self.pending.pop(i, None)
            rec.extract_colors_for_image(i, str(self.image_root))
        self.rec = rec
        return True

    def _first_image_pair(self, mapper: Any, mopts: Any) -> tuple[tuple[int, int], Any] | None:
        """The first image of a UAV with one of its later images: the widest baseline first."""
        graph = self._cache.correspondence_graph
        by_uav: dict[int, list[int]] = {}
        for name in self.order:
            iid = self.id_of[name]
            if iid in self.pending and iid in self.ready and self._cache.exists_image(iid):
                by_uav.setdefault(self.uav_of.get(name, 0), []).append(iid)
        for ids in sorted(by_uav.values(), key=len, reverse=True):
            first = ids[0]
            tried = 0
            for other in reversed(ids[1:]):
                if graph.num_matches_between_images(first, other) < mopts.init_min_num_inliers:
                    continue
                tried += 1
                try:
                    rel = mapper.estimate_initial_two_view_geometry(mopts, first, other)
                except (IndexError, KeyError, ValueError, RuntimeError):
                    rel = None
                if rel is not None:
                    return (first, other), rel
                if tried >= 6:
                    break
        return None

    def register(self) -> RegisterReport:
        """Register every pending image that can be: PnP, triangulation, local BA."""
        t0 = time.perf_counter()
        if self.given_up and self._num_reg() >= self._requeued_at + self.cfg.requeue_after_new_images:
            # the model has grown since these failed: they may see it now (UAVs meeting again)
            for i in self.given_up:
                self.pending[i] = 0
            self.given_up.clear()
            self._requeued_at = self._num_reg()
        todo = {i for i in self.pending if i in self.ready}
        attempted = tuple(self._name(i) for i in todo)
        if not todo:
            return RegisterReport((), (), (), False, self._num_reg(), 0.0)
        opts = self._opts()
        mopts = opts.get_mapper()
        tri = opts.get_triangulation()
        mapper = self._mapper()
        registered: list[int] = []
        bootstrapped = False
        if self.rec is None or self.rec.num_reg_images() == 0:
            if not self._bootstrap(mapper, opts):  # no model yet: not a failure of the images
                return RegisterReport(attempted, (), (), False, 0, time.perf_counter() - t0)
            bootstrapped = True
            registered.extend(i for i in self.rec.reg_image_ids())
        else:
            mapper.begin_reconstruction(self.rec)
        rec = self.rec
        local_ba = opts.get_local_bundle_adjustment()
        failed: set[int] = set()
        while True:
            candidates = [
                i for i in mapper.find_next_images(mopts, False) if i in self.pending and i in self.ready and i not in failed
            ]
            if not candidates:
                break
            progress = False
            for iid in candidates:
                if mapper.register_next_image(mopts, iid):
                    mapper.triangulate_image(tri, iid)
                    mapper.iterative_local_refinement(
                        opts.ba_local_max_refinements, opts.ba_local_max_refinement_change, mopts, local_ba, tri, iid
                    )
                    rec.extract_colors_for_image(iid, str(self.image_root))
                    self.pending.pop(iid, None)
                    registered.append(iid)
                    progress = True
                    if self.needs_global_refinement() and rec.num_reg_images() <= self.cfg.inline_global_max_images:
                        opts = self._opts()  # intrinsics may now be refined
                        mopts = opts.get_mapper()
                        self._global_refinement(mapper, opts)
                    break
                failed.add(iid)
            if not progress:
                break
        mapper.end_reconstruction(False)
        unreg = {i for i in todo if i in self.pending}
        given_up = self._count_failures(unreg)
        return RegisterReport(
            attempted, tuple(self._name(i) for i in registered), given_up, bootstrapped, self._num_reg(), time.perf_counter() - t0
        )

    def _count_failures(self, ids: set[int]) -> tuple[str, ...]:
        out = []
        for i in ids:
            self.pending[i] = self.pending.get(i, 0) + 1
            if self.pending[i] >= self.cfg.max_reg_trials:
                self.pending.pop(i)
                self.given_up.add(i)
                out.append(self._name(i))
        return tuple(out)

    def refine_global(self) -> float:
        """Retriangulate + iterative global BA (kept in the world frame); returns seconds."""
        if self.rec is None or self.rec.num_reg_images() < 3:
            return 0.0
        t0 = time.perf_counter()
        mapper = self._mapper()
        mapper.begin_reconstruction(self.rec)
        self._global_refinement(mapper, self._opts())
        mapper.end_reconstruction(False)
        self._align()
        return time.perf_counter() - t0

    def _global_refinement(self, mapper: Any, opts: Any) -> None:
        mopts = opts.get_mapper()
        mopts.ba_global_ignore_redundant_points3D = True
        opts.ba_global_max_num_iterations = int(self.cfg.global_ba_max_iterations)
        mapper.iterative_global_refinement(
            int(self.cfg.global_ba_max_refinements), opts.ba_global_max_refinement_change, mopts,
            opts.get_global_bundle_adjustment(), opts.get_triangulation(), False,
        )
        mapper.filter_frames(mopts)
        self._global_num_reg = self.rec.num_reg_images()

    def _num_reg(self) -> int:
        return 0 if self.rec is None else int(self.rec.num_reg_images())

    def _name(self, iid: int) -> str:
        if self.rec is not None and self.rec.exists_image(iid):
            return self.rec.image(iid).name
        return self.db.read_image(iid).name

    def _align(self) -> tuple[str, float | None]:
        """Sim3-align the live model to the UAV position priors; returns (frame, median error m)."""
        if self.rec is None:
            return "none", None
        names, locs = [], []
        for iid in self.rec.reg_image_ids():
            n = self.rec.image(iid).name
            if n in self.prior_of:
                names.append(n)
                locs.append(self.prior_of[n])
        if len(names) < 3:
            return "none", None
        locs_a = np.asarray(locs, dtype=np.float64)
        if np.linalg.matrix_rank(locs_a - locs_a.mean(0), tol=1e-6) < 2:
            return "none", None
        sim = pycolmap.align_reconstruction_to_locations(
            self.rec, names, locs_a, 3, _ransac(max(3.0 * self.cfg.prior_std_m, 0.02))
        )
        if sim is None:
            return "none", None
        self.rec.transform(sim)
        centres = np.array([_T_world_cam(self.rec.find_image_with_name(n))[:3, 3] for n in names])
        return "priors", float(np.median(np.linalg.norm(centres - locs_a, axis=1)))

    def _broken(self, prior_err: float | None) -> str | None:
        """Why the live model counts as broken (so a from-scratch solve may help), or None.

        A re-solve is only tried again once the database has grown by half since the last
        one: images that a full solve could not register either are not a reason to loop.
        """
        n_in = len(self.id_of)
        if n_in < 1.5 * max(self._resolved_at, 1) and self._resolved_at > 0:
            return None
        if n_in >= 12 and self._num_reg() < self.cfg.break_min_registered_ratio * n_in:
            return f"only {self._num_reg()} of {n_in} images registered"
        if prior_err is not None and prior_err > self.cfg.break_max_prior_error_m:
            return f"median camera-to-prior distance {prior_err:.2f} m"
        return None

    def resolve_from_scratch(self) -> float:
        """Replace the live model by a from-scratch incremental mapping of the whole database."""
        out = self.work_dir / "scratch"
        shutil.rmtree(out, ignore_errors=True)
        refine = (not self._known_intrinsics) or self.cfg.refine_known_intrinsics
        self._resolved_at = len(self.id_of)
        rec, dt = solve_from_scratch(
            self.db_path, self.image_root, out, self.cfg, refine_intrinsics=refine, use_priors=bool(self.prior_of)
        )
        if rec is not None and rec.num_reg_images() >= max(3, self._num_reg()):
            self.rec = rec
            reg = set(rec.reg_image_ids())
            self.pending = {i: 0 for i in self.id_of.values() if i not in reg and i not in self.given_up}
            self._global_num_reg = rec.num_reg_images()
        return dt

    def merge(self, iteration: int, out_dir: str) -> MergeReport:
        """Align, check, (re-solve if broken), and write ``out_dir`` for this merge."""
        t0 = time.perf_counter()
        self._merges += 1
        for i in self.given_up:  # the model has grown since: give them another chance
            self.pending[i] = 0
        self.given_up.clear()
        frame, err = self._align()
        reason = self._broken(err) if self.rec is not None else (
            f"no model after {len(self.id_of)} images" if len(self.id_of) >= 12 else None
        )
        resolved = False
        if reason is not None:
            self.resolve_from_scratch()
            resolved = True
            frame, err = self._align()
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        reg_names: tuple[str, ...] = ()
        if self.rec is not None and self.rec.num_reg_images() > 0:
            write_model_outputs(
                self.rec, out, uav_of=self.uav_of, prior_of=self.prior_of,
                frame="world" if frame == "priors" else "sfm", extra={"iteration": iteration},
            )
            live_tmp = self.work_dir / ".live.tmp"
            shutil.rmtree(live_tmp, ignore_errors=True)
            live_tmp.mkdir()
            self.rec.write(str(live_tmp))
            shutil.rmtree(self.work_dir / "live", ignore_errors=True)
            os.replace(live_tmp, self.work_dir / "live")
            reg_names = tuple(self.rec.image(i).name for i in self.rec.reg_image_ids())
        n_pts = 0 if self.rec is None else int(self.rec.num_points3D())
        mre = float(self.rec.compute_mean_reprojection_error()) if n_pts else float("nan")
        return MergeReport(
            iteration, str(out), len(self.id_of), self._num_reg(), n_pts, mre, frame, err, resolved,
            reason or "", time.perf_counter() - t0, reg_names,
        )

    def finalize(self, out_dir: str) -> MergeReport:
        """End of capture: retry every unregistered image, global refinement, write ``out_dir``."""
        for i in self.given_up:
            self.pending[i] = 0
        self.given_up.clear()
        self.ready.update(self.pending)
        self.register()
        self.refine_global()
        if self.pending:
            self.register()
        return self.merge(-1, out_dir)

    def unregistered(self) -> list[str]:
        """Names of ingested images that are not in the model."""
        reg = set(self.rec.reg_image_ids()) if self.rec is not None else set()
        return [n for n, i in self.id_of.items() if i not in reg]

    def needs_global_refinement(self) -> bool:
        n = self._num_reg()
        return n >= 3 and n >= self.cfg.global_refine_growth * max(self._global_num_reg, 1)

    def close(self) -> None:
        self.db.close()


# ----------------------------------------------------------------------------- owner process entry points

_OWNER: LiveModel | None = None


def owner_init(work_dir: str, image_root: str, cfg_json: dict[str, Any]) -> None:
    """Process-pool initializer of the owner process."""
    global _OWNER
    _OWNER = LiveModel(work_dir, image_root, SfmConfig(**cfg_json))


def owner_call(method: str, *args: Any) -> Any:
    """Run ``LiveModel.<method>(*args)`` in the owner process."""
    if _OWNER is None:
        raise RuntimeError("owner process not initialised")
    return getattr(_OWNER, method)(*args)
