#!/usr/bin/env python
"""Fusion benchmark: fused camera centres, images used, world-frame clouds, NeRF on a session, time split.

    python scripts/bench_fusion.py [--json PATH] [--part poses|nerf|all] [--n-images 250]
        [--nerf-minutes 10] [--fscore-minutes 3] [--work DIR]

Sessions come from ``n3dr.sim.dataset.render_orbit_capture`` (the lab's room, two UAVs, the
planned orbit), seed 0.

* ``poses``: for ``printed`` with ``optitrack`` and with ``loco`` noise, the non-RT SfM and
  fusion of every image: fused centre RMSE against ``truth/frames.jsonl`` (goals ≤ 1 cm with
  optitrack, ≤ σ/2 of the UWB noise with loco), images used / taken, the raw positioning error
  of the same frames beside it, and the same for every 10th image de-registered from the model
  (as if SfM had not registered it: the UAV-pose fallback). The sparse SfM cloud in the world
  frame against ``truth/object.ply`` (accuracy / completeness / F-score at 1 and 2 cm, points
  inside the mission's object box + 2 cm).
* ``nerf``: ``n3dr reconstruct SESSION --preset cpu`` on ``printed`` (``--nerf-minutes``, the
  issue's 10 minutes) and ``tall`` (``--fscore-minutes``) with ``optitrack`` (``--nerf-positioning
  loco``: Loco sessions, the cloud also scored after n3dr evaluate's alignment): held-out
  object PSNR (pixels of the object mask, ray-cast from ``truth/object_mesh.ply`` at the true
  pose), full-frame PSNR / SSIM / LPIPS, the world-frame ``point_cloud.ply`` inside the object box
  against ``truth/object.ply`` (no alignment), and the time split SfM / fusion / NeRF / export.
* ``loco-missions``: ``n3dr fly --sim --positioning loco`` (the closed loop, defaults) for each
  of ``--seeds``, then ``fuse_session``: fused centre RMSE against the goal σ/2 per mission and
  over the missions, the mission's duration, each UAV's mean positioning bias, and the error
  expected from the lab's bias model (below). The offline capture of ``poses`` lasts 25 s, so
  its fused error is the two UAVs' bias at take-off; a mission lasts minutes, and the world
  frame the fusion fits averages the slowly drifting bias over it.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("MALLOC_MMAP_MAX_", "0")

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def load_avg() -> float:
    return os.getloadavg()[0]


def make_session(work: Path, scene: str, positioning: str, n_images: int) -> Path:
    from n3dr.sim.dataset import render_orbit_capture

    path = work / f"{scene}_{positioning}_{n_images}"
    if (path / "frames.jsonl").exists():
        return path
    return render_orbit_capture(path, scene=scene, n_images=n_images, positioning=positioning, seed=0)


def raw_vectors(session: Path, truth: dict, mount) -> dict[str, tuple[int, np.ndarray]]:
    """(uav, UAV-reported camera position (body ∘ configured mount) minus the true centre) per file."""
    from n3dr.fusion.fuse import body_pose
    from n3dr.session import Session

    recs, _ = Session.open(session).read_frames()
    out = {}
    for r in recs:
        T = body_pose(r)
        if T is not None and r.file in truth:
            out[r.file] = (r.uav, (T @ mount)[:3, 3] - truth[r.file][:3, 3])
    return out


def after_sim3_to_truth(result, truth: dict, files: list[str] | None = None) -> float | None:
    """Centre RMSE once the fused centres are Sim3-fit to the true ones (the shape error, bias removed)."""
    from n3dr.geometry import umeyama

    fr = [f for f in result.frames if f.file in truth]
    src = np.array([f.T_world_cam[:3, 3] for f in fr])
    dst = np.array([truth[f.file][:3, 3] for f in fr])
    sc, R, t = umeyama(src, dst)
    e = np.linalg.norm(sc * src @ R.T + t - dst, axis=1)
    if files is not None:
        keep = {f: i for i, f in enumerate(x.file for x in fr)}
        e = e[[keep[f] for f in files if f in keep]]
    return rmse(e)


def in_box(points: np.ndarray, bbox: np.ndarray, margin_m: float = 0.02) -> np.ndarray:
    lo, hi = np.asarray(bbox[0]) - margin_m, np.asarray(bbox[1]) + margin_m
    return points[np.all((points >= lo) & (points <= hi), axis=1)]


def cloud_figures(points: np.ndarray, session: Path, bbox: np.ndarray, aligned: bool = False) -> dict:
    """Scores in the world frame (no alignment of ours) and, with ``aligned``, after n3dr evaluate's similarity."""
    import open3d as o3d

    from n3dr.evaluate.cloud import cloud_scores

    ref = np.asarray(o3d.io.read_point_cloud(str(session / "truth" / "object.ply")).points)
    p = in_box(points, bbox)
    if len(p) == 0:
        return {"n_points": 0}
    out = cloud_scores(p, ref, (0.01, 0.02)).to_dict()
    if aligned:
        from n3dr.evaluate.align import align_similarity, apply_similarity

        al = align_similarity(p, ref)
        out["after_evaluate_alignment"] = {**cloud_scores(apply_similarity(al.T, p), ref, (0.01, 0.02)).to_dict(),
                                           "alignment_translation_m": float(np.linalg.norm(al.t + (al.T[:3, :3] - np.eye(3)) @ p.mean(0))),
                                           "alignment_scale": al.scale, "alignment": al.candidate}
    return out


