"""``n3dr reconstruct SESSION --preset test`` end to end: non-RT SfM, fusion, NeRF, world-frame exports, report."""

from __future__ import annotations

import json

import numpy as np
import pytest
from fusion_helpers import copy_session

from n3dr.cli import main
from n3dr.nerf.data import load_transforms


@pytest.mark.slow  # ~30 s on 2 loaded cores (SfM of 40 images + the test preset)
def test_reconstruct_session_end_to_end(optitrack_session, tmp_path, capsys):
    s = copy_session(optitrack_session, tmp_path / "s", with_sfm=False)  # no near-RT model: the non-RT SfM runs
    with open(s / "journal.jsonl", "a") as f:
        f.write('{"t": 1800000100.0, "event": "wayp')  # the daemon was killed mid-append
    rc = main(["reconstruct", str(s), "--preset", "test", "--threads", "1",
               "--set", "nerf.video_frames=2", "--set", "sfm.workers=2"])
    assert rc == 0
    out = s / "nerf"
    err = capsys.readouterr().err
    assert "non-RT SfM of 40 images" in err and "torn last line" in err
    # every image taken, with its pose source, in the world frame; the file round-trips through our loader
    doc = json.loads((out / "transforms.json").read_text())
    assert doc["n3dr"]["frame"] == "world" and doc["n3dr"]["pose_source"] == "fused"
    assert len(doc["frames"]) == 40 and all(fr["pose_source"] in ("sfm", "uav") for fr in doc["frames"])
    assert sorted(fr["session_file"] for fr in doc["frames"]) == sorted(
        json.loads(line)["file"] for line in (s / "frames.jsonl").read_text().splitlines())
    loaded = load_transforms(out / "transforms.json")
    assert len(loaded) == 40 and loaded.meta["pose_source"] == "fused" and len(loaded.meta["frame_pose_sources"]) == 40
    truth = {json.loads(ln)["file"]: np.asarray(json.loads(ln)["T_world_cam"]) for ln in (s / "truth" / "frames.jsonl").read_text().splitlines()}
    err_m = [np.linalg.norm(T[:3, 3] - truth[fr["session_file"]][:3, 3]) for T, fr in zip(loaded.T_world_cam, doc["frames"], strict=True)]
    assert np.sqrt(np.mean(np.square(err_m))) < 0.01  # OptiTrack: the 1 cm
    m = json.loads((out / "metrics.json").read_text())
    assert set(m["timings_s"]) >= {"sfm_s", "fusion_s", "nerf_train_s", "nerf_eval_export_s", "total_s"}
    # after training: each phase's start line in the log, in order, and its time within nerf_eval_export_s
    lines = err.splitlines()
    at = [next((i for i, ln in enumerate(lines) if f"] {lab}: " in ln), None) for lab in ("held-out", "video", "point cloud", "mesh")]
    assert None not in at and at == sorted(at), err
    assert "held-out: 4 views" in lines[at[0]] and "video: 2 frames" in lines[at[1]]
    ph = m["timings_s"]["nerf_eval_export_phases_s"]
    assert set(ph) == {"eval_s", "video_s", "cloud_s", "mesh_s"} and all(v >= 0.0 for v in ph.values()), ph
    assert ph == m["phases_s"] and sum(ph.values()) <= m["timings_s"]["nerf_eval_export_s"] + 0.01, m["timings_s"]
    assert "nerf_eval_export_s " in err and "(eval " in err  # the done line's breakdown
    assert m["fusion"]["images_used"] == m["fusion"]["images_taken"] == 40 and m["test"]["n_views"] == 4
    for name in ("colmap_world/images.bin", "sparse_world.ply", "point_cloud.ply", "fusion.json", "report.md",
                 "report/tracks.png", "report/residuals.png", "report/renders.png", "report/timings.png",
                 "transforms_refined.json", "dataset/transforms_test.json"):
        assert (out / name).exists(), name
    report = (out / "report.md").read_text()
    assert "![tracks](report/tracks.png)" in report and "UAV | images" in report
    assert "NeRF evaluation + export" in report and "held-out evaluation" in report
    # the sparse cloud is in the world frame: its object points sit around the object centre (0, 0, 1)
    import open3d as o3d

    pts = np.asarray(o3d.io.read_point_cloud(str(out / "sparse_world.ply")).points)
    near = pts[np.linalg.norm(pts - [0, 0, 1.0], axis=1) < 0.35]
    assert len(near) > 100
    # n3dr render works on the run folder with the session's cameras
    assert main(["render", str(out), "--cameras", str(out / "dataset" / "transforms_test.json"), "--out", str(tmp_path / "r")]) == 0
    assert len(list((tmp_path / "r").glob("uav*_*.png"))) == 4


def test_training_progress_lines_when_not_on_a_terminal():
    from n3dr.fusion.reconstruct import _progress_lines

    class FakeTrainer:
        elapsed_s = 12.0

        def progress(self) -> float:
            return 0.5

    out: list[str] = []
    _progress_lines(out.append, every_s=0.0)(FakeTrainer(), 40)
    assert out == ["nerf: step 40, 12 s, 50 % of the budget"]


def test_timings_breakdown_is_kept_out_of_the_stage_sums(tmp_path):
    from n3dr.fusion.reconstruct import PHASES_KEY, format_timings, stage_timings
    from n3dr.fusion.report import fig_timings

    t = {"sfm_s": 80.0, "nerf_train_s": 600.0, "nerf_eval_export_s": 90.0,
         PHASES_KEY: {"eval_s": 40.0, "video_s": 20.0, "cloud_s": 22.0, "mesh_s": 5.0}, "total_s": 771.0}
    assert stage_timings(t) == {"sfm_s": 80.0, "nerf_train_s": 600.0, "nerf_eval_export_s": 90.0, "total_s": 771.0}
    assert format_timings(t) == "sfm_s 80, nerf_train_s 600, nerf_eval_export_s 90 (eval 40, video 20, cloud 22, mesh 5), total_s 771"
    (tmp_path / "report").mkdir()
    assert fig_timings(t, tmp_path / "report" / "timings.png") == "![timings](report/timings.png)"
    assert (tmp_path / "report" / "timings.png").stat().st_size > 0
