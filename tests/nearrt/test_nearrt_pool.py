"""The restartable pool: a killed worker is replaced and its job resubmitted."""

from __future__ import annotations

import asyncio
import os
import signal
import time

import pytest

from n3dr.nearrt.pool import ProcessPool, WorkerCrashed


def _sleep_then_pid(seconds: float) -> int:
    time.sleep(seconds)
    return os.getpid()


def _die() -> None:
    os._exit(3)


async def test_killed_worker_is_restarted_and_job_resubmitted() -> None:
    pool = ProcessPool(2, retries=2, name="test")
    try:
        # warm up: both workers exist
        await asyncio.gather(*(pool.run(_sleep_then_pid, 0.0) for _ in range(4)))
        jobs = [asyncio.ensure_future(pool.run(_sleep_then_pid, 1.0)) for _ in range(4)]
        await asyncio.sleep(0.3)
        pids = pool.pids()
        assert len(pids) == 2
        os.kill(pids[0], signal.SIGKILL)
        results = await asyncio.wait_for(asyncio.gather(*jobs), 60)
        # all four jobs completed (none lost), on processes of the fresh pool
        assert len(results) == 4
        assert pool.restarts == 1
        assert pids[0] not in results
    finally:
        pool.close()


async def test_a_job_that_always_kills_its_worker_fails_typed() -> None:
    pool = ProcessPool(1, retries=1, name="test")
    try:
        with pytest.raises(WorkerCrashed):
            await asyncio.wait_for(pool.run(_die), 60)
        assert pool.restarts == 2  # first try + one retry, each broke the pool
        assert await pool.run(_sleep_then_pid, 0.0) > 0  # and the pool still works after
    finally:
        pool.close()


async def test_terminate_does_not_wait_for_a_running_job_and_names_the_processes() -> None:
    import psutil

    pool = ProcessPool(1, name="sfm-test")
    await pool.run(_sleep_then_pid, 0.0)
    (pid,) = pool.pids()
    assert psutil.Process(pid).name() == "sfm-test"  # the pool's name: memory per role in bench_mission
    job = asyncio.ensure_future(pool.run(_sleep_then_pid, 60.0))
    await asyncio.sleep(0.3)
    closing = asyncio.ensure_future(asyncio.to_thread(pool.close))  # waits for the 60 s job
    await asyncio.sleep(0.5)
    assert not closing.done()
    t0 = time.monotonic()
    pool.terminate()
    with pytest.raises(WorkerCrashed, match="terminated"):  # typed, not resubmitted to a fresh pool
        await asyncio.wait_for(job, 10)
    await asyncio.wait_for(closing, 10)  # the thread in close() returns too
    assert time.monotonic() - t0 < 5.0
    assert pool.restarts == 0
    assert not psutil.pid_exists(pid) or psutil.Process(pid).status() == psutil.STATUS_ZOMBIE
    with pytest.raises(WorkerCrashed):
        await pool.run(_sleep_then_pid, 0.0)
