#!/usr/bin/env python
"""Does the scan see the object? The product path from capture to planner decision, measured.

Per scene and positioning, and per configuration row (``new``: the default configuration;
``before``: the issue's old geometry and pipeline — ``mission.orbit_radius_m = 1.0``,
``altitude_m = 1.0``, fixed ``tau_coverage = 300``, raw point counts, no object ROI — run in the
same script as the baseline):

1. the virtual lab's room renders a static orbit capture with :func:`render_orbit_capture`
   (2 UAVs, ``--images`` images, the orbit :func:`plan_orbit` gives that configuration, the
   lab's camera, ``optitrack`` or ``loco`` positioning noise on the recorded poses);
2. the capture is replayed through the near-RT :class:`SfmPipeline` exactly as
   ``n3dr sfm --session`` does (pose priors and the object box from the session) — the full
   orbit, and the half orbit of UAV 0 (its first half turn: the first half of its images);
3. the final cloud (``points.ply``: the object's cloud with the ROI on, every point without)
   is scored against ``truth/object.ply`` in the world frame with
   :func:`n3dr.evaluate.cloud.cloud_scores` (with ``loco`` also after removing the mean
   camera-centre offset against ``truth/frames.jsonl``, labelled ``*_offset_removed``), and
   the planner (Algorithm 1, the configuration's settings, the session's orbit.json, the
   registered cameras) scores the regions: S_k, τ_k, terminate, and on the half orbit which
   regions it flags beside the regions no camera of the half orbit was in.

    .venv/bin/python scripts/bench_scan.py --json bench_scan.json [--scenes printed,tall]
        [--positioning optitrack,loco] [--rows new,before] [--images 200]

The figures are counts and fractions, not timings (``wall_s`` and the replay's merge latency at
full replay speed are there for orientation only). Run under ``flock /tmp/n3dr-cpu.lock``.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROWS: dict[str, list[str]] = {
    "new": [],
    "before": [
        "mission.orbit_radius_m=1.0", "mission.altitude_m=1.0", "mission.tau_coverage=300",
        "planning.coverage_voxel_m=0.0001", "planning.visibility_from_cameras=false", "sfm.object_roi=false",
        "sfm.roi_margin_m=0.05",
    ],
    "margin5cm": ["sfm.roi_margin_m=0.05"],
}
"""Configuration rows: ``--set`` expressions on the default configuration. ``before`` counts
raw points (a 0.1 mm voxel keeps every SfM point) with the old fixed τ and the arc visibility
rule; the planner's adaptive clustering cannot be turned off (it applies to both rows).
``margin5cm`` is the default configuration with stop 17's fixed 5 cm ROI margin (the default is
now ``auto``: 1.5 cm for OptiTrack priors)."""


def _truth_centres(cap: Path) -> dict[str, np.ndarray]:
    out = {}
    for line in (cap / "truth" / "frames.jsonl").read_text().splitlines():
        r = json.loads(line)
        out[r["file"].split("images/", 1)[1]] = np.asarray(r["T_world_cam"], float)[:3, 3]
    return out


def _scores(points: np.ndarray, ref: np.ndarray, prefix: str) -> dict[str, Any]:
    from n3dr.evaluate.cloud import cloud_scores

    if len(points) == 0:
        return {f"{prefix}within_1cm": 0, f"{prefix}within_1cm_pct": 0.0,
                f"{prefix}completeness_1cm_pct": 0.0, f"{prefix}completeness_2cm_pct": 0.0}
    sc = cloud_scores(points, ref, (0.01, 0.02))
    return {
        f"{prefix}within_1cm": int(round(sc.accuracy[0] * len(points))),
        f"{prefix}within_1cm_pct": round(100 * sc.accuracy[0], 1),
        f"{prefix}completeness_1cm_pct": round(100 * sc.completeness[0], 1),
        f"{prefix}completeness_2cm_pct": round(100 * sc.completeness[1], 1),
    }


def _plan(cfg: Any, cap: Path, out: Path, n_uavs: int) -> dict[str, Any]:
    from n3dr.planning.coverage import region_of_azimuth
    from n3dr.planning.io import load_coverage_input
    from n3dr.planning.orbit import read_orbit_plan
    from n3dr.planning.policies import decide, opposing_starts, settings_from_config

    inp = load_coverage_input(out / "points.ply", out / "cameras.json")
    settings = settings_from_config(cfg, read_orbit_plan(cap / "orbit.json"))
    states = opposing_starts(settings.geom, n_uavs)
    d = decide(inp, states, settings, policy="algorithm1")
    S = [int(r.points) for r in d.regions]
    tau = [int(r.tau) for r in d.regions]
    flagged = [k for k in range(len(S)) if S[k] < tau[k]]
    cams = json.loads((out / "cameras.json").read_text())["cameras"]
    return {"S_k": S, "tau_k": tau, "terminate": bool(d.terminate), "flagged": flagged,
            "planner_object_points": int(d.counts.get("object", 0)),
            "_geom": settings.geom, "_cams": cams, "_region_of": region_of_azimuth}


def _run_one(cap: Path, cfg: Any, frames_filter: Any, out: Path, ref: np.ndarray, truth: dict[str, np.ndarray],
             positioning: str, n_uavs: int) -> dict[str, Any]:
    from n3dr.nearrt.replay import frames_from_session, replay
    from n3dr.planning.io import load_cloud
    from n3dr.session import Session

    src = frames_from_session(Session.open(cap))
    if frames_filter is not None:
        src = dataclasses.replace(src, frames=[f for f in src.frames if frames_filter(f)])
    shutil.rmtree(out, ignore_errors=True)
    t0 = time.perf_counter()
    st = asyncio.run(replay(src, cfg.sfm, out, progress=False))
    wall = time.perf_counter() - t0
    pts, _ = load_cloud(out / "points.ply")
    row: dict[str, Any] = {
        "images": len(src.frames), "registered": st["registered"], "model_points": st["num_points"],
        "cloud_points": int(len(pts)), "points_in_object": st["points_in_object"], "wall_s": round(wall, 1),
        "merge_latency_max_s": round(max(st["merge_latencies_s"]), 2) if st["merge_latencies_s"] else None,
    }
    row.update(_scores(pts, ref, ""))
    cams = json.loads((out / "cameras.json").read_text())["cameras"]
    if positioning == "loco" and cams:
        off = np.mean([truth[c["name"]] - np.asarray(c["center_m"]) for c in cams if c["name"] in truth], axis=0)
        row["offset_removed_m"] = [round(float(v), 4) for v in off]
        row.update(_scores(pts + off, ref, "offset_removed_"))
    plan = _plan(cfg, cap, out, n_uavs)
    geom, region_of = plan.pop("_geom"), plan.pop("_region_of")
    plan.pop("_cams")
    # regions some camera of this replay was in (azimuth about the object's centre)
    c = np.asarray(geom.centroid_m if geom.centroid_m is not None else geom.center_m, float)
    az = [np.arctan2(truth[f.key][1] - c[1], truth[f.key][0] - c[0]) for f in src.frames if f.key in truth]
    visited = sorted({int(k) for k in region_of(np.mod(np.asarray(az), 2 * np.pi), geom.regions, geom.offset_rad)})
    plan["unvisited"] = [k for k in range(geom.regions) if k not in visited]
    row.update(plan)
    return row


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", type=Path, help="write the results here")
    ap.add_argument("--scenes", default="printed", help="comma-separated scenes (printed, tall, spot)")
    ap.add_argument("--positioning", default="optitrack", help="comma-separated: optitrack, loco")
    ap.add_argument("--rows", default="new,before", help="comma-separated configuration rows: " + ", ".join(ROWS))
    ap.add_argument("--images", type=int, default=200, help="images of the full orbit (2 UAVs)")
    ap.add_argument("--no-half", action="store_true", help="skip the half orbit")
    ap.add_argument("--workdir", type=Path, help="keep captures and replays here (default: a temporary folder)")
    ap.add_argument("--append", action="store_true", help="add the results to those already in --json")
    ap.add_argument("--set", dest="sets", action="append", default=[], help="extra config override for every row")
    args = ap.parse_args(argv)

    from n3dr.config import load_config
    from n3dr.planning.io import load_cloud
    from n3dr.sim.dataset import render_orbit_capture

    work = args.workdir or Path(tempfile.mkdtemp(prefix="bench_scan_"))
    work.mkdir(parents=True, exist_ok=True)
    results: list[dict[str, Any]] = []
    if args.append and args.json and args.json.exists():
        results = json.loads(args.json.read_text())["results"]
    for scene in args.scenes.split(","):
        for pos in args.positioning.split(","):
            for name in args.rows.split(","):
                cfg = load_config(sets=ROWS[name] + args.sets)
                # rows that fly the same orbit share one capture (only the replays differ)
                geom = "before" if any(x.startswith("mission.") for x in ROWS[name]) else "new"
                cap = work / f"{scene}_{pos}_{geom}" / "capture"
                rdir = work / f"{scene}_{pos}_{name}"
                t0 = time.perf_counter()
                if not (cap / "truth" / "transforms.json").exists():
                    shutil.rmtree(cap, ignore_errors=True)
                    render_orbit_capture(cap, scene=scene, n_images=args.images, n_uavs=2, positioning=pos,
                                         seed=0, sections=cfg.mission.regions, config=cfg)
                render_s = time.perf_counter() - t0
                orbit = json.loads((cap / "orbit.json").read_text())
                ref, _ = load_cloud(cap / "truth" / "object.ply")
                truth = _truth_centres(cap)
                head = {"scene": scene, "positioning": pos, "row": name, "sets": ROWS[name] + args.sets,
                        "radius_m": round(orbit["radius_m"], 3), "ring_altitudes_m": [round(a, 3) for a in orbit["ring_altitudes_m"]],
                        "render_s": round(render_s, 1)}
                full = _run_one(cap, cfg, None, rdir / "full", ref, truth, pos, 2)
                results.append({**head, "orbit": "full", **full})
                _print(results[-1])
                if not args.no_half:
                    # UAV 0's first half turn on every ring: it starts at azimuth 0 (true centres)
                    c = np.asarray(orbit["center_m"], float)

                    def first_half(f: Any, c: np.ndarray = c, truth: dict = truth) -> bool:
                        x, y = truth[f.key][:2] - c[:2]
                        return f.uav == 0 and 0.0 <= float(np.mod(np.arctan2(y, x), 2 * np.pi)) < np.pi

                    half = _run_one(cap, cfg, first_half, rdir / "half", ref, truth, pos, 1)
                    results.append({**head, "orbit": "half (UAV 0)", **half})
                    _print(results[-1])
                if args.json:
                    args.json.write_text(json.dumps({"results": results}, indent=1))
    if args.json:
        print(f"wrote {args.json}")
    return 0


def _print(r: dict[str, Any]) -> None:
    keys = ("scene", "positioning", "row", "orbit", "radius_m", "images", "registered", "model_points", "cloud_points",
            "within_1cm", "within_1cm_pct", "completeness_1cm_pct", "completeness_2cm_pct",
            "offset_removed_within_1cm_pct", "offset_removed_completeness_1cm_pct",
            "S_k", "tau_k", "terminate", "flagged", "unvisited", "wall_s")
    print("  ".join(f"{k}={r[k]}" for k in keys if k in r), flush=True)


if __name__ == "__main__":
    sys.exit(main())
