"""The restartable pool: a killed worker is replaced and its job resubmitted."""

from __future__ import annotations

import asyncio
import os
import signal
import time

import pytest

from n3dr.nearrt.pipeline import match_parts, worker_processes
from n3dr.nearrt.pool import PriorityGate, ProcessPool, WorkerCrashed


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


async def test_priority_gate_starts_the_oldest_frame_first_and_never_leaks_a_slot() -> None:
    """Two slots held by frames 1 and 2; frame 5's extraction, frame 3's matching and frame 4's wait:
    freed slots go to 3, then 4, then 5 (lowest key first, not arrival order). A waiter cancelled
    before or after being granted gives its slot on, so the gate ends with both slots free."""
    gate = PriorityGate(2)
    started: list[int] = []

    async def job(key: int, hold: asyncio.Event) -> None:
        async with gate.slot(key):
            started.append(key)
            await hold.wait()

    holds = {k: asyncio.Event() for k in range(1, 7)}
    first = [asyncio.ensure_future(job(k, holds[k])) for k in (1, 2)]
    await asyncio.sleep(0)
    waiting = [asyncio.ensure_future(job(k, holds[k])) for k in (5, 3, 4)]
    doomed = asyncio.ensure_future(job(6, holds[6]))
    await asyncio.sleep(0)
    assert started == [1, 2]
    doomed.cancel()  # cancelled while waiting
    holds[1].set()
    await asyncio.sleep(0.01)
    assert started == [1, 2, 3]
    holds[2].set()
    holds[3].set()
    await asyncio.sleep(0.01)
    assert started == [1, 2, 3, 4, 5]
    granted = asyncio.ensure_future(gate.acquire(0))  # both slots held by 4 and 5: it waits
    await asyncio.sleep(0)
    holds[4].set()
    await asyncio.sleep(0)
    granted.cancel()  # granted (4's slot) and cancelled before it ran: the slot is passed on
    holds[5].set()
    await asyncio.gather(*first, *waiting, return_exceptions=True)
    await asyncio.gather(doomed, granted, return_exceptions=True)
    assert gate._free == 2 and not gate._waiting


def test_worker_processes_are_capped_at_the_cpu_count(monkeypatch) -> None:
    monkeypatch.setattr(os, "cpu_count", lambda: 2)
    assert [worker_processes(n) for n in (1, 2, 4, 16)] == [1, 2, 2, 2]
    monkeypatch.setattr(os, "cpu_count", lambda: None)
    assert worker_processes(4) == 1


def test_a_frames_pairs_are_split_into_one_part_per_worker_covering_each_pair_once() -> None:
    assert match_parts(11, 2) == [(0, 6), (6, 11)]
    assert match_parts(9, 4) == [(0, 3), (3, 6), (6, 9)]  # at least 3 pairs a part
    assert match_parts(5, 2) == [(0, 5)] and match_parts(1, 2) == [(0, 1)] and match_parts(8, 1) == [(0, 8)]
    for n in range(0, 30):
        for w in (1, 2, 3, 4):
            parts = match_parts(n, w)
            assert [i for a, b in parts for i in range(a, b)] == list(range(n)) and len(parts) <= w
