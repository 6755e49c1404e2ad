"""Restartable process pools for the near-RT SfM (stdlib only at import time).

:class:`ProcessPool` wraps a ``ProcessPoolExecutor`` (spawned processes): ``await
pool.run(fn, *args)`` runs ``fn`` in a worker and, when a worker process dies (the whole
executor breaks, as ``concurrent.futures`` does), starts a fresh executor and resubmits
every job that was in flight, up to ``retries`` times each: nothing is lost.

The module is imported by the child processes before anything else, so it must not
import numpy or pycolmap at module level: the initializers first pin every thread pool
(OpenMP, OpenBLAS, MKL) to one thread, then the jobs import the pycolmap modules of
:mod:`n3dr.nearrt` (:data:`JOBS`).
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import heapq
import itertools
import logging
import multiprocessing
import os
import threading
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import Any

from n3dr.errors import N3drError
from n3dr.threads import single_thread_env

log = logging.getLogger(__name__)


class WorkerCrashed(N3drError):
    """A job killed its worker process more times than the pool retries."""


def _exit_with_parent() -> None:
    """Leave when the parent process dies (a killed daemon must not strand its workers)."""
    parent = os.getppid()

    def watch() -> None:
        while True:
            time.sleep(1.0)
            if os.getppid() != parent:
                os._exit(0)

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


def set_process_name(name: str) -> None:
    """Name this process for ``ps``/``top``/psutil (Linux ``PR_SET_NAME``, at most 15 bytes; no-op elsewhere)."""
    try:
        import ctypes

        ctypes.CDLL(None).prctl(15, name.encode()[:15], 0, 0, 0)
    except (OSError, AttributeError):
        pass


def _named_init(name: str, initializer: Callable[..., None], initargs: tuple[Any, ...]) -> None:
    """Initializer of every pool process: its pool's name (memory per role in scripts/bench_mission.py), then the pool's own."""
    set_process_name(name)
    initializer(*initargs)


def worker_init() -> None:
    """Initializer of feature/matching workers."""
    single_thread_env()
    _exit_with_parent()


BACKGROUND_NICE = 10
"""Niceness of the refiner process: its global BA and re-solves run off the merge path, so on 2
shared cores they yield to the workers and the owner (whose work a merge waits for)."""


def background_init() -> None:
    """Initializer of the refiner: a worker at lower CPU priority (:data:`BACKGROUND_NICE`)."""
    worker_init()
    with contextlib.suppress(OSError):
        os.nice(BACKGROUND_NICE)


def owner_init(work_dir: str, image_root: str, cfg_json: dict[str, Any], object_box: Any = None) -> None:
    """Initializer of the owner process: single-threaded, then open the live model."""
    single_thread_env()
    _exit_with_parent()
    from n3dr.nearrt import live

    live.owner_init(work_dir, image_root, cfg_json, object_box)


JOBS = {
    "extract_features": "n3dr.nearrt.features",
    "match_image": "n3dr.nearrt.features",
    "refine_snapshot": "n3dr.nearrt.refine",
    "resolve_database": "n3dr.nearrt.resolve",
}
"""Worker job name → the module that defines it (imported in the worker, not here)."""


def call_sfm(name: str, job: Any) -> Any:
    """Trampoline run in a worker: the job function ``name`` of :data:`JOBS` applied to ``job``."""
    import importlib

    return getattr(importlib.import_module(JOBS[name]), name)(job)


def call_owner(method: str, *args: Any) -> Any:
    """Trampoline run in the owner process: ``LiveModel.<method>(*args)``."""
    from n3dr.nearrt import live

    return live.owner_call(method, *args)


class ProcessPool:
    """``n_workers`` spawned processes; a dead worker is replaced and its jobs resubmitted."""

    def __init__(
        self,
        n_workers: int,
        *,
        initializer: Callable[..., None] = worker_init,
        initargs: tuple[Any, ...] = (),
        retries: int = 2,
        name: str = "pool",
    ) -> None:
        self.n_workers = int(n_workers)
        self.initializer = initializer
        self.initargs = initargs
        self.retries = int(retries)
        self.name = name
        self.restarts = 0
        self._executor: ProcessPoolExecutor | None = None
        self._generation = 0
        self._terminated = False

    def _ensure(self) -> tuple[ProcessPoolExecutor, int]:
        if self._terminated:
            raise WorkerCrashed(f"{self.name}: terminated")
        if self._executor is None:
            self._executor = ProcessPoolExecutor(
                max_workers=self.n_workers,
                mp_context=multiprocessing.get_context("spawn"),
                initializer=_named_init,
                initargs=(self.name, self.initializer, self.initargs),
            )
        return self._executor, self._generation

    def _restart(self, generation: int) -> None:
        if generation != self._generation:
            return  # another job already replaced the broken executor
        ex = self._executor
        self._executor = None
        self._generation += 1
        self.restarts += 1
        log.warning("%s: a worker process died; starting a fresh pool (restart %d)", self.name, self.restarts)
        if ex is not None:
            ex.shutdown(wait=False, cancel_futures=True)

    def start(self) -> None:
        """Start the executor now (processes are spawned on first use)."""
        self._ensure()

    async def run(self, fn: Callable[..., Any], *args: Any) -> Any:
        """Run ``fn(*args)`` in a worker process; resubmit if the worker dies."""
        loop = asyncio.get_running_loop()
        attempt = 0
        while True:
            ex, gen = self._ensure()
            try:
                return await loop.run_in_executor(ex, functools.partial(fn, *args))
            except BrokenProcessPool:
                if self._terminated:
                    raise WorkerCrashed(f"{self.name}: terminated") from None
                attempt += 1
                self._restart(gen)
                if attempt > self.retries:
                    raise WorkerCrashed(
                        f"{self.name}: job {getattr(fn, '__name__', fn)}{args[:1]} killed its worker {attempt} times"
                    ) from None
            except RuntimeError as e:  # submitted while a broken executor was being shut down
                if "shutdown" not in str(e) and "broken" not in str(e).lower():
                    raise
                self._restart(gen)

    def pids(self) -> list[int]:
        """Process ids of the live workers (for monitoring and the crash test)."""
        ex = self._executor
        procs = getattr(ex, "_processes", None) or {}
        return [p.pid for p in procs.values() if p.is_alive()]

    def terminate(self) -> None:
        """Kill the pool's processes now, losing any job still running (a close that must not wait
        for a long merge: the images are on disk and ``n3dr sfm --session`` can redo them)."""
        self._terminated = True
        ex, self._executor = self._executor, None
        if ex is None:
            return
        for p in list((getattr(ex, "_processes", None) or {}).values()):
            with contextlib.suppress(OSError, ValueError, AttributeError):
                p.kill()
        ex.shutdown(wait=False, cancel_futures=True)

    def close(self) -> None:
        if self._executor is not None:
            self._executor.shutdown(wait=True, cancel_futures=True)
            self._executor = None


class PriorityGate:
    """At most ``slots`` jobs at once; a waiting job starts lowest ``key`` first (then in arrival order).

    The SfM pipeline runs every worker job of a frame through it with the frame's sequence number
    as the key, so an older frame's matching starts before a newer frame's extraction: a merge
    waits for its last frames, and with first-come order on a loaded machine their matching queued
    behind the extraction of every frame that arrived meanwhile."""

    def __init__(self, slots: int) -> None:
        self._free = int(slots)
        self._waiting: list[tuple[Any, int, asyncio.Future[None]]] = []
        self._order = itertools.count()

    async def acquire(self, key: Any) -> None:
        if self._free > 0 and not self._waiting:
            self._free -= 1
            return
        fut: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        heapq.heappush(self._waiting, (key, next(self._order), fut))
        try:
            await fut
        except asyncio.CancelledError:
            if fut.done() and not fut.cancelled():  # granted, then cancelled: pass the slot on
                self.release()
            raise

    def release(self) -> None:
        while self._waiting:
            _, _, fut = heapq.heappop(self._waiting)
            if not fut.done():
                fut.set_result(None)
                return
        self._free += 1

    @contextlib.asynccontextmanager
    async def slot(self, key: Any) -> Any:
        await self.acquire(key)
        try:
            yield
        finally:
            self.release()
