"""Merge scheduling of ``SfmPipeline`` around a running merge (no SfM processes: ``_merge`` replaced)."""

from __future__ import annotations

import asyncio
import time
from pathlib import Path

from n3dr.nearrt.config import SfmConfig
from n3dr.nearrt.pipeline import SfmPipeline, _Pending
from n3dr.nearrt.records import Frame


def test_a_run_end_during_a_merge_merges_right_after_it(tmp_path: Path) -> None:
    """A UAV's run of new images ends (``run_end``) while a merge runs: its one pending image
    merges as soon as that merge is done, not at some later trigger (session 21: such images waited
    for the next ``sfm.min_merge_images`` or the idle merge). A ``last_image`` during a merge still
    waits for ``sfm.min_merge_images`` (the static orbit's rule: the images join the next merge)."""

    async def body() -> list[tuple[str, list[str]]]:
        sfm = SfmPipeline(SfmConfig(), work_dir=tmp_path / "w", image_root=tmp_path, merges_dir=tmp_path / "m")
        gate = asyncio.Event()
        done: list[tuple[str, list[str]]] = []

        async def fake_merge(trigger: str, batch: list[_Pending], t_trigger: float) -> None:
            if not done:
                await gate.wait()  # the first merge runs until released
            done.append((trigger, [p.frame.key for p in batch]))

        sfm._merge = fake_merge  # type: ignore[method-assign]
        loop = asyncio.get_running_loop()

        def pending(uav: int, key: str) -> None:
            sfm.trigger.on_frame(uav, 0, time.monotonic())
            sfm.trigger.count()
            sfm._since_merge.append(_Pending(Frame(key, key, uav, 0), time.monotonic(), loop.create_future(),
                                             loop.create_future(), None))

        task = asyncio.create_task(sfm._merge_loop())
        pending(0, "a")
        sfm._schedule_merge("last_image")
        await asyncio.sleep(0.01)  # merge 1 runs
        pending(1, "b")
        sfm.note_last_image(1, min_images=1)  # static's rule: waits
        sfm.note_last_image(1, min_images=1, trigger="run_end")
        await asyncio.sleep(0.01)
        assert len(done) == 0 and sfm._deferred_trigger == "run_end"
        gate.set()
        for _ in range(50):
            await asyncio.sleep(0.01)
            if len(done) == 2:
                break
        pending(0, "c")
        sfm.note_last_image(0, min_images=1)  # no merge running now: merges at once
        await asyncio.sleep(0.05)
        task.cancel()
        return done

    done = asyncio.run(body())
    assert done == [("last_image", ["a"]), ("run_end", ["b"]), ("last_image", ["c"])]


def test_frames_registered_while_a_merge_waits_join_it(tmp_path: Path) -> None:
    """The other UAV's image of the same moment arrives just after a merge was triggered; by the time
    the merge's own image is registered it is registered too, so the live model this merge writes
    holds it: it joins the merge (no later merge of its own, which its UAV's run end would trigger a
    second or more later, session 25's demo), while an image still in flight stays pending. The
    merge's latency stays that of its own last image."""
    from n3dr.nearrt.jobs import MergeReport

    async def body():
        sfm = SfmPipeline(SfmConfig(), work_dir=tmp_path / "w", image_root=tmp_path, merges_dir=tmp_path / "m")
        calls: list[str] = []

        async def fake_owner(method: str, *args):
            calls.append(method)
            if method == "merge":
                it, out = args
                return MergeReport(it, out, 3, 2, 10, 0.2, "priors", 0.001, False, "", 0.01)
            return None

        sfm._owner = fake_owner  # type: ignore[method-assign]
        loop = asyncio.get_running_loop()

        def pending(uav: int, key: str, t_in: float) -> _Pending:
            sfm.trigger.on_frame(uav, 0, t_in)
            sfm.trigger.count()
            p = _Pending(Frame(key, key, uav, 0), t_in, loop.create_future(), loop.create_future(), None)
            sfm._since_merge.append(p)
            return p

        t0 = time.monotonic()
        a = pending(0, "a", t0 - 0.5)  # the merge's own image, registration still running
        batch = sfm._take_batch()
        b = pending(1, "b", t0 - 0.4)  # the other UAV's image: submitted after the trigger
        c = pending(1, "c", t0 - 0.1)  # a later one, still in flight when the merge runs
        task = asyncio.create_task(sfm._merge("last_image", batch, t0 - 0.45))
        await asyncio.sleep(0.02)
        assert calls == []  # the merge waits for its own image
        b.done.set_result(None)
        a.done.set_result(None)
        m = await asyncio.wait_for(task, 5.0)
        c.done.set_result(None)
        return m, [p.frame.key for p in sfm._since_merge], calls

    m, left, calls = asyncio.run(body())
    assert calls[:1] == ["merge"]
    assert m.n_images == 2  # a and b
    assert left == ["c"]  # c is pending for the next merge
    assert 0.45 < m.latency_s < 1.5  # from a's arrival (0.5 s before), not b's
    assert abs(m.trigger_delay_s - 0.05) < 0.01
