"""The streaming SfM pipeline: the asyncio component the mission daemon drives.

::

    async with SfmPipeline(cfg, work_dir=..., image_root=..., merges_dir=s.sfm_dir, journal=s, rel_root=s.path) as sfm:
        await sfm.submit(Frame(key, path, uav=0, section=2, camera=K, prior_m=(x, y, z)))
        merge = await sfm.next_merge()      # MergeOutcome: sfm/<iteration>/ written
        ...
        final = await sfm.finish(out_dir)   # last merge + global refinement

Data flow per frame: a worker process extracts SIFT (preprocessed, checked) → the owner
process writes it into the database → a worker matches it against its nearest images by
UAV position plus the most recent ones and verifies the pairs → the owner writes the
matches and registers every ready image (PnP, triangulation, local BA); as the model
grows, a refiner process bundle-adjusts snapshots of it and the owner adopts the
result (global BA never holds the owner). Merges (a UAV
left its section, or no image for ``idle_merge_s``) wait for their images, then the
owner aligns the model to the UAV positions and writes ``sfm/<iteration>/``; each
merge's latency (last image in → cloud out) goes to the journal as ``sfm_update``.
Bad input never raises: it is skipped with a reason (journal ``sfm_skip``, ``skipped``).
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import logging
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from n3dr.errors import N3drError
from n3dr.nearrt.config import PRIOR_CHECK_SOURCES, SfmConfig
from n3dr.nearrt.jobs import (
    CameraSpec,
    ExtractJob,
    FeatureResult,
    FeatureSettings,
    ImageItem,
    MatchJob,
    MatchResult,
    MatchSettings,
    MergeReport,
    RegisterReport,
)
from n3dr.nearrt.pool import (
    PriorityGate,
    ProcessPool,
    background_init,
    call_owner,
    call_sfm,
    owner_init,
    worker_init,
)
from n3dr.nearrt.records import Frame, MergeOutcome, _as_box, _as_position, _finite
from n3dr.nearrt.refiner import RefinerMixin
from n3dr.nearrt.roi import as_rigid_transform, project_box_roi
from n3dr.nearrt.triggers import MergeTrigger, select_match_candidates
from n3dr.session import atomic_write_json

log = logging.getLogger(__name__)


def worker_processes(configured: int) -> int:
    """``sfm.workers`` capped at the CPU count: the workers' jobs are single-threaded and CPU-bound,
    so more processes than cores add no throughput and take the CPU from the owner process, the
    serial stage every frame's registration and every merge wait for."""
    return max(1, min(int(configured), os.cpu_count() or 1))


MATCH_PART_MIN_PAIRS = 3
"""A frame's candidate pairs are matched in up to one job per worker, each with at least this many."""