def rmse(v) -> float | None:
    v = np.asarray(list(v), float)
    return float(np.sqrt(np.mean(v**2))) if len(v) else None


def bench_poses(work: Path, n_images: int) -> dict:
    import pycolmap

    from n3dr.config import load_config
    from n3dr.fusion.fuse import centre_errors, configured_mount, fuse_session, read_truth_frames
    from n3dr.session import Session

    cfg = load_config()
    out: dict = {}
    for positioning in ("optitrack", "loco"):
        t0 = time.perf_counter()
        s = make_session(work, "printed", positioning, n_images)
        render_s = time.perf_counter() - t0
        truth = read_truth_frames(s)
        la = load_avg()
        t1 = time.perf_counter()
        r = fuse_session(s, cfg=cfg.fusion, sfm_cfg=cfg.sfm, work_dir=s / "nerf" / "sfm", log=print)
        wall = time.perf_counter() - t1
        e = centre_errors(r, truth)
        vec = raw_vectors(s, truth, configured_mount(Session.open(s)))
        raw = {f: float(np.linalg.norm(v)) for f, (_, v) in vec.items()}
        # every 10th image de-registered: the UAV-pose fallback (with the local bias correction)
        rec = pycolmap.Reconstruction(str(r.model_dir))
        drop = [f.file for i, f in enumerate(r.frames) if i % 10 == 5]
        for f in drop:
            im = rec.find_image_with_name(f.removeprefix("images/"))
            if im is not None:
                rec.deregister_frame(im.frame_id)
        dd = s / "nerf" / "model_dropped"
        dd.mkdir(parents=True, exist_ok=True)
        rec.write(str(dd))
        r2 = fuse_session(s, cfg=cfg.fusion, model_dir=dd)
        fb = {f.file: f for f in r2.frames}
        e_drop = [np.linalg.norm(fb[f].T_world_cam[:3, 3] - truth[f][:3, 3]) for f in drop if f in fb]
        r3 = fuse_session(s, cfg=cfg.fusion, model_dir=dd, pose_source="uav")
        e_uav = centre_errors(r3, truth)
        bias, per_uav = {}, {}
        for k in sorted({u for u, _ in vec.values()}):
            v = np.array([d for u, d in vec.values() if u == k])
            per_uav[str(k)] = rmse(np.linalg.norm(v, axis=1))
            bias[str(k)] = np.mean(v, axis=0).tolist()
        e_d = np.asarray(e_drop)
        p_d = np.array([raw[f] for f in drop if f in raw])
        out[positioning] = {
            "images_taken": r.n_taken, "images_used": len(r.frames), "registered": r.n_registered,
            "frames_by_source": r.summary()["frames_by_source"], "sfm_source": r.sfm_source,
            "fused_centre_rmse_m": rmse(e), "fused_centre_max_m": float(e.max()),
            "positioning_rmse_m": rmse(raw.values()), "positioning_rmse_per_uav_m": per_uav,
            "positioning_mean_bias_per_uav_m": bias,
            "fused_rmse_after_sim3_to_truth_m": after_sim3_to_truth(r, truth),
            "sim3": r.sim3.to_dict(), "alignment": r.alignment, "residuals_per_uav": r.residuals_per_uav,
            "mount": r.mount.to_dict(),
            "dropped_every_10th": {"n": len(e_drop), "fused_rmse_m": rmse(e_d), "fused_median_m": float(np.median(e_d)),
                                   "positioning_rmse_m": rmse(p_d), "positioning_median_m": float(np.median(p_d)),
                                   "fused_over_positioning_rmse": rmse(e_d) / rmse(p_d),
                                   "after_sim3_to_truth_rmse_m": after_sim3_to_truth(r2, truth, drop)},
            "uav_pose_source_rmse_m": rmse(e_uav),
            "sparse_cloud_world": cloud_figures(r.sparse_points_m, s, r.object_bbox_m, aligned=True) if r.sparse_points_m is not None else None,
            "timings_s": {"render_s": render_s, "sfm_s": r.timings_s.get("sfm_s"), "fusion_s": r.timings_s.get("fusion_s"),
                          "fuse_session_wall_s": wall},
            "load_avg_before": la, "load_avg_after": load_avg(),
        }
        print(json.dumps({positioning: {k: out[positioning][k] for k in ("fused_centre_rmse_m", "positioning_rmse_m",
                                                                          "images_used", "images_taken", "dropped_every_10th")}}))
    return out


