"""Processes dying mid-capture: the owner and a worker are killed; nothing is lost."""

from __future__ import annotations

import asyncio
import os
import signal
from pathlib import Path

import pytest

from n3dr.nearrt.config import SfmConfig
from n3dr.nearrt.pipeline import Frame, SfmPipeline


@pytest.mark.slow
async def test_owner_and_worker_deaths_are_survived(fox_dir: Path, tmp_path: Path) -> None:
    images = sorted((fox_dir / "images").glob("*.jpg"))[:24]
    frames = [Frame(p.name, str(p), 0, i // 12) for i, p in enumerate(images)]
    pipe = SfmPipeline(SfmConfig(workers=2), work_dir=tmp_path / "work", image_root=fox_dir / "images",
                       merges_dir=tmp_path / "merges", expect_priors=False)
    await pipe.start()
    try:
        for f in frames[:12]:
            await pipe.submit(f)
        first = await pipe.merge_now()
        assert first is not None
        if first.num_reg < 8:
            # the live model broke (a poor first pair, depending on which images were in when the owner
            # first registered): the merge served it and asked for a re-solve off the merge path
            assert first.resolving, first.reason
            await pipe.wait_refiner()
        assert len(pipe.registered) >= 8
        # kill the owner (it holds the database and the live model) and one worker
        os.kill(pipe.owner.pids()[0], signal.SIGKILL)
        os.kill(pipe.workers.pids()[0], signal.SIGKILL)
        await asyncio.sleep(0.2)
        for f in frames[12:]:
            await pipe.submit(f)
        final = await pipe.finish(tmp_path / "final")
    finally:
        await pipe.close()
    assert pipe.owner.restarts >= 1 and pipe.workers.restarts >= 1
    assert pipe.errors == []
    # every image went through; the restored owner kept the database and the last model
    assert final.num_images == 24
    assert final.num_reg >= 22
    assert not [s for s in pipe.skipped if s["what"] == "image"]
