"""The streaming pipeline on a simulated two-UAV capture with position priors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from n3dr.nearrt.config import SfmConfig
from n3dr.nearrt.replay import frames_from_session, replay
from n3dr.session import Session


@pytest.mark.slow
async def test_streaming_merges_are_metric_world_frame_and_journaled(sim_capture: Path, tmp_path: Path) -> None:
    session = Session.open(sim_capture)
    source = frames_from_session(session)
    assert len(source.frames) == 60
    out = tmp_path / "out"
    stats = await replay(source, SfmConfig(workers=4), out, progress=False)
    assert stats["errors"] == []
    assert stats["registered"] >= 54  # >= 90% of a clean simulated capture
    assert stats["aligned"] == "priors"
    merges = stats["merges"]
    assert sum(m["trigger"] == "section" for m in merges) >= 2  # UAVs leaving their sections
    assert sum(m["n_images"] for m in merges) == 60  # every image belongs to exactly one merge
    for m in merges:
        d = Path(m["out_dir"])
        if m["num_reg"]:
            assert (d / "model" / "images.bin").exists() and (d / "points.ply").exists()
            cams = json.loads((d / "cameras.json").read_text())
            assert cams["frame"] == "world" and len(cams["cameras"]) == m["num_reg"]
    # Metric, world frame: registered centres vs the true centres, with no fit of ours.
    truth = {}
    for line in (sim_capture / "truth" / "frames.jsonl").read_text().splitlines():
        r = json.loads(line)
        truth[r["file"].split("images/", 1)[1]] = np.asarray(r["T_world_cam"])[:3, 3]
    cams = json.loads((out / "cameras.json").read_text())["cameras"]
    err = np.array([np.linalg.norm(np.asarray(c["center_m"]) - truth[c["name"]]) for c in cams])
    prior_err = np.array([np.linalg.norm(np.asarray(c["prior_m"]) - truth[c["name"]]) for c in cams])
    # Loco priors are biased by ~0.1 m; the Sim3 to them cannot beat that bias, but the
    # model must not add to it (and the points must sit in the same frame).
    assert np.median(err) <= max(0.12, 1.2 * np.median(prior_err))
    # the journal has an sfm_update per merge with its latency
    ups = [json.loads(x) for x in (out / "journal.jsonl").read_text().splitlines() if '"sfm_update"' in x]
    assert len(ups) == len(merges) and all(u["latency_s"] > 0 for u in ups)
    assert ups[-1]["out_dir"].startswith("merges/")