def expected_mean_bias_rms_m(duration_s: float, n_uavs: int, bias_std_m: float, bias_tau_s: float) -> float:
    """RMS length of the time-and-UAV mean of the virtual lab's Loco bias over a flight.

    Each axis of each UAV's bias is an OU process (n3dr.sim.estimator); the UAVs are
    independent (variance ÷ n), three axes (× 3). A world frame fitted to the UAVs' positions
    over the flight inherits that mean.
    """
    from n3dr.sim.estimator import ou_window_mean_std

    return float(np.sqrt(3.0 / n_uavs) * ou_window_mean_std(bias_std_m, bias_tau_s, duration_s))


def truth_by_stamp(session: Path) -> dict[str, np.ndarray]:
    """True camera pose per stored image of a mission session: the lab's truth frame of the same
    UAV nearest the image's capture stamp (the lab records every streamed frame; the daemon
    stores some; stamps agree within a few ms)."""
    from n3dr.session import Session, read_jsonl

    truth = read_jsonl(session / "truth" / "frames.jsonl").records
    by_uav: dict[int, tuple[np.ndarray, list]] = {}
    for k in sorted({int(d["uav"]) for d in truth}):
        ds = sorted((d for d in truth if int(d["uav"]) == k), key=lambda d: d["t_capture"])
        by_uav[k] = (np.array([d["t_capture"] for d in ds]), ds)
    recs, _ = Session.open(session).read_frames()
    out = {}
    for r in recs:
        if r.uav not in by_uav:
            continue
        ts, ds = by_uav[r.uav]
        i = int(np.clip(np.searchsorted(ts, r.t_capture), 1, len(ts) - 1))
        j = i if abs(ts[i] - r.t_capture) < abs(ts[i - 1] - r.t_capture) else i - 1
        if abs(ts[j] - r.t_capture) < 0.05:
            out[r.file] = np.asarray(ds[j]["T_world_cam"], float)
    return out


