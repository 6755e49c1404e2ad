#!/usr/bin/env python
"""The mission daemon's benchmark: ``n3dr fly --sim`` end to end, as a user runs it (child processes).

Every run is a real mission in the virtual lab (2 UAVs, R = 4, real cflib over udp://, CPX over
TCP, OptiTrack through motioncapture from the lab's NatNet peer), one after the other. Per run:
images used, flight time, images when the planner terminated, geometric coverage of the true
surface (fraction of points sampled on ``truth/object_mesh.ply`` seen front-facing, unoccluded,
by ≥ 3 registered cameras of the last near-RT merge with ≥ 5° ray spread), completeness of the
last near-RT cloud against ``truth/object.ply`` (fraction within 1 cm, world frame, no
alignment), live loop latency (last image of a merge in → planner decision out) p50/p95 and
images dropped — :func:`n3dr.mission.metrics.mission_report`.

Rows: ``--policies`` × ``--budgets`` × ``--scenes`` × ``--seeds`` with ``--positioning``; one
``loco`` row (algorithm1 at the largest budget) for latency and drops under UWB noise; and an
ingest run (``--ingest-s``): 2 UAVs × 10 fps, every frame journaled and fed to SfM, the daemon's
resident memory (with its SfM processes) sampled every 5 s. The static orbit in the same run is
the baseline; the goal "dynamic reaches static's coverage with ≤ 70 % of its images" is checked
per scene/seed/budget against the static run of the same budget.

    .venv/bin/python scripts/bench_mission.py --json docs/bench_mission.json [--budgets 50,100]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import subprocess
import sys
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from n3dr.mission.metrics import mission_report  # noqa: E402


def rss_mb(pid: int) -> float:
    """Resident memory of ``pid`` and its descendants, MiB."""
    import psutil

    try:
        p = psutil.Process(pid)
        procs = [p, *p.children(recursive=True)]
    except psutil.Error:
        return 0.0
    total = 0
    for q in procs:
        with contextlib.suppress(psutil.Error):
            total += q.memory_info().rss
    return total / 2**20


def fly(workdir: Path, args: list[str], timeout_s: float, sample_memory: bool = False) -> tuple[int, Path | None, list, float]:
    cmd = [sys.executable, "-m", "n3dr", "fly", "--sim", "--no-tui", "--sessions", str(workdir), *args]
    t0 = time.monotonic()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=REPO)
    lines: list[str] = []
    th = threading.Thread(target=lambda: lines.extend(proc.stdout), daemon=True)  # type: ignore[arg-type]
    th.start()
    mem: list[tuple[float, float]] = []
    while proc.poll() is None and time.monotonic() - t0 < timeout_s:
        if sample_memory:
            mem.append((round(time.monotonic() - t0, 1), round(rss_mb(proc.pid), 1)))
        time.sleep(5.0 if sample_memory else 0.5)
    if proc.poll() is None:
        proc.kill()
    proc.wait()
    th.join(5)
    sess = [ln for ln in lines if ln.startswith("session: ")]
    return proc.returncode, Path(sess[-1].split(": ", 1)[1].strip()) if sess else None, mem, time.monotonic() - t0


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--json", required=True, metavar="PATH")
    p.add_argument("--scenes", default="printed")
    p.add_argument("--seeds", default="0")
    p.add_argument("--budgets", default="50,100")
    p.add_argument("--policies", default="static,algorithm1,gain")
    p.add_argument("--positioning", default="optitrack")
    p.add_argument("--no-loco", action="store_true", help="skip the loco latency/drop row")
    p.add_argument("--ingest-s", type=float, default=120.0, help="length of the 10 fps ingest memory run (0: skip)")
    p.add_argument("--ingest-only", action="store_true", help="only the ingest run (no policy rows)")
    p.add_argument("--workdir", default="/tmp/n3dr-bench-mission")
    p.add_argument("--time-limit", type=float, default=150.0)
    p.add_argument("--set", action="append", default=[], metavar="K=V", help="extra config override for every run")
    a = p.parse_args()
    work = Path(a.workdir)
    work.mkdir(parents=True, exist_ok=True)
    extra = [x for s in a.set for x in ("--set", s)]
    rows = []
    plan = []
    for scene in a.scenes.split(","):
        for seed in (int(s) for s in a.seeds.split(",")):
            for budget in (int(b) for b in a.budgets.split(",")):
                for pol in a.policies.split(","):
                    plan.append((scene, seed, budget, pol, a.positioning))
    if a.ingest_only:
        plan = []
    elif not a.no_loco:
        plan.append((a.scenes.split(",")[0], int(a.seeds.split(",")[0]), max(int(b) for b in a.budgets.split(",")), "algorithm1", "loco"))
    t_all = time.monotonic()
    for scene, seed, budget, pol, pos in plan:
        args = ["--uavs", "2", "--regions", "4", "--scene", scene, "--positioning", pos, "--policy", pol,
                "--max-images", str(budget), "--time-limit", str(a.time_limit), "--set", f"sim.seed={seed}", *extra]
        rc, session, _, wall = fly(work, args, a.time_limit + 120)
        row = {"scene": scene, "seed": seed, "budget": budget, "policy": pol, "positioning": pos, "exit_code": rc,
               "wall_s": round(wall, 1), "session": str(session) if session else None}
        if session is not None:
            row.update(mission_report(session))
        rows.append(row)
        print(json.dumps(row), flush=True)
    ingest = None
    if a.ingest_s > 0:
        args = ["--uavs", "2", "--regions", "4", "--positioning", a.positioning, "--policy", "algorithm1",
                "--max-images", "100000", "--time-limit", str(a.ingest_s), "--set", "sim.camera_rate_hz=10",
                "--set", "mission.flight.capture_spacing_deg=0.11", "--set", "mission.tau_coverage=1000000", *extra]
        rc, session, mem, wall = fly(work, args, a.ingest_s + 180, sample_memory=True)
        rep = mission_report(session) if session is not None else {}
        ev = [json.loads(ln) for ln in (session / "journal.jsonl").read_text().splitlines() if ln.strip()] if session else []
        summ = next((e for e in reversed(ev) if e["event"] == "summary"), {})
        flying = [m for m in mem if 20 <= m[0] <= a.ingest_s]
        half = len(flying) // 2
        first = sum(m[1] for m in flying[:half]) / max(half, 1)
        last = sum(m[1] for m in flying[half:]) / max(len(flying) - half, 1)
        short = " (shortened from 5 min)" if a.ingest_s < 300 else ""
        ingest = {"label": f"2 UAVs x 10 fps for {a.ingest_s:.0f} s{short}", "exit_code": rc,
                  "images_received": sum(c["received"] for c in summ.get("images", [])),
                  "images_stored": rep.get("images"), "dropped": rep.get("dropped"), "rss_mb": mem,
                  "rss_first_half_mean_mb": round(first, 1), "rss_second_half_mean_mb": round(last, 1),
                  "rss_growth_pct": round(100 * (last - first) / first, 1) if first else None, "session": str(session)}
        print(json.dumps({k: v for k, v in ingest.items() if k != "rss_mb"}), flush=True)
    goals = []
    for r in rows:
        if r["policy"] == "static" or r["positioning"] != a.positioning:
            continue
        base = next((s for s in rows if s["policy"] == "static" and s["scene"] == r["scene"] and s["seed"] == r["seed"]
                     and s["budget"] == r["budget"] and s["positioning"] == r["positioning"]), None)
        if base and base.get("geometric_coverage") and r.get("geometric_coverage") is not None and base.get("images"):
            goals.append({"scene": r["scene"], "seed": r["seed"], "budget": r["budget"], "policy": r["policy"],
                          "coverage_vs_static": round(r["geometric_coverage"] / base["geometric_coverage"], 3),
                          "images_vs_static": round((r.get("images") or 0) / base["images"], 3),
                          "goal_met": r["geometric_coverage"] >= base["geometric_coverage"] and (r.get("images") or 0) <= 0.7 * base["images"]})
    lat95 = [r["loop_latency_p95_s"] for r in rows if r.get("loop_latency_p95_s") is not None]
    out = {"command": " ".join(sys.argv), "rows": rows, "ingest": ingest, "goals_dynamic_vs_static": goals,
           "loop_latency_p95_max_s": max(lat95) if lat95 else None,
           "dropped_total": sum(r.get("dropped") or 0 for r in rows), "wall_s": round(time.monotonic() - t_all, 1)}
    Path(a.json).parent.mkdir(parents=True, exist_ok=True)
    Path(a.json).write_text(json.dumps(out, indent=1) + "\n")
    print(f"wrote {a.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
