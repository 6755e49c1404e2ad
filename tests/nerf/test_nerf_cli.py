"""``n3dr reconstruct`` and ``n3dr render`` end to end on the tiny sphere (test preset)."""

from __future__ import annotations

import json

import cv2

from n3dr.cli import main


def test_reconstruct_then_render_exact_cameras(sphere_dir, tmp_path, capsys):
    run = tmp_path / "run"
    rc = main(["reconstruct", str(sphere_dir), "--preset", "test", "--max-iters", "40", "--out", str(run), "--threads", "1"])
    assert rc == 0
    for name in ("run.json", "metrics.json", "transforms.json", "orbit.mp4"):
        assert (run / name).exists(), name
    m = json.loads((run / "metrics.json").read_text())
    assert m["test"]["n_views"] == 2 and m["test"]["test_poses_refined"] is True
    assert {"psnr", "ssim", "psnr_object"} <= set(m["test"]["mean"])  # 24 px: too small for LPIPS
    refined = json.loads((run / "transforms.json").read_text())
    assert len(refined["frames"]) == 8
    out = tmp_path / "renders"
    assert main(["render", str(run), "--cameras", str(sphere_dir / "transforms_test.json"), "--out", str(out), "--all"]) == 0
    names = sorted(p.name for p in out.iterdir())
    assert names == sorted(f"test_{i:03d}{s}.png" for i in range(2) for s in ("", "_depth", "_depth_mm", "_accumulation"))
    assert cv2.imread(str(out / "test_000.png")).shape == (24, 24, 3)
    assert cv2.imread(str(out / "test_000_depth_mm.png"), cv2.IMREAD_UNCHANGED).dtype.name == "uint16"


def test_session_without_images_is_refused_with_one_line(tmp_path, capsys):
    (tmp_path / "frames.jsonl").write_text("")
    assert main(["reconstruct", str(tmp_path), "--preset", "test"]) == 2
    err = capsys.readouterr().err
    assert "no usable images" in err and "Traceback" not in err and len(err.strip().splitlines()) == 1


def test_render_of_missing_run_is_an_error(tmp_path, capsys):
    assert main(["render", str(tmp_path), "--cameras", str(tmp_path / "c.json"), "--out", str(tmp_path / "o")]) == 2
    assert "not a NeRF run folder" in capsys.readouterr().err



PHASE_LABELS = ("held-out", "video", "point cloud", "mesh")


def test_reconstruct_reports_each_post_training_phase(sphere_dir, tmp_path, monkeypatch):
    """After training every phase gives a start line, k/n lines and a done line, in order; metrics.json times them."""
    import io
    import time

    from rich.console import Console

    import n3dr.nerf.progress as P
    from n3dr.nerf.config import NerfConfig
    from n3dr.nerf.pipeline import reconstruct

    monkeypatch.setattr(P, "EVERY_S", 0.0)  # a periodic line after every view/frame (these tiny phases last < 1 s)
    lines: list[tuple[float, str]] = []
    cfg = NerfConfig(preset="test", max_iters=300, threads=1, video_frames=3, point_cloud_views=4, export_scale=1.0)
    t0 = time.perf_counter()
    m = reconstruct(sphere_dir, cfg, tmp_path / "run", console=Console(file=io.StringIO()),
                    progress=lambda s: lines.append((time.perf_counter(), s)))
    wall_s = time.perf_counter() - t0
    msgs = [s for _, s in lines]
    assert m["export"].get("points", 0) >= 100, m["export"]  # the mesh phase ran (not "skipped")
    # each phase: its start line (what, how many), then k/n lines, then its done line; the phases in order
    starts = [next(i for i, s in enumerate(msgs) if s.startswith(f"{lab}: ")) for lab in PHASE_LABELS]
    ends = [next(i for i, s in enumerate(msgs) if s.startswith(f"{lab}: done in ")) for lab in PHASE_LABELS]
    assert [i for pair in zip(starts, ends, strict=True) for i in pair] == sorted(starts + ends), msgs
    assert msgs[starts[0]].startswith("held-out: 2 views, 24x24 px, pose refinement 20 iters")
    assert msgs[starts[1]] == "video: 3 frames, 24x24 px → orbit.mp4"
    assert msgs[starts[2]] == "point cloud: 4 views, 24x24 px, multi-view check"
    assert msgs[starts[3]].startswith(f"mesh: {m['export']['points_raw']} points, outlier removal")
    for lab, n, unit in (("held-out", 2, "views"), ("video", 3, "frames"), ("point cloud", 4, "views")):
        ticks = [s.split(": ")[1].split(" ")[0] for s in msgs if s.startswith(f"{lab}: ") and f"/{n} {unit}, " in s]
        assert ticks == [f"{k}/{n}" for k in range(1, n + 1)], msgs
    assert "held-out: 1/20 pose-refinement iters, 0 s" in msgs
    # phase timings: all four, each spanning its own lines, together within the time spent after training
    ph = m["phases_s"]
    assert list(ph) == ["eval_s", "video_s", "cloud_s", "mesh_s"] and all(v > 0.0 for v in ph.values()), ph
    for key, s, e in zip(ph, starts, ends, strict=True):
        assert lines[e][0] - lines[s][0] <= ph[key] + 1e-3, (key, ph)
    assert sum(ph.values()) <= wall_s - m["train"]["elapsed_s"], (ph, wall_s, m["train"])
    assert json.loads((tmp_path / "run" / "metrics.json").read_text())["phases_s"] == ph