def bench_loco_missions(work: Path, seeds: list[int], max_images: int) -> dict:
    """Closed-loop missions with Loco noise (one per seed), each fused: the world-frame error over missions."""
    import subprocess

    from n3dr.config import load_config
    from n3dr.fusion.fuse import centre_errors, configured_mount, fuse_session
    from n3dr.session import Session
    from n3dr.sim.estimator import EstimatorParams

    cfg = load_config()
    p = EstimatorParams(positioning="loco")  # the lab's Loco model (n3dr.sim.lab uses its defaults)
    sigma_m = float(np.sqrt(3 * (p.bias_std_m**2 + p.noise_std_m**2)))  # per-sample 3D RMS, outliers aside
    rows = []
    for seed in seeds:
        sessions = work / f"loco_missions_{max_images}" / f"seed{seed}"
        log = sessions.parent / f"fly_seed{seed}.log"
        done = sorted(sessions.glob("*/frames.jsonl")) if sessions.exists() else []
        if not done:
            sessions.mkdir(parents=True, exist_ok=True)
            cmd = [sys.executable, "-m", "n3dr", "fly", "--sim", "--uavs", "2", "--regions", "4", "--no-tui",
                   "--sessions", str(sessions), "--max-images", str(max_images), "--positioning", "loco",
                   "--set", f"sim.seed={seed}"]
            t0 = time.perf_counter()
            with open(log, "w") as f:
                rc = subprocess.call(cmd, stdout=f, stderr=subprocess.STDOUT)
            print(f"seed {seed}: n3dr fly exit {rc} in {time.perf_counter() - t0:.0f} s ({log})", flush=True)
            done = sorted(sessions.glob("*/frames.jsonl"))
            if not done:
                rows.append({"seed": seed, "error": f"no session (exit {rc}, see {log})"})
                continue
        s = done[-1].parent
        truth = truth_by_stamp(s)
        recs, _ = Session.open(s).read_frames()
        stamps = np.array([r.t_capture for r in recs])
        t1 = time.perf_counter()
        r = fuse_session(s, cfg=cfg.fusion, sfm_cfg=cfg.sfm, work_dir=s / "nerf" / "sfm", log=print)
        wall = time.perf_counter() - t1
        e = centre_errors(r, truth)
        vec = raw_vectors(s, truth, configured_mount(Session.open(s)))
        raw = np.array([np.linalg.norm(v) for _, v in vec.values()])
        bias = {str(k): np.mean([d for u, d in vec.values() if u == k], axis=0).tolist()
                for k in sorted({u for u, _ in vec.values()})}
        mean_bias = np.mean([np.asarray(b) for b in bias.values()], axis=0)
        dur = float(stamps.max() - stamps.min()) if len(stamps) else 0.0
        row = {"seed": seed, "session": str(s), "images_taken": r.n_taken, "images_used": len(r.frames),
               "registered": r.n_registered, "sfm_source": r.sfm_source, "alignment": r.alignment,
               "mission_duration_s": dur, "fused_centre_rmse_m": rmse(e), "fused_centre_max_m": float(e.max()),
               "positioning_rmse_m": rmse(raw), "positioning_mean_bias_per_uav_m": bias,
               "mean_of_uav_biases_norm_m": float(np.linalg.norm(mean_bias)),
               "fused_rmse_after_sim3_to_truth_m": after_sim3_to_truth(r, truth),
               "expected_world_frame_error_m": expected_mean_bias_rms_m(dur, len(bias), p.bias_std_m, p.bias_tau_s),
               "goal_m": rmse(raw) / 2, "fuse_session_wall_s": wall}
        row["goal_met"] = bool(row["fused_centre_rmse_m"] <= row["goal_m"])
        rows.append(row)
        print(json.dumps({k: row[k] for k in ("seed", "mission_duration_s", "images_used", "registered",
                                              "fused_centre_rmse_m", "positioning_rmse_m", "goal_m",
                                              "expected_world_frame_error_m", "goal_met")}), flush=True)
    ok = [x for x in rows if "fused_centre_rmse_m" in x]
    summary = {}
    if ok:
        fused = np.array([x["fused_centre_rmse_m"] for x in ok])
        pos = np.array([x["positioning_rmse_m"] for x in ok])
        summary = {"missions": len(ok), "fused_rms_over_missions_m": rmse(fused),
                   "positioning_rms_over_missions_m": rmse(pos), "goal_m": rmse(pos) / 2,
                   "goal_met_over_missions": bool(rmse(fused) <= rmse(pos) / 2),
                   "missions_meeting_goal": int(sum(x["goal_met"] for x in ok)),
                   "expected_world_frame_error_m": rmse([x["expected_world_frame_error_m"] for x in ok])}
    return {"max_images": max_images, "seeds": seeds, "sigma_model_m": sigma_m, "bias_std_m": p.bias_std_m,
            "bias_tau_s": p.bias_tau_s, "missions": rows, "summary": summary}


def object_psnr(run: Path, session: Path, metrics: dict) -> dict:
    """Held-out PSNR over the object's pixels (mask ray-cast from truth/object_mesh.ply at the true pose)."""
    import cv2
    import open3d as o3d

    from n3dr.evaluate.metrics import psnr
    from n3dr.fusion.fuse import read_truth_frames

    truth = read_truth_frames(session)
    tj = json.loads((run / "dataset" / "transforms_test.json").read_text())
    mesh = o3d.t.geometry.TriangleMesh.from_legacy(o3d.io.read_triangle_mesh(str(session / "truth" / "object_mesh.ply")))
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(mesh)
    vals, fracs = [], []
    for fr in tj["frames"]:
        T = truth[fr["session_file"]]
        w, h = int(fr["w"]), int(fr["h"])
        u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
        d = np.stack([(u - fr["cx"]) / fr["fl_x"], (v - fr["cy"]) / fr["fl_y"], np.ones_like(u)], -1) @ T[:3, :3].T
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        rays = np.concatenate([np.broadcast_to(T[:3, 3], d.shape), d], -1).reshape(-1, 6).astype(np.float32)
        hit = np.isfinite(scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()).reshape(h, w)
        stem = Path(fr["file_path"]).stem
        rend = cv2.imread(str(run / "renders" / "test" / f"{stem}.png"))
        gt = cv2.imread(str((run / "dataset" / fr["file_path"]).resolve()))
        if rend is None or gt is None or not hit.any():
            continue
        if rend.shape != gt.shape:
            rend = cv2.resize(rend, (gt.shape[1], gt.shape[0]), interpolation=cv2.INTER_AREA)
        vals.append(psnr(rend[..., ::-1].astype(np.float32) / 255, gt[..., ::-1].astype(np.float32) / 255, hit))
        fracs.append(float(hit.mean()))
    return {"psnr_object_db": float(np.mean(vals)) if vals else None, "n_views": len(vals),
            "object_pixel_fraction": float(np.mean(fracs)) if fracs else None}


