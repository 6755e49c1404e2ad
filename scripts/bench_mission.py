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
import math
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from n3dr.mission.metrics import mission_report  # noqa: E402

ROLES = ("daemon", "lab", "sfm-workers", "sfm-owner", "sfm-refiner", "other")


def _roles(pid: int) -> list[tuple[object, str]]:
    """``pid`` (the daemon) and its descendants with their role: the virtual lab (``n3dr sim`` and
    its children), the SfM pools (their processes carry the pool's name), other."""
    import psutil

    try:
        root = psutil.Process(pid)
        procs = [root, *root.children(recursive=True)]
    except psutil.Error:
        return []
    lab: set[int] = set()
    for q in procs:
        with contextlib.suppress(psutil.Error):
            cmd = q.cmdline()
            if q.pid in lab or ("n3dr" in cmd and "sim" in cmd):
                lab.add(q.pid)
                lab.update(c.pid for c in q.children(recursive=True))
    out = []
    for q in procs:
        with contextlib.suppress(psutil.Error):
            name = q.name()
            out.append((q, "daemon" if q.pid == pid else "lab" if q.pid in lab else name if name in ROLES else "other"))
    return out


def rss_roles_mb(pid: int) -> dict[str, float]:
    """Resident memory (MiB) of ``pid`` (the daemon) and its descendants by role (:func:`_roles`)."""
    import psutil

    out = dict.fromkeys(ROLES, 0.0)
    for q, role in _roles(pid):
        with contextlib.suppress(psutil.Error):
            out[role] += q.memory_info().rss / 2**20  # type: ignore[attr-defined]
    return {k: round(v, 1) for k, v in out.items()}


def sample_cpu(pid: int, seen: dict[int, tuple[str, float]]) -> None:
    """Record the CPU seconds (user + system) used so far by each process of ``pid``'s tree, by role."""
    import psutil

    for q, role in _roles(pid):
        with contextlib.suppress(psutil.Error):
            t = q.cpu_times()  # type: ignore[attr-defined]
            seen[q.pid] = (role, t.user + t.system)  # type: ignore[attr-defined]


def cpu_by_role(seen: dict[int, tuple[str, float]]) -> dict[str, float]:
    out = dict.fromkeys(ROLES, 0.0)
    for role, cpu in seen.values():
        out[role] += cpu
    return {k: round(v, 1) for k, v in out.items()}


def fly(workdir: Path, args: list[str], timeout_s: float, sample_memory: bool = False,
        tree: Path = REPO) -> tuple[int, Path | None, list, float]:
    cmd = [sys.executable, "-m", "n3dr", "fly", "--sim", "--no-tui", "--sessions", str(workdir), *args]
    t0 = time.monotonic()
    env = {**os.environ, "PYTHONPATH": str(tree)}
    busy0, ours0 = _busy_s(), _ours_s()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=tree, env=env)
    lines: list[str] = []
    th = threading.Thread(target=lambda: lines.extend(proc.stdout), daemon=True)  # type: ignore[arg-type]
    th.start()
    mem: list[dict] = []
    cpu: dict[int, tuple[str, float]] = {}
    while proc.poll() is None and time.monotonic() - t0 < timeout_s:
        sample_cpu(proc.pid, cpu)
        if sample_memory:
            roles = rss_roles_mb(proc.pid)
            mem.append({"t_s": round(time.monotonic() - t0, 1), "t_wall": round(time.time(), 2),
                        "total_mb": round(sum(roles.values()), 1), **roles})
        time.sleep(5.0 if sample_memory else 0.5)
    if proc.poll() is None:
        proc.kill()
    proc.wait()
    th.join(5)
    sess = [ln for ln in lines if ln.startswith("session: ")]
    wall = time.monotonic() - t0
    global LAST_OTHER_CORES, LAST_CPU_S
    LAST_OTHER_CORES = round(max(0.0, (_busy_s() - busy0) - (_ours_s() - ours0)) / wall, 2)
    LAST_CPU_S = cpu_by_role(cpu)
    return proc.returncode, Path(sess[-1].split(": ", 1)[1].strip()) if sess else None, mem, wall