def match_parts(n_pairs: int, n_workers: int) -> list[tuple[int, int]]:
    """``[(start, end), ...]``: a frame's ``n_pairs`` candidate pairs split into up to ``n_workers``
    consecutive parts of at least :data:`MATCH_PART_MIN_PAIRS` (one part below that). Matching and
    verifying 8–11 pairs took a worker 0.3–0.4 s, the largest stage of a frame's latency; the parts
    run side by side (a merge waits for its last frame), and the pairs found are the same."""
    k = max(1, min(int(n_workers), n_pairs // MATCH_PART_MIN_PAIRS))
    edges = [round(i * n_pairs / k) for i in range(k + 1)]
    return [(edges[i], edges[i + 1]) for i in range(k)]


class SfmError(N3drError):
    """The near-RT SfM pipeline cannot go on (a merge timed out, the owner keeps dying)."""


@dataclass
class _Pending:
    frame: Frame
    t_in: float
    done: asyncio.Future[None]
    checked: asyncio.Future[None]
    """Set once the frame passed the duplicate check (done in submission order)."""
    previous: asyncio.Future[None] | None
    seq: int = 0
    """Submission order: the frame's worker jobs start oldest first (:class:`PriorityGate`)."""


class SfmPipeline(RefinerMixin):
    """Streaming incremental SfM on a worker pool plus one owner process."""

    def __init__(
        self,
        cfg: SfmConfig,
        *,
        work_dir: str | Path,
        image_root: str | Path,
        merges_dir: str | Path,
        journal: Any | None = None,
        rel_root: str | Path | None = None,
        expect_priors: bool = True,
        object_box_m: tuple[Any, Any] | None = None,
    ) -> None:
        """``journal``: anything with ``journal_event(event, **fields)`` (a :class:`Session`);
        ``rel_root``: paths in journal records are written relative to it (the session folder);
        ``object_box_m``: the object's volume ``(centre (3,), half extent (3,))``, world metres —
        each image's ROI is its projection (``Frame.prior_T_world_cam``), see :mod:`~n3dr.nearrt.roi`."""
        self.cfg = cfg
        self.work_dir = Path(work_dir)
        self.image_root = Path(image_root)
        self.merges_dir = Path(merges_dir)
        self.journal = journal
        self.expect_priors = expect_priors
        self.rel_root = Path(rel_root).resolve() if rel_root is not None else None
        self.object_box_m = _as_box(object_box_m)
        self.roi_frames = 0
        """Frames that got a ROI (their features were spent on the object first)."""
        self.pairs_prior_rejected = 0
        """Verified image pairs rejected by the pose-prior check (sfm.pair_prior_max_epipolar_px)."""
        self._n_workers = worker_processes(cfg.workers)
        self.workers = ProcessPool(self._n_workers, initializer=worker_init, retries=cfg.job_retries, name="sfm-workers")
        self._worker_gate = PriorityGate(self._n_workers)
        self._seq = 0
        self.owner = ProcessPool(
            1,
            initializer=owner_init,
            initargs=(str(self.work_dir), str(self.image_root), cfg.model_dump(mode="json"),
                      None if self.object_box_m is None else [v.tolist() for v in self.object_box_m]),
            retries=cfg.job_retries,
            name="sfm-owner",
        )
        self.refiner = ProcessPool(1, initializer=background_init, retries=cfg.job_retries, name="sfm-refiner")
        self.trigger = MergeTrigger(cfg.idle_merge_s, cfg.min_merge_images)
        self.skipped: list[dict[str, Any]] = []
        self.merges: list[MergeOutcome] = []
        self.errors: list[str] = []
        self.registered: set[str] = set()
        self._settings = FeatureSettings(
            preprocess=cfg.preprocess.model_dump(mode="json"),
            max_image_size_px=cfg.max_image_size_px,
            max_num_features=cfg.max_num_features,
            first_octave=cfg.sift_first_octave,
            peak_threshold=cfg.sift_peak_threshold,
            min_features=cfg.min_features,
            blank_std_max=cfg.blank_std_max,
            black_mean_max=cfg.black_mean_max,
            backend=cfg.sift_backend,
            contrast_threshold=cfg.sift_contrast_threshold,
            roi_outside_fraction=cfg.roi_outside_fraction,
            roi_contrast_threshold=cfg.roi_contrast_threshold,
        )
        self._match_settings = MatchSettings(cfg.verify_max_error_px, cfg.verify_min_inliers, cfg.pair_prior_max_epipolar_px,
                                             cfg.verify_min_ransac_trials)
        self._keys: set[str] = set()
        self._digests: dict[str, str] = {}
        self._last_checked: asyncio.Future[None] | None = None
        self._ingested: list[tuple[str, str, CameraSpec]] = []
        self._ingested_priors: list[tuple[float, float, float] | None] = []
        self._ingested_uavs: list[int] = []
        self._ingested_T: list[tuple[float, ...] | None] = []
        """Camera pose priors accurate enough to check pairs with (PRIOR_CHECK_SOURCES), per ingested image."""
        self._since_merge: list[_Pending] = []
        self._reg_waiters: dict[str, asyncio.Future[bool]] = {}
        self._register_wake = asyncio.Event()
        self._slots = asyncio.Semaphore(cfg.max_pending_frames)
        self._merge_lock = asyncio.Lock()
        self._merge_requests: asyncio.Queue[tuple[str, list[_Pending], float, asyncio.Future[MergeOutcome | None]]] = (
            asyncio.Queue()
        )
        self._merge_queue: asyncio.Queue[MergeOutcome] = asyncio.Queue(maxsize=1024)
        self._tasks: set[asyncio.Task[Any]] = set()
        self._bg: list[asyncio.Task[Any]] = []
        self._iteration = 0
        self._merges_in_flight = 0
        """Merges scheduled and not finished (queued or running)."""
        self._deferred_trigger: str | None = None
        """A ``run_end`` noted while a merge was in flight: merged as soon as none is (:meth:`note_last_image`)."""
        self._refine_task: asyncio.Task[Any] | None = None
        self._resolve_task: asyncio.Task[Any] | None = None
        self.resolves = 0
        """Re-solves from scratch that ran (adopted or not)."""
        self._refined_at = 0
        self.refinements = 0
        self._closed = False
        self.owner_s: dict[str, float] = {}
        self.owner_max_s: dict[str, float] = {}
        self.frame_s: list[float] = []
        """Per frame: submit → registration attempted (the pipeline's per-image latency)."""
        self.frame_stages: list[dict[str, float]] = []
        """Per frame: that latency's stages (:meth:`stage_summary`)."""
        self.timings: dict[str, float] = {"extract_s": 0.0, "match_s": 0.0, "register_s": 0.0, "global_s": 0.0,
                                         "resolve_s": 0.0}

    # -- lifecycle
    async def start(self) -> SfmPipeline:
        self.work_dir.mkdir(parents=True, exist_ok=True)
        self.merges_dir.mkdir(parents=True, exist_ok=True)
        existing = [int(p.name) for p in self.merges_dir.iterdir() if p.is_dir() and p.name.isdigit()]
        self._iteration = max(existing, default=-1) + 1
        self.workers.start()
        self.owner.start()
        self.refiner.start()
        await self._owner("unregistered")  # opens the database now
        self._bg = [
            asyncio.create_task(self._register_loop(), name="sfm-register"),
            asyncio.create_task(self._idle_loop(), name="sfm-idle"),
            asyncio.create_task(self._merge_loop(), name="sfm-merge"),
        ]
        return self

    async def __aenter__(self) -> SfmPipeline:
        return await self.start()

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    async def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for t in self._bg:
            t.cancel()
        for t in list(self._tasks):
            t.cancel()
        await asyncio.gather(*self._bg, *self._tasks, return_exceptions=True)
        await asyncio.to_thread(self.workers.close)
        await asyncio.to_thread(self.owner.close)
        await asyncio.to_thread(self.refiner.close)

    def terminate(self) -> None:
        """Kill every SfM process now (after :meth:`close` took too long: a long merge or
        registration still running); the threads waiting in :meth:`close` then return."""
        self._closed = True
        for pool in (self.workers, self.owner, self.refiner):
            pool.terminate()

    # -- public API
    async def submit(self, frame: Frame) -> None:
        """Hand over one frame (returns once it is queued; waits while the pipeline is full)."""
        if self._closed:
            raise SfmError("the SfM pipeline is closed")
        now = time.monotonic()
        if frame.key in self._keys:
            self._skip(frame.key, "duplicate frame name")
            return
        self._keys.add(frame.key)
        prior = _as_position(frame.prior_m)
        if frame.prior_m is not None and prior is None:
            self._skip(frame.key, f"non-finite position prior {list(frame.prior_m)}; image used without it", what="prior")
        elif prior is None and self.cfg.use_pose_priors and self.expect_priors:
            self._skip(frame.key, "no position prior; image used without it", what="prior")
        T_prior = as_rigid_transform(frame.prior_T_world_cam)
        if frame.prior_T_world_cam is not None and T_prior is None:
            self._skip(frame.key, "camera pose prior is not a finite rigid 4x4; image used without a ROI", what="prior")
        frame = dataclasses.replace(frame, prior_m=prior, prior_T_world_cam=T_prior)
        if self.trigger.on_frame(frame.uav, frame.section, now) == "section":
            self._schedule_merge("section")
        await self._slots.acquire()
        self.trigger.count()
        loop = asyncio.get_running_loop()
        self._seq += 1
        p = _Pending(frame, now, loop.create_future(), loop.create_future(), self._last_checked, self._seq)
        self._last_checked = p.checked
        self._since_merge.append(p)
        self._spawn(self._process(p))

    def note_section(self, uav: int, section: int, t_mono: float | None = None) -> None:
        """The pose feed shows ``uav`` entered ``section`` (interface 3): merge what it captured
        before, now, instead of when its next image arrives. ``t_mono``: when it crossed (the
        trigger's time; default now)."""
        if not self._closed and self.trigger.on_section(uav, section) == "section":
            self._schedule_merge("section", t_mono)

    def note_last_image(self, uav: int, t_mono: float | None = None, *, min_images: int | None = None,
                        trigger: str = "last_image") -> None:
        """The frame of ``uav`` submitted last is the last of its section (the recorder knows at store
        time that its next capture lies beyond the section boundary, #10): merge now (trigger
        ``last_image``) instead of when :meth:`note_section` later sees the crossing, if at least
        ``min_images`` (default ``sfm.min_merge_images``) are pending — ``sfm.min_merge_images``
        while an earlier merge is still queued or running (a merge then would only wait behind it,
        and each merge costs the owner time: the images join the next one). ``t_mono``: the
        trigger's time (default now); ``trigger``: the merge's trigger name (``run_end``: the UAV's
        run of new images ended, :class:`~n3dr.mission.recorder.FrameRecorder`; one noted while a
        merge is in flight merges what is pending as soon as no merge is)."""
        if self._merges_in_flight > 0:
            if trigger == "run_end":  # nothing more is coming from it: merge right after the running merge
                self._deferred_trigger = trigger
            min_images = None
        if not self._closed and self.trigger.on_last_image(uav, min_images) == "section":
            self._schedule_merge(trigger, t_mono)

    async def next_merge(self, timeout_s: float | None = None) -> MergeOutcome:
        """Wait for the next merge (in order)."""
        return await asyncio.wait_for(self._merge_queue.get(), timeout_s)

    async def merge_now(self, trigger: str = "manual") -> MergeOutcome | None:
        """Merge whatever arrived since the last merge (after any merge already due); None if nothing."""
        fut = self._schedule_merge(trigger)
        if fut is None:
            await self._merges_idle()
            return None
        return await fut

    async def finish(self, out_dir: str | Path) -> MergeReport:
        """End of capture: merge the rest, then the final model (global refinement) to ``out_dir``."""
        await self.merge_now("final")
        await self._merges_idle()
        await self.wait_refiner()  # the final model starts from their results
        rep: MergeReport = await self._owner("finalize", str(out_dir))
        for name in await self._owner("unregistered"):
            if not any(s["file"] == name for s in self.skipped):
                self._skip(name, "not registered (too few verified matches to the model)", what="unregistered")
        self.registered = set(rep.registered)
        return rep

    def stage_summary(self) -> dict[str, dict[str, float]]:
        """p50/p95/max (s) of each stage of the frames' latency: ``extract`` (a worker's run;
        ``extract_wait`` queued for a worker), ``order`` (the duplicate check waits for the frame
        before), ``add_image`` and ``add_matches`` (the owner, its queue included), ``match``
        (``match_wait``), ``register`` (waiting for the owner's registration of the frame)."""
        out: dict[str, dict[str, float]] = {}
        for k in sorted({k for st in self.frame_stages for k in st}):
            v = sorted(st[k] for st in self.frame_stages if k in st)
            out[k] = {"p50": round(v[len(v) // 2], 3), "p95": round(v[min(len(v) - 1, int(0.95 * len(v)))], 3),
                      "max": round(v[-1], 3)}
        return out

    # -- internals
    async def _match(self, seq: int, job: MatchJob) -> MatchResult:
        async with self._worker_gate.slot(seq):
            return await self.workers.run(call_sfm, "match_image", job)

    def _checkable_prior(self, fr: Frame) -> tuple[float, ...] | None:
        """``fr``'s camera pose prior (16 floats) when its source is accurate enough to check pairs, else None."""
        if self.cfg.pair_prior_max_epipolar_px <= 0 or fr.prior_source not in PRIOR_CHECK_SOURCES:
            return None
        T = as_rigid_transform(fr.prior_T_world_cam)
        return None if T is None else tuple(float(v) for v in np.asarray(T, float).ravel())

    def _roi(self, fr: Frame) -> tuple[int, int, int, int] | None:
        """The object's ROI in ``fr`` (projection of ``object_box_m``), or None when unknown."""
        if not self.cfg.object_roi or self.object_box_m is None or fr.camera is None or fr.prior_T_world_cam is None:
            return None
        c, h = self.object_box_m
        roi = project_box_roi(fr.prior_T_world_cam, fr.camera.K, fr.camera.width, fr.camera.height, c, h,
                              margin_m=self.cfg.roi_margin_for(fr.prior_source), margin_px=self.cfg.roi_margin_px)
        self.roi_frames += 1
        return roi

    async def _owner(self, method: str, *args: Any) -> Any:
        """Call ``LiveModel.<method>`` in the owner process; wall time (queue included) to ``owner_s``."""
        t0 = time.perf_counter()
        try:
            return await self.owner.run(call_owner, method, *args)
        finally:
            dt = time.perf_counter() - t0
            self.owner_s[method] = self.owner_s.get(method, 0.0) + dt
            self.owner_max_s[method] = max(self.owner_max_s.get(method, 0.0), dt)

    def _spawn(self, coro: Any) -> asyncio.Task[Any]:
        t = asyncio.create_task(coro)
        self._tasks.add(t)
        t.add_done_callback(self._task_done)
        return t

    def _task_done(self, t: asyncio.Task[Any]) -> None:
        self._tasks.discard(t)
        if not t.cancelled() and t.exception() is not None:
            e = t.exception()
            log.error("sfm: background task failed: %s", e, exc_info=e)
            self.errors.append(f"{type(e).__name__}: {e}")
            if self.journal is not None:
                self.journal.journal_event("sfm_error", error=f"{type(e).__name__}: {e}")

    def _skip(self, key: str, reason: str, *, what: str = "image") -> None:
        rec = {"file": key, "what": what, "reason": reason}
        self.skipped.append(rec)
        if self.journal is not None:
            self.journal.journal_event("sfm_skip", **rec)

    async def _process(self, p: _Pending) -> None:
        fr = p.frame
        st: dict[str, float] = {}
        """Where this frame's time went (wall, seconds): ``*_wait_s`` queued for a process, ``*_s`` its run."""
        mark = time.monotonic()
        added: asyncio.Future[Any] | None = None  # the owner's add_image, sent before the matching

        def lap(name: str, run_s: float | None = None) -> None:
            nonlocal mark
            now = time.monotonic()
            if run_s is not None:
                st[name + "_wait_s"] = max(0.0, now - mark - run_s)
            st[name + "_s"] = now - mark if run_s is None else run_s
            mark = now

        try:
            async with self._worker_gate.slot(p.seq):
                res: FeatureResult = await self.workers.run(
                    call_sfm, "extract_features",
                    ExtractJob(fr.key, fr.path, str(self.work_dir / "features" / (fr.key + ".npz")), self._settings,
                               self._roi(fr)),
                )
            self.timings["extract_s"] += res.elapsed_s
            lap("extract", res.elapsed_s)
            if p.previous is not None:  # duplicates are judged in capture order
                await p.previous
            lap("order")
            if res.skip_reason:
                self._skip(fr.key, res.skip_reason)
                return
            dup = self._digests.get(res.digest)
            if dup is not None:
                self._skip(fr.key, f"duplicate of {dup}")
                return
            self._digests[res.digest] = fr.key
            p.checked.set_result(None)
            spec = (
                CameraSpec.from_intrinsics(fr.camera, self.cfg.camera_model)
                if fr.camera is not None
                else CameraSpec.unknown(res.width, res.height)
            )
            assert res.feature_path is not None
            # into the database while the image is matched: the owner serves one call at a time and
            # is often busy registering (an add_image waited 0.2 s at the median, 0.9 s at p95, in a
            # static orbit of the tall scene), and matching needs only the feature files. Its calls
            # run in the order they are sent, so this image is in the database before any match of
            # it (its own, or a later image's against it) is written.
            added = asyncio.ensure_future(
                self._owner("add_image", ImageItem(fr.key, fr.uav, res.feature_path, spec, fr.prior_m, fr.prior_source)))
            await asyncio.sleep(0)  # let it send the call before any later frame can match against this one
            cands = select_match_candidates(
                fr.prior_m, self._ingested_priors,
                n_neighbors=self.cfg.match_neighbors, n_recent=self.cfg.match_recent,
                n_recent_no_prior=self.cfg.match_recent_no_prior,
                loop_stride=self.cfg.match_loop_stride, loop_max=self.cfg.match_loop_max,
                n_wide=self.cfg.match_wide, wide_distance_m=self.cfg.match_wide_distance_m,
                uav=fr.uav, uavs=self._ingested_uavs,
            )
            others = tuple(self._ingested[i] for i in cands)
            prior_T = self._checkable_prior(fr)
            other_T = tuple(self._ingested_T[i] for i in cands) if prior_T is not None else ()
            self._ingested.append((fr.key, res.feature_path, spec))
            self._ingested_priors.append(fr.prior_m)
            self._ingested_uavs.append(fr.uav)
            self._ingested_T.append(prior_T)
            paths: list[str] = []
            if others:
                results = await asyncio.gather(*(
                    self._match(p.seq, MatchJob(fr.key, res.feature_path, spec, others[a:b],
                                                str(self.work_dir / "matches" / f"{fr.key}.{n}.pkl"), self._match_settings,
                                                prior_T, other_T[a:b]))
                    for n, (a, b) in enumerate(match_parts(len(others), self._n_workers))))
                for mr in results:
                    self.pairs_prior_rejected += mr.n_prior_rejected
                    self.timings["match_s"] += mr.elapsed_s
                    paths.append(mr.out_path)
                lap("match", max(mr.elapsed_s for mr in results))
            await added
            added = None
            lap("add_image")  # what the owner's add_image still took after the matching
            waiter: asyncio.Future[bool] = asyncio.get_running_loop().create_future()
            self._reg_waiters[fr.key] = waiter
            await self._owner("add_matches", paths, fr.key)
            lap("add_matches")
            self._register_wake.set()
            await waiter
            lap("register")
        except asyncio.CancelledError:
            raise
        except N3drError as e:
            self._skip(fr.key, f"failed: {e.one_line()}")
        except Exception as e:  # a bug or an unexpected library error: keep the pipeline alive
            log.exception("sfm: frame %s failed", fr.key)
            self._skip(fr.key, f"failed: {type(e).__name__}: {e}")
        finally:
            if added is not None:  # the frame failed while matching: the owner's answer is not needed
                added.add_done_callback(lambda t: t.cancelled() or t.exception())
            self._reg_waiters.pop(fr.key, None)
            self.frame_s.append(time.monotonic() - p.t_in)
            self.frame_stages.append(st)
            if not p.checked.done():
                p.checked.set_result(None)
            if not p.done.done():
                p.done.set_result(None)
            self._slots.release()

    async def _register_loop(self) -> None:
        while True:
            await self._register_wake.wait()
            self._register_wake.clear()
            try:
                rep: RegisterReport = await self._owner("register")
            except asyncio.CancelledError:
                raise
            except Exception as e:
                log.exception("sfm: registration failed")
                for fut in self._reg_waiters.values():
                    if not fut.done():
                        fut.set_exception(SfmError(f"registration failed: {e}"))
                continue
            self.timings["register_s"] += rep.elapsed_s
            self.registered.update(rep.registered)
            for k in rep.attempted:
                fut = self._reg_waiters.get(k)
                if fut is not None and not fut.done():
                    fut.set_result(k in rep.registered)
            self._maybe_refine_global(rep.num_reg)
            if any(not f.done() for f in self._reg_waiters.values()):
                self._register_wake.set()

    async def _idle_loop(self) -> None:
        period = min(0.25, self.cfg.idle_merge_s / 4)
        while True:
            await asyncio.sleep(period)
            if self.trigger.idle_due(time.monotonic()):
                self._schedule_merge("idle")

    def _schedule_merge(self, trigger: str, t_trigger: float | None = None) -> asyncio.Future[MergeOutcome | None] | None:
        """Queue a merge of the frames received since the last one; merges run in order."""
        batch = self._take_batch()
        if not batch:
            return None
        fut: asyncio.Future[MergeOutcome | None] = asyncio.get_running_loop().create_future()
        self._merges_in_flight += 1
        self._merge_requests.put_nowait((trigger, batch, time.monotonic() if t_trigger is None else t_trigger, fut))
        return fut

    async def _merges_idle(self) -> None:
        await self._merge_requests.join()

    async def _merge_loop(self) -> None:
        while True:
            trigger, batch, t_trigger, fut = await self._merge_requests.get()
            try:
                m = await self._merge(trigger, batch, t_trigger)
                if not fut.done():
                    fut.set_result(m)
            except asyncio.CancelledError:
                if not fut.done():
                    fut.cancel()
                raise
            except Exception as e:
                log.exception("sfm: merge failed")
                self.errors.append(f"merge: {type(e).__name__}: {e}")
                if self.journal is not None:
                    self.journal.journal_event("sfm_error", error=f"merge: {type(e).__name__}: {e}")
                if not fut.done():
                    fut.set_exception(e)
                    fut.exception()  # mark retrieved: the caller may not await it
            finally:
                self._merges_in_flight -= 1
                self._merge_requests.task_done()
                if self._deferred_trigger is not None and self._merges_in_flight == 0 and not self._closed:
                    deferred, self._deferred_trigger = self._deferred_trigger, None
                    self._schedule_merge(deferred)

    def _take_batch(self) -> list[_Pending]:
        batch, self._since_merge = self._since_merge, []
        self.trigger.merged()
        return batch

    async def _merge(self, trigger: str, batch: list[_Pending], t_trigger: float) -> MergeOutcome | None:
        t_last_in = max(p.t_in for p in batch)
        async with self._merge_lock:
            t_start, refining = time.monotonic(), self._refine_task is not None
            try:
                await asyncio.wait_for(asyncio.gather(*(p.done for p in batch)), self.cfg.merge_timeout_s)
            except TimeoutError:
                raise SfmError(f"merge waited more than {self.cfg.merge_timeout_s} s for its images") from None
            t_images = time.monotonic()
            # frames submitted after the trigger whose registration is already done (the other UAV's
            # image of the same moment, typically) are in the live model this merge writes: they join
            # its batch instead of waiting for their own trigger, which can come a second or more later
            # (their UAV's predicted run end; session 25's demo: 3 of 37 decisions, 1.2-1.45 s of trigger
            # delay each). The merge's latency stays that of its own last image (``t_last_in``).
            late = [p for p in self._since_merge if p.done.done()]
            if late:
                self._since_merge = [p for p in self._since_merge if not p.done.done()]
                batch = batch + late
            it = self._iteration
            self._iteration += 1
            out = self.merges_dir / f"{it:04d}"
            rep: MergeReport = await self._owner("merge", it, str(out))
            latency = time.monotonic() - t_last_in
            if rep.resolve_requested and self._resolve_task is None:
                self._resolve_task = self._spawn(self._resolve_from_scratch())
            m = MergeOutcome(
                it, str(out), trigger, len(batch), rep.num_images, rep.num_reg, rep.num_points,
                rep.mean_reproj_error_px, latency, rep.elapsed_s, rep.aligned, rep.prior_error_median_m,
                rep.resolved_from_scratch, rep.reason, max(0.0, t_trigger - t_last_in),
                rep.points_in_object, rep.object_points, max(0.0, t_start - max(t_trigger, t_last_in)),
                t_images - t_start, refining, self._resolve_task is not None,
            )
            self.registered = set(rep.registered)
            self.merges.append(m)
            rec = asdict(m)
            if self.rel_root is not None and out.resolve().is_relative_to(self.rel_root):
                rec["out_dir"] = out.resolve().relative_to(self.rel_root).as_posix()
            if self.journal is not None:
                self.journal.journal_event("sfm_update", **_finite(rec))
            if rep.num_reg > 0:
                atomic_write_json(self.merges_dir / "latest.json", {"iteration": it, "dir": out.name, **_finite(rec)})
            with contextlib.suppress(asyncio.QueueFull):
                self._merge_queue.put_nowait(m)
            # Off the latency path, after the cloud is out: the crash-recovery copy of the live model.
            await self._owner("checkpoint")
            return m