def bench_nerf(work: Path, n_images: int, scene: str, minutes: float, positioning: str = "optitrack") -> dict:
    from rich.console import Console

    from n3dr.config import load_config
    from n3dr.fusion.reconstruct import reconstruct_session

    s = make_session(work, scene, positioning, n_images)
    cfg = load_config(overrides={"nerf.preset": "cpu", "nerf.max_minutes": minutes, "nerf.threads": 2,
                                 "nerf.resume": False})
    run = s / f"nerf_{minutes:g}min"
    prev = s / "nerf" / "sfm"
    if (prev / "fusion_sfm.json").exists():  # the poses part's non-RT SfM of this session: reused (its time is there)
        import shutil

        (run / "sfm").mkdir(parents=True, exist_ok=True)
        for f in ("fusion_sfm.json", "stats.json"):
            shutil.copy(prev / f, run / "sfm" / f)
    la = load_avg()
    t0 = time.perf_counter()
    m = reconstruct_session(s, cfg, run, console=Console(stderr=True))
    wall = time.perf_counter() - t0
    import open3d as o3d

    fus = m["fusion"]
    pc = run / "point_cloud.ply"
    cloud = (cloud_figures(np.asarray(o3d.io.read_point_cloud(str(pc)).points), s, np.asarray(fus["object_bbox_m"]),
                           aligned=positioning == "loco") if pc.exists() else None)
    return {"scene": scene, "positioning": positioning, "object_source": fus.get("object_source"), "nerf_minutes": minutes, "images_taken": fus["images_taken"],
            "images_used": fus["images_used"], "held_out": m.get("test", {}).get("mean"), "object": object_psnr(run, s, m),
            "point_cloud_world": cloud, "timings_s": m["timings_s"], "train": m["train"], "wall_s": wall,
            "load_avg_before": la, "load_avg_after": load_avg()}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", type=Path, help="write the results here")
    ap.add_argument("--part", choices=["poses", "nerf", "all", "loco-missions"], default="all")
    ap.add_argument("--seeds", default="0,1,2", help="loco-missions: virtual-lab seeds, one mission each")
    ap.add_argument("--mission-images", type=int, default=100, help="loco-missions: image budget of each mission")
    ap.add_argument("--n-images", type=int, default=250)
    ap.add_argument("--nerf-minutes", type=float, default=10.0, help="cpu-preset budget on printed (the issue: 10)")
    ap.add_argument("--fscore-minutes", type=float, default=3.0, help="cpu-preset budget on tall (F-score only)")
    ap.add_argument("--scenes", default="printed,tall", help="NeRF part: scenes (first gets --nerf-minutes)")
    ap.add_argument("--nerf-positioning", choices=["optitrack", "loco"], default="optitrack",
                    help="NeRF part: the sessions' positioning noise (loco: world-frame figures and those after n3dr evaluate's alignment)")
    ap.add_argument("--work", type=Path, default=Path("/tmp/n3dr_bench_fusion"))
    a = ap.parse_args(argv)
    a.work.mkdir(parents=True, exist_ok=True)
    res: dict = {"n_images": a.n_images, "cpu_count": os.cpu_count(), "command": " ".join(sys.argv)}
    if a.part in ("poses", "all"):
        res["poses"] = bench_poses(a.work, a.n_images)
    if a.part in ("nerf", "all"):
        res["nerf"] = []
        for i, scene in enumerate(a.scenes.split(",")):
            res["nerf"].append(bench_nerf(a.work, a.n_images, scene, a.nerf_minutes if i == 0 else a.fscore_minutes,
                                          a.nerf_positioning))
            print(json.dumps({k: res["nerf"][-1][k] for k in ("scene", "held_out", "object", "point_cloud_world", "timings_s")}))
    if a.part == "loco-missions":
        res["loco_missions"] = bench_loco_missions(a.work, [int(x) for x in a.seeds.split(",")], a.mission_images)
        print(json.dumps(res["loco_missions"]["summary"]))
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(res, indent=1, default=float))
    print(json.dumps(res, default=float)[:4000])
    return 0


if __name__ == "__main__":
    sys.exit(main())