LAST_CPU_S: dict[str, float] = {}
"""CPU seconds of the last run by role (sampled every 0.5 s: a process's last half second is missed)."""
LAST_OTHER_CORES = 0.0
"""CPU cores kept busy by processes outside this benchmark during its last run (the machine's 2 cores are
shared: a figure measured beside another engineer's job is labelled by this)."""


def _busy_s() -> float:
    import psutil

    t = psutil.cpu_times()
    return t.user + t.nice + t.system + getattr(t, "irq", 0.0) + getattr(t, "softirq", 0.0)


def _ours_s() -> float:
    import resource

    c, me = resource.getrusage(resource.RUSAGE_CHILDREN), resource.getrusage(resource.RUSAGE_SELF)
    return c.ru_utime + c.ru_stime + me.ru_utime + me.ru_stime


def _slope(x: list[float], y: list[float]) -> float | None:
    if len(x) < 3 or max(x) - min(x) <= 0:
        return None
    import numpy as np

    return float(np.polyfit(np.asarray(x, float), np.asarray(y, float), 1)[0])


def ingest_report(session: Path | None, mem: list, ingest_s: float, rc: int, wall_s: float) -> dict:
    """The ingest run: images, drops, resident memory per role over the flight (first vs second half,
    MiB per minute), and what the growth follows — the SfM owner's per model image, the daemon's per
    stored image (bytes) — from the journal's merges and ``frames.jsonl``."""
    from n3dr.session import read_jsonl

    rep = mission_report(session) if session is not None else {}
    ev = read_jsonl(session / "journal.jsonl").records if session else []
    summ = next((e for e in reversed(ev) if e["event"] == "summary"), {})
    t_land = next((e["t"] for e in ev if e["event"] == "mission_end"), None)
    frames_t = sorted(f["t_capture"] for f in read_jsonl(session / "frames.jsonl").records) if session else []
    model = [(e["t"], e["num_images"], e["num_reg"], e["num_points"]) for e in ev if e["event"] == "sfm_update"]
    t_start = mem[0]["t_wall"] - mem[0]["t_s"] if mem else 0.0
    flying = [m for m in mem if m["t_s"] >= 20 and (t_land is None or m["t_wall"] <= t_land)]
    half = len(flying) // 2
    roles: dict[str, dict] = {}
    for role in ("total_mb", *ROLES):
        v = [m[role] for m in flying]
        if not v or max(v) == 0:
            continue
        first, last = sum(v[:half]) / max(half, 1), sum(v[half:]) / max(len(v) - half, 1)
        sl = _slope([m["t_s"] / 60 for m in flying], v)
        roles[role] = {"at_20s_mb": v[0], "end_mb": v[-1], "max_mb": max(v), "first_half_mean_mb": round(first, 1),
                       "second_half_mean_mb": round(last, 1), "growth_pct": round(100 * (last - first) / first, 1) if first else None,
                       "mb_per_min": round(sl, 2) if sl is not None else None}
    import bisect

    def model_images(t: float) -> int:
        i = bisect.bisect_right([m[0] for m in model], t)
        return model[i - 1][1] if i else 0

    stored = [bisect.bisect_right(frames_t, m["t_wall"]) for m in flying]
    per_model_image = _slope([model_images(m["t_wall"]) for m in flying], [m["sfm-owner"] for m in flying])
    per_stored_image = _slope(stored, [m["daemon"] for m in flying])
    short = " (shortened from 5 min)" if ingest_s < 300 else ""
    return {"label": f"2 UAVs x 10 fps for {ingest_s:.0f} s{short}", "exit_code": rc, "wall_s": round(wall_s, 1),
            "exit_after_summary_s": round(t_start + wall_s - summ["t"], 1) if summ and mem else None,
            "outcome": summ.get("outcome"), "images_received": sum(c["received"] for c in summ.get("images", [])),
            "images_stored": rep.get("images"), "dropped": rep.get("dropped"),
            "sfm_images_in_model": model[-1][1] if model else 0, "sfm_registered": model[-1][2] if model else 0,
            "sfm_not_submitted": summ.get("sfm_not_submitted"), "merges": len(model),
            "rss_by_role": roles,
            "sfm_owner_kib_per_model_image": round(per_model_image * 1024, 1) if per_model_image is not None else None,
            "daemon_kib_per_stored_image": round(per_stored_image * 1024, 1) if per_stored_image is not None else None,
            "rss_first_half_mean_mb": roles.get("total_mb", {}).get("first_half_mean_mb"),
            "rss_second_half_mean_mb": roles.get("total_mb", {}).get("second_half_mean_mb"),
            "rss_growth_pct": roles.get("total_mb", {}).get("growth_pct"),
            "session": str(session), "rss": mem,
            "model": [{"t_s": round(t - t_start, 1), "num_images": n, "num_reg": r, "num_points": p} for t, n, r, p in model]}


