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
