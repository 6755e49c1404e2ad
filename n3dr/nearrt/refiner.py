"""The refiner process's jobs of the streaming SfM pipeline: off the merge path.

:class:`RefinerMixin` (a part of :class:`~n3dr.nearrt.pipeline.SfmPipeline`) starts a global
bundle adjustment of a snapshot of the live model once it has grown enough, and the re-solve a
merge asks for when the live model is broken (:mod:`~n3dr.nearrt.resolve`). Both run in the
refiner process (niced, :func:`~n3dr.nearrt.pool.background_init`); the owner only writes the
snapshot or the database copy and adopts the result, so a merge never waits for them.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from typing import Any

from n3dr.nearrt.jobs import RefineJob, RefineResult, ResolveJob, ResolveResult
from n3dr.nearrt.pool import call_sfm

log = logging.getLogger("n3dr.nearrt.pipeline")


class RefinerMixin:
    """Global refinement and re-solves in the refiner process (see the module docstring)."""

    cfg: Any
    work_dir: Any
    refiner: Any
    timings: dict[str, float]
    registered: set[str]
    _reg_waiters: dict[str, asyncio.Future[bool]]
    _register_wake: asyncio.Event
    _refine_task: asyncio.Task[Any] | None
    _resolve_task: asyncio.Task[Any] | None
    _refined_at: int
    refinements: int
    resolves: int

    async def _owner(self, method: str, *args: Any) -> Any: ...  # SfmPipeline's

    def _spawn(self, coro: Any) -> asyncio.Task[Any]: ...  # SfmPipeline's

    async def wait_refiner(self) -> None:
        """Wait until a running re-solve and global refinement are done (adopted or not)."""
        for task in (self._resolve_task, self._refine_task):
            if task is not None:
                with contextlib.suppress(Exception):
                    await task

    def _maybe_refine_global(self, num_reg: int) -> None:
        """Start a global BA of a snapshot in the refiner process once the model has grown enough.

        The owner only writes the snapshot (tens of ms) and later copies the refined poses
        and points back (:meth:`LiveModel.adopt`); the BA itself never holds the owner, so
        a merge never waits for one. Small models (``inline_global_max_images``) are
        refined by the owner itself as they grow.
        """
        if self._refine_task is not None or num_reg <= self.cfg.inline_global_max_images:
            return
        grown = num_reg - self._refined_at
        if grown < max(self.cfg.global_refine_min_new_images, self.cfg.refine_growth_fraction * self._refined_at):
            return
        self._refine_task = self._spawn(self._refine_snapshot())

    async def _refine_snapshot(self) -> None:
        try:
            snap, out = self.work_dir / "snapshot", self.work_dir / "refined"
            n = await self._owner("snapshot", str(snap))
            if n == 0:
                return
            res: RefineResult = await self.refiner.run(
                call_sfm, "refine_snapshot",
                RefineJob(str(snap), str(out), self.cfg.global_ba_max_iterations, self.cfg.global_ba_max_time_s),
            )
            self.timings["global_s"] += res.elapsed_s
            await self._owner("adopt", res.out_dir)
            self._refined_at = n
            self.refinements += 1
        finally:
            self._refine_task = None

    async def _resolve_from_scratch(self) -> None:
        """The re-solve a merge asked for (:mod:`~n3dr.nearrt.resolve`): the owner copies the
        database, the refiner process solves the copy from scratch, the owner adopts the result
        if it fits; merges and registrations go on meanwhile."""
        try:
            model_dir, failure = None, ""
            try:
                job: ResolveJob = await self._owner("resolve_snapshot", str(self.work_dir / "resolve"))
                res: ResolveResult = await self.refiner.run(call_sfm, "resolve_database", job)
                self.timings["resolve_s"] += res.elapsed_s
                model_dir = res.model_dir
            except asyncio.CancelledError:
                raise
            except Exception as e:  # the live model stays; the next merge's reason says why
                log.exception("sfm: re-solve failed")
                failure = f"re-solve failed: {type(e).__name__}: {e}"
            names: tuple[str, ...] = await self._owner("resolve_done", model_dir, failure)
            self.resolves += 1
            self.registered.update(names)
            for k in names:  # registered by the re-solve: the owner will not try them again
                fut = self._reg_waiters.get(k)
                if fut is not None and not fut.done():
                    fut.set_result(True)
            self._register_wake.set()  # images registered after the copy go back into the model
        finally:
            self._resolve_task = None