def pooled_latency(rows: list[dict]) -> dict[str, dict]:
    """Loop latency p50/p95 over every decision of every session of a (tree, policy): a run has only 5–10
    decisions, so its own p95 is its worst one; the parts of the pooled p95 from ``metrics.loop_parts``."""
    from n3dr.mission.metrics import LOOP_PARTS, loop_parts

    groups: dict[str, list[dict]] = {}
    for r in rows:
        if r.get("session"):
            key = f"{r.get('tree', 'after')}/{r['policy']}/{r['positioning']}"
            groups.setdefault(key, []).extend(loop_parts(Path(r["session"]))["decisions"])

    def pct(v: list[float], q: float) -> float | None:
        v = sorted(v)
        return round(v[min(len(v) - 1, int(math.ceil(q * len(v))) - 1)], 3) if v else None

    out = {}
    for key, ds in groups.items():
        lat = [d["loop_latency_s"] for d in ds]
        out[key] = {"decisions": len(ds), "p50_s": pct(lat, 0.5), "p95_s": pct(lat, 0.95), "max_s": max(lat) if lat else None,
                    "parts_p95_s": {p: pct([d[p] for d in ds if d.get(p) is not None], 0.95) for p in LOOP_PARTS},
                    "parts_mean_s": {p: round(sum(v) / len(v), 3) if (v := [d[p] for d in ds if d.get(p) is not None]) else None
                                     for p in LOOP_PARTS}}
    return out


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
    p.add_argument("--baseline-tree", default=None, metavar="DIR",
                   help="also fly every policy row from this checkout (e.g. `git archive` of the commit before a change), "
                        "tree 'before', right after the same row from this one ('after')")
    p.add_argument("--after-set", action="append", default=[], metavar="K=V",
                   help="config override for the 'after' rows only (with --baseline-tree: an A/B of one setting, e.g. "
                        "the baseline tree this same checkout)")
    a = p.parse_args()
    work = Path(a.workdir)
    work.mkdir(parents=True, exist_ok=True)
    extra = [x for s in a.set for x in ("--set", s)]
    after_extra = [x for s in a.after_set for x in ("--set", s)]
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
    trees = [("after", REPO)] + ([("before", Path(a.baseline_tree).resolve())] if a.baseline_tree else [])
    for scene, seed, budget, pol, pos in plan:
        args = ["--uavs", "2", "--regions", "4", "--scene", scene, "--positioning", pos, "--policy", pol,
                "--max-images", str(budget), "--time-limit", str(a.time_limit), "--set", f"sim.seed={seed}", *extra]
        for label, tree in trees:
            rc, session, _, wall = fly(work, args + (after_extra if label == "after" else []), a.time_limit + 120, tree=tree)
            row = {"scene": scene, "seed": seed, "budget": budget, "policy": pol, "positioning": pos, "exit_code": rc,
                   "wall_s": round(wall, 1), "other_cpu_cores": LAST_OTHER_CORES, "cpu_s_by_role": LAST_CPU_S, "session": str(session) if session else None}
            if a.baseline_tree:
                row["tree"] = label
            if session is not None:
                row.update(mission_report(session))
            rows.append(row)
            print(json.dumps(row), flush=True)
    ingest = None
    if a.ingest_s > 0:
        args = ["--uavs", "2", "--regions", "4", "--positioning", a.positioning, "--policy", "algorithm1",
                "--max-images", "100000", "--time-limit", str(a.ingest_s), "--set", "sim.camera_rate_hz=10",
                "--set", "mission.flight.capture_spacing_deg=0.11",
                "--set", "mission.flight.lowest_ring_capture_spacing_deg=0.11",  # (9° by default since session 29)
                "--set", "mission.tau_coverage=1000000",
                # an unreachable τ: no region's S_k / τ_k can rise, so the stall rule would give every cell up and
                # end the run "covered" after ~200 s with the regions' frames skipped (session 28)
                "--set", "planning.stall_decisions=0", *extra]
        # the daemon lands, waits up to mission.flight.final_merge_timeout_s (60 s) for the last merge and
        # 30 s for SfM to close (then kills its processes): give it that and the landing before killing it
        rc, session, mem, wall = fly(work, args, a.ingest_s + 300, sample_memory=True)
        ingest = ingest_report(session, mem, a.ingest_s, rc, wall)
        ingest["other_cpu_cores"] = LAST_OTHER_CORES
        print(json.dumps({k: v for k, v in ingest.items() if k not in ("rss", "model")}), flush=True)
    goals = []
    for r in rows:
        if r["policy"] == "static" or r["positioning"] != a.positioning:
            continue
        base = next((s for s in rows if s["policy"] == "static" and s["scene"] == r["scene"] and s["seed"] == r["seed"]
                     and s["budget"] == r["budget"] and s["positioning"] == r["positioning"] and s.get("tree") == r.get("tree")), None)
        if base and base.get("geometric_coverage") and r.get("geometric_coverage") is not None and base.get("images"):
            goals.append({"scene": r["scene"], "seed": r["seed"], "budget": r["budget"], "policy": r["policy"], "tree": r.get("tree"),
                          "coverage_vs_static": round(r["geometric_coverage"] / base["geometric_coverage"], 3),
                          "images_vs_static": round((r.get("images") or 0) / base["images"], 3),
                          "goal_met": r["geometric_coverage"] >= base["geometric_coverage"] and (r.get("images") or 0) <= 0.7 * base["images"],
                          # the "reaches static's coverage" read as within 2 % of it
                          "goal_met_within_2pct": r["geometric_coverage"] >= 0.98 * base["geometric_coverage"]
                          and (r.get("images") or 0) <= 0.7 * base["images"]})
    lat95 = [r["loop_latency_p95_s"] for r in rows if r.get("loop_latency_p95_s") is not None]
    out = {"command": " ".join(sys.argv), "rows": rows, "ingest": ingest, "goals_dynamic_vs_static": goals,
           "loop_latency_pooled": pooled_latency(rows),
           "loop_latency_p95_max_s": max(lat95) if lat95 else None,
           "dropped_total": sum(r.get("dropped") or 0 for r in rows), "wall_s": round(time.monotonic() - t_all, 1)}
    Path(a.json).parent.mkdir(parents=True, exist_ok=True)
    Path(a.json).write_text(json.dumps(out, indent=1) + "\n")
    print(json.dumps(out["loop_latency_pooled"], indent=1))
    print(f"wrote {a.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
