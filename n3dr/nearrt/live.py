"""The owner of the near-RT SfM: the COLMAP database and the live reconstruction.

:class:`LiveModel` (one per pipeline, in its own process) writes features, matches and
priors into the database, registers new images (PnP, triangulation, local BA), bootstraps
from the two offset front images (or any wide verified pair), aligns the model to the UAV
positions at every merge (:mod:`~n3dr.nearrt.align`), adopts the refiner's BA results
(:mod:`~n3dr.nearrt.refine`), asks for a re-solve from scratch when the model breaks and adopts
it if it fits (:mod:`~n3dr.nearrt.resolve`; solved off the owner), and writes
each merge (``model/``, ``points.ply``, ``cameras.json``). :func:`owner_init` and
:func:`owner_call` are the owner process's entry points.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import pickle
import shutil
import time
from pathlib import Path
from typing import Any

import numpy as np
import pycolmap

from n3dr.nearrt.align import align_to_priors
from n3dr.nearrt.bootstrap import BootstrapMixin
from n3dr.nearrt.colmap import camera_from_spec, pipeline_options, write_model_outputs
from n3dr.nearrt.config import SfmConfig
from n3dr.nearrt.features import load_features, load_in_roi
from n3dr.nearrt.jobs import CameraSpec, ImageItem, MergeReport, RegisterReport
from n3dr.nearrt.objectcloud import ObjectCloud, model_points, object_cloud
from n3dr.nearrt.resolve import ResolveMixin


class LiveModel(BootstrapMixin, ResolveMixin):
    """The single owner of the COLMAP database and of the live reconstruction.

    All state needed to resume is on disk under ``work_dir``: ``database.db``,
    ``images.jsonl`` (UAV of each image) and ``live/`` (the model of the last merge).
    A new ``LiveModel`` on the same folder (after the owner process died) picks up there.
    """

    def __init__(self, work_dir: str | os.PathLike[str], image_root: str | os.PathLike[str], cfg: SfmConfig,
                 object_box: tuple[Any, Any] | None = None) -> None:
        self.work_dir = Path(work_dir)
        self.object_box = None if object_box is None else (np.asarray(object_box[0], float), np.asarray(object_box[1], float))
        self.in_roi: dict[int, np.ndarray] = {}
        """Image id → per-keypoint "inside the object's ROI" flags (images that had a ROI)."""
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
        self.source_of: dict[str, str | None] = {}
        """Position source of each image's prior (sets the broken-model threshold)."""
        self.order: list[str] = []
        self.pending: dict[int, int] = {}
        self.given_up: set[int] = set()
        self.ready: set[int] = set()
        self.fresh: set[int] = set()
        """Pending images not tried yet (registered first, whatever the time budget)."""
        self._cache: Any | None = None
        self._cache_dirty = True
        self._global_num_reg = 0
        self._init_resolve()
        self._requeued_at = 0
        self._auto_init_at = 0
        self._merges = 0
        self._generation = 0
        """Bumped whenever ``rec`` is replaced (bootstrap, re-solve): a snapshot of an older
        model is not adopted."""
        self._snapshot: tuple[int, int] | None = None
        """(generation, number of registered images) of the snapshot being refined."""
        self._sims_since_snapshot: list[Any] = []
        self._pair_inliers: dict[tuple[int, int], int] = {}
        """(smaller id, larger id) → verified inliers of every pair in the database."""
        self._init_tried: set[tuple[int, int]] = set()
        self._init_tried_angle: set[tuple[tuple[int, int], float]] = set()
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
                    self.source_of[d["key"]] = d.get("source")
                if not d.get("known", True):
                    self._known_intrinsics = False
        for im in self.db.read_all_images():
            self.id_of[im.name] = im.image_id
            self.order.append(im.name)
            feat = self.work_dir / "features" / (im.name + ".npz")
            with contextlib.suppress(OSError, ValueError, KeyError):
                flags = load_in_roi(str(feat)) if feat.exists() else None
                if flags is not None:
                    self.in_roi[im.image_id] = flags
        for cam in self.db.read_all_cameras():
            spec_key = ("restored", cam.camera_id)
            self._cam_ids[spec_key] = cam.camera_id
        for rig in self.db.read_all_rigs():
            for sid in rig.sensor_ids():
                self._rig_of_cam[sid.id] = rig.rig_id
        with contextlib.suppress(Exception):  # bootstrap candidates of a restarted owner
            pair_ids, n_inliers = self.db.read_two_view_geometry_num_inliers()
            for pid, n in zip(pair_ids, n_inliers, strict=False):
                a, b = pycolmap.pair_id_to_image_pair(pid)
                self._pair_inliers[(min(a, b), max(a, b))] = int(n)
        live = self.work_dir / "live"
        if (live / "images.bin").exists():
            self.rec = pycolmap.Reconstruction(str(live))
        registered = set(self.rec.reg_image_ids()) if self.rec is not None else set()
        for iid in self.id_of.values():
            if iid not in registered and self.db.exists_keypoints(iid):
                self.pending[iid] = 0
                self.ready.add(iid)
                self.fresh.add(iid)

    def _camera_id(self, spec: CameraSpec) -> int:
        key = spec.key()
        cid = self._cam_ids.get(key)
        if cid is None:
            for cam in self.db.read_all_cameras():  # restored owner: find the same camera
                if cam.model.name == spec.model and cam.width == spec.width and np.allclose(cam.params, spec.params):
                    cid = cam.camera_id
                    break
        if cid is None:
            cid = self.db.write_camera(camera_from_spec(spec))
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
                pp.position_covariance = np.eye(3) * self.cfg.prior_std_for(item.prior_source) ** 2
                pp.coordinate_system = pycolmap.PosePriorCoordinateSystem.CARTESIAN
                self.db.write_pose_prior(pp)
            self.id_of[item.key] = iid
            self.order.append(item.key)
            with open(self.work_dir / "images.jsonl", "a") as f:
                f.write(json.dumps({"key": item.key, "uav": item.uav, "prior_m": list(item.prior_m) if item.prior_m else None,
                                    "source": item.prior_source, "known": item.camera.known}) + "\n")
        self.uav_of[item.key] = item.uav
        if item.prior_m is not None and self.cfg.use_pose_priors:
            self.prior_of[item.key] = np.asarray(item.prior_m, dtype=float)
            self.source_of[item.key] = item.prior_source
        if not item.camera.known:
            self._known_intrinsics = False
        flags = load_in_roi(item.feature_path)
        if flags is not None:
            self.in_roi[iid] = flags
        if not self.db.exists_keypoints(iid):
            kp, d = load_features(item.feature_path)
            self.db.write_keypoints(iid, kp)
            self.db.write_descriptors(iid, pycolmap.FeatureDescriptors(pycolmap.FeatureExtractorType.SIFT, d))
        if self.rec is None or not self.rec.exists_image(iid) or not self.rec.image(iid).has_pose:
            self.pending.setdefault(iid, 0)
        self._cache_dirty = True
        return iid

    def add_matches(self, path: str | list[str] | None, key: str | None = None) -> int:
        """Write the verified pairs of a match job's file (or of every part's file, a list) into the
        database; returns pairs written.

        ``key`` (the new image of the match job) becomes ready for registration; images
        are only tried once their matches are in.
        """
        if key is not None and key in self.id_of:
            self.ready.add(self.id_of[key])
            if self.id_of[key] in self.pending:
                self.fresh.add(self.id_of[key])
        if path is None:
            return 0
        pairs = []
        for one in [path] if isinstance(path, str) else path:
            with open(one, "rb") as f:
                pairs.extend(pickle.load(f))
        n = 0
        for key1, key2, matches, tvg in pairs:
            i1, i2 = self.id_of.get(key1), self.id_of.get(key2)
            if i1 is None or i2 is None or i1 == i2 or self.db.exists_matches(i1, i2):
                continue
            self.db.write_matches(i1, i2, matches)
            self.db.write_two_view_geometry(i1, i2, tvg)
            self._pair_inliers[(min(i1, i2), max(i1, i2))] = len(tvg.inlier_matches)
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

    def register(self, budget_s: float | None = None) -> RegisterReport:
        """Register every pending image that can be: PnP, triangulation, local BA.

        Images that arrived since the last call come first (a merge waits for them); images
        tried before (given up, then requeued as the model grew) only while the call is
        within ``register_budget_s``: when the two UAVs' tracks meet, dozens of early
        images become registrable at once, and registering them all in one call held the
        owner, and the merge queued behind it, for seconds. The rest go on in later calls.
        """
        t0 = time.perf_counter()
        deadline = t0 + (self.cfg.register_budget_s if budget_s is None else budget_s)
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
        deferred: set[int] = set()
        fresh = self.fresh
        while True:
            candidates = [
                i for i in mapper.find_next_images(mopts, False) if i in self.pending and i in self.ready and i not in failed
            ]
            candidates.sort(key=lambda i: i not in fresh)  # stable: COLMAP's order within each group
            if candidates and time.perf_counter() > deadline:
                deferred.update(i for i in candidates if i not in fresh)
                candidates = [i for i in candidates if i in fresh]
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
        self.fresh -= todo
        unreg = {i for i in todo if i in self.pending and i not in deferred}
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

    def refine_global(self, max_time_s: float | None = None, min_new_images: int = 0) -> float:
        """Retriangulate + iterative global BA (kept in the world frame); returns seconds.

        ``max_time_s``: solver time cap of each BA round (default ``global_ba_max_time_s``);
        nothing is done unless ``min_new_images`` were registered since the last one.
        """
        if self.rec is None or self.rec.num_reg_images() < 3:
            return 0.0
        if self._num_reg() - self._global_num_reg < min_new_images:
            return 0.0
        t0 = time.perf_counter()
        mapper = self._mapper()
        mapper.begin_reconstruction(self.rec)
        self._global_refinement(mapper, self._opts(), max_time_s)
        mapper.end_reconstruction(False)
        self._align()
        return time.perf_counter() - t0

    def _global_refinement(self, mapper: Any, opts: Any, max_time_s: float | None = None) -> None:
        mopts = opts.get_mapper()
        mopts.ba_global_ignore_redundant_points3D = True
        opts.ba_global_max_num_iterations = int(self.cfg.global_ba_max_iterations)
        ba = opts.get_global_bundle_adjustment()
        # each BA round is also capped in time: a 300+ image BA on a loaded machine
        # otherwise held the owner (and the images queued behind it) for 10-30 s
        cap = self.cfg.global_ba_max_time_s if max_time_s is None else max_time_s
        ba.ceres.solver_options.max_solver_time_in_seconds = float(cap)
        mapper.iterative_global_refinement(
            int(self.cfg.global_ba_max_refinements), opts.ba_global_max_refinement_change, mopts,
            ba, opts.get_triangulation(), False,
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
        sim, err = align_to_priors(self.rec, self.prior_of, self.cfg.alignment_std_m())
        if sim is None:
            return "none", None
        self._sims_since_snapshot.append(sim)
        return "priors", err

    def merge(self, iteration: int, out_dir: str) -> MergeReport:
        """Align, check (a broken model: ask for a re-solve, ``MergeReport.resolve_requested``), and
        write ``out_dir`` for this merge."""
        t0 = time.perf_counter()
        self._merges += 1
        for i in self.given_up:  # the model has grown since: give them another chance
            self.pending[i] = 0
        self.given_up.clear()
        if (
            self.rec is not None
            and 3 <= self._num_reg() <= self.cfg.inline_global_max_images
            and self._num_reg() > self._global_num_reg
        ):
            self.refine_global()  # a small model: tens of ms, so the merge writes it adjusted
        frame, err = self._align()
        self._live_prior_err = err
        reason = self._break_reason(err)
        requested = False
        if reason is not None and iteration >= 0:  # solved in the refiner process (:mod:`~n3dr.nearrt.resolve`)
            reason, requested = self._request_resolve(reason)
        reason, resolved = self._take_resolve_outcome(reason or "")
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        reg_names: tuple[str, ...] = ()
        obj = None
        if self.rec is not None and self.rec.num_reg_images() > 0:
            obj, cloud = self._object_cloud()
            write_model_outputs(
                self.rec, out, uav_of=self.uav_of, prior_of=self.prior_of,
                frame="world" if frame == "priors" else "sfm", cloud=cloud,
                extra={"iteration": iteration, "points_in_object": obj.points_in_object, "object_points": obj.object_points},
            )
            reg_names = tuple(self.rec.image(i).name for i in self.rec.reg_image_ids())
        n_pts = 0 if self.rec is None else int(self.rec.num_points3D())
        if n_pts:
            self.rec.update_point_3d_errors()  # the stored errors lag behind adopted/aligned points
        mre = float(self.rec.compute_mean_reprojection_error()) if n_pts else float("nan")
        return MergeReport(
            iteration, str(out), len(self.id_of), self._num_reg(), n_pts, mre, frame, err, resolved,
            reason, time.perf_counter() - t0, reg_names,
            obj.points_in_object if obj is not None else (-1 if self.object_box is None else 0),
            obj.object_points if obj is not None else -1, requested,
        )

    def _break_reason(self, prior_err: float | None) -> str | None:
        """Why the model counts as broken (:meth:`_broken`; no model after 12 images), or None."""
        if self.rec is None:
            return f"no model after {len(self.id_of)} images" if len(self.id_of) >= 12 else None
        return self._broken(prior_err)

    def _object_cloud(self) -> tuple[ObjectCloud, tuple[np.ndarray, np.ndarray] | None]:
        """The object's points of the live model (:mod:`~n3dr.nearrt.objectcloud`) and the cloud to export."""
        pts = model_points(self.rec)
        obj = object_cloud(
            pts, self.in_roi if self.cfg.object_roi else {}, self.object_box,
            min_inside=self.cfg.object_track_min_inside, min_inside_fraction=self.cfg.object_track_min_inside_fraction,
            crop_margin_m=self.cfg.object_crop_margin_m if self.cfg.object_roi else None,
        )
        cloud = None if obj.keep is None else (pts.xyz[obj.keep], pts.rgb[obj.keep])
        return obj, cloud

    def snapshot(self, out_dir: str) -> int:
        """Write the live model to ``out_dir`` for the refiner; returns its registered images (0: none)."""
        if self.rec is None or self.rec.num_reg_images() < 3:
            return 0
        out = Path(out_dir)
        shutil.rmtree(out, ignore_errors=True)
        out.mkdir(parents=True)
        self.rec.write(str(out))
        self._snapshot = (self._generation, self._num_reg())
        self._sims_since_snapshot = []
        return self._num_reg()

    def adopt(self, refined_dir: str) -> dict[str, Any]:
        """Copy the refined poses and points of a snapshot back into the live model.

        Images registered and points triangulated after the snapshot keep theirs (the
        next local BAs reconcile them); the Sim3s applied to the live model since the
        snapshot (merge alignments) are applied to the refined model first. A snapshot of
        a model that was replaced in the meantime is dropped.
        """
        t0 = time.perf_counter()
        snap, self._snapshot = self._snapshot, None
        if snap is None or self.rec is None or snap[0] != self._generation:
            return {"adopted": False, "elapsed_s": time.perf_counter() - t0}
        ref = pycolmap.Reconstruction(refined_dir)
        for sim in self._sims_since_snapshot:
            ref.transform(sim)
        n_frames = n_points = 0
        for fid in ref.reg_frame_ids():
            if self.rec.exists_frame(fid) and self.rec.frame(fid).has_pose():
                self.rec.frame(fid).rig_from_world = ref.frame(fid).rig_from_world
                n_frames += 1
        live_points = self.rec.points3D
        for pid, p in ref.points3D.items():
            if pid in live_points:
                self.rec.point3D(pid).xyz = p.xyz
                n_points += 1
        self.rec.update_point_3d_errors()
        self._global_num_reg = max(self._global_num_reg, snap[1])
        return {"adopted": True, "frames": n_frames, "points": n_points, "elapsed_s": time.perf_counter() - t0}

    def checkpoint(self) -> float:
        """Write the live model to ``work_dir/live/`` (what a restarted owner resumes from).

        Called right after a merge's outputs are out, off the merge's latency path.
        """
        if self.rec is None or self.rec.num_reg_images() == 0:
            return 0.0
        t0 = time.perf_counter()
        live_tmp = self.work_dir / ".live.tmp"
        shutil.rmtree(live_tmp, ignore_errors=True)
        live_tmp.mkdir()
        self.rec.write(str(live_tmp))
        shutil.rmtree(self.work_dir / "live", ignore_errors=True)
        os.replace(live_tmp, self.work_dir / "live")
        return time.perf_counter() - t0

    def finalize(self, out_dir: str) -> MergeReport:
        """End of capture: retry every unregistered image, global refinement, a re-solve in the
        owner if the model is still broken, write ``out_dir``."""
        for i in self.given_up:
            self.pending[i] = 0
        self.given_up.clear()
        self.ready.update(self.pending)
        self.register(math.inf)
        self.refine_global(self.cfg.final_ba_max_time_s)
        if self.pending:
            self.register(math.inf)
        reason = self._break_reason(self._align()[1])
        if reason is not None and not self.resolve_running:  # no latency to keep now: re-solve here
            self.resolve_inline(reason, str(self.work_dir / "resolve"))
            if self.pending:
                self.register(math.inf)
        rep = self.merge(-1, out_dir)
        self.checkpoint()
        return rep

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


def owner_init(work_dir: str, image_root: str, cfg_json: dict[str, Any], object_box: Any = None) -> None:
    """Process-pool initializer of the owner process (``object_box``: (centre, half extent) or None)."""
    global _OWNER
    _OWNER = LiveModel(work_dir, image_root, SfmConfig(**cfg_json), object_box)


def owner_call(method: str, *args: Any) -> Any:
    """Run ``LiveModel.<method>(*args)`` in the owner process."""
    if _OWNER is None:
        raise RuntimeError("owner process not initialised")
    return getattr(_OWNER, method)(*args)
