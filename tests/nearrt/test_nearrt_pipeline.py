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
    # Object-focused (the session's orbit.json gives the box, its poses the ROIs): every frame
    # had a ROI, merges report the points inside the object's box, and points.ply is the
    # object's cloud (inside the box grown by the crop margin) while model/ keeps everything.
    assert stats["roi_frames"] == 60
    assert all(u["points_in_object"] >= 0 for u in ups) and ups[-1]["points_in_object"] > 0
    from n3dr.planning.io import load_cloud

    center, half = source.object_box_m
    pts, _ = load_cloud(out / "points.ply")
    assert len(pts) == stats["object_points"] > 0
    assert np.all(np.abs(pts - center) <= half + SfmConfig().object_crop_margin_m + 1e-4)
    assert stats["num_points"] > len(pts)
    # On the object: after removing the Loco bias (mean registered-centre offset against the
    # truth, as the benchmark does), most of the object cloud lies on the object's surface.
    from n3dr.evaluate.cloud import cloud_scores

    offset = np.mean([truth[c["name"]] - np.asarray(c["center_m"]) for c in cams], axis=0)
    ref, _ = load_cloud(sim_capture / "truth" / "object.ply")
    sc = cloud_scores(pts + offset, ref, (0.01, 0.02))
    print("object cloud", len(pts), "within", sc.accuracy, "completeness", sc.completeness)
    assert sc.accuracy[1] >= 0.5
    # The planner on this complete orbit (the session's orbit, the registered cameras): covered.
    d = _plan(sim_capture, out, 2)
    assert d.terminate, [(r.points, r.tau) for r in d.regions]


def _plan(capture: Path, out: Path, n_uavs: int):
    from n3dr.config import config_from_json
    from n3dr.planning.io import load_coverage_input
    from n3dr.planning.orbit import read_orbit_plan
    from n3dr.planning.policies import decide, opposing_starts, settings_from_config

    cfg = config_from_json(capture / "config.json")
    settings = settings_from_config(cfg, read_orbit_plan(capture / "orbit.json"))
    inp = load_coverage_input(out / "points.ply", out / "cameras.json")
    return decide(inp, opposing_starts(settings.geom, n_uavs), settings, policy="algorithm1")


@pytest.mark.slow
async def test_half_orbit_of_a_real_replay_flags_exactly_the_unseen_regions(sim_capture: Path, tmp_path: Path) -> None:
    """UAV 0's first half turn (azimuth 0 to pi: regions 0 and 1) replayed through the pipeline."""
    import dataclasses

    source = frames_from_session(Session.open(sim_capture))
    half = [f for f in source.frames if f.uav == 0 and int(Path(f.key).stem) < 15]
    assert len(half) == 15
    out = tmp_path / "half"
    stats = await replay(dataclasses.replace(source, frames=half), SfmConfig(workers=4), out, progress=False)
    assert stats["registered"] >= 12 and stats["object_points"] > 0
    d = _plan(sim_capture, out, 1)
    flagged = [r.index for r in d.regions if r.points < r.tau]
    assert flagged == [2, 3], [(r.points, r.tau) for r in d.regions]
    assert not d.terminate and d.plans[0].region in (2, 3)


def test_session_frames_carry_camera_pose_priors_and_the_object_box(sim_capture: Path) -> None:
    from n3dr.planning.orbit import read_orbit_plan

    source = frames_from_session(Session.open(sim_capture))
    box = read_orbit_plan(sim_capture / "orbit.json").object_box_m()
    assert box is not None and source.object_box_m is not None
    assert np.allclose(source.object_box_m[0], box[0]) and np.allclose(source.object_box_m[1], box[1])
    truth = {}
    for line in (sim_capture / "truth" / "frames.jsonl").read_text().splitlines():
        r = json.loads(line)
        truth[r["file"].split("images/", 1)[1]] = np.asarray(r["T_world_cam"])
    for fr in source.frames:
        T, Tt = fr.prior_T_world_cam, truth[fr.key]
        assert T is not None and T.shape == (4, 4)
        # Loco noise: position within 0.2 m, attitude within 5 degrees of the true camera pose
        assert np.linalg.norm(T[:3, 3] - Tt[:3, 3]) < 0.2
        cos = (np.trace(T[:3, :3].T @ Tt[:3, :3]) - 1) / 2
        assert np.degrees(np.arccos(np.clip(cos, -1, 1))) < 5.0


@pytest.mark.slow
async def test_merges_go_on_while_a_resolve_runs_in_the_refiner(sim_capture: Path, tmp_path: Path) -> None:
    """A broken model is re-solved in the refiner process, not on the merge path (#10: a
    re-solve held merges 1.9–2.9 s, and the next one queued behind it up to 6.1 s).

    ``break_min_registered_ratio = 1``: the first merge with an unregistered image asks for a
    re-solve. The refiner is kept busy for ``busy_s`` first, so the re-solve cannot end before
    then; the merges meanwhile are out long before, serving the live model, and say a re-solve
    is running. ``finish`` waits for it and reports its outcome."""
    import asyncio
    import time

    from n3dr.nearrt.pipeline import SfmPipeline

    source = frames_from_session(Session.open(sim_capture))
    pipe = SfmPipeline(SfmConfig(workers=2, break_min_registered_ratio=1.0), work_dir=tmp_path / "work",
                       image_root=source.image_root, merges_dir=tmp_path / "merges",
                       expect_priors=source.expect_priors, object_box_m=source.object_box_m)
    busy_s = 12.0
    arrived: list[tuple[float, object]] = []

    async def consume() -> None:
        while True:
            m = await pipe.next_merge()
            arrived.append((time.monotonic(), m))

    await pipe.start()
    try:
        t_busy = time.monotonic()
        busy = asyncio.create_task(pipe.refiner.run(time.sleep, busy_s))
        consumer = asyncio.create_task(consume())
        for fr in source.frames:
            await pipe.submit(fr)
        final = await pipe.finish(tmp_path / "final")
        await busy
        consumer.cancel()
    finally:
        await pipe.close()
    assert pipe.errors == [] and final.num_reg >= 54
    started = [m for _, m in arrived if m.reason.endswith("re-solve started")]
    assert len(started) == 1 and started[0].resolving and started[0].merge_s < 1.0
    early = [(t, m) for t, m in arrived if t < t_busy + busy_s and m.iteration >= started[0].iteration]
    assert len(early) >= 2, [(round(t - t_busy, 1), m.iteration) for t, m in arrived]  # merges went on
    assert all(m.resolving and not m.resolved_from_scratch for _, m in early)
    assert pipe.resolves == 1 and pipe.timings["resolve_s"] > 0
    assert "re-solve adopted" in final.reason or "kept the live model" in final.reason, final.reason
