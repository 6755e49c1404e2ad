#!/usr/bin/env python
"""Image stamp jitter of ``n3dr fly``: the AI-deck stream read on a dedicated thread vs on the event loop.

Each run is the static 2-UAV mission of ``tests/mission/test_mission_fly.py`` (virtual lab, real
cflib and CPX, OptiTrack through motioncapture) with ``mission.flight.camera_reader`` = ``thread``
(the default) or ``loop`` (the baseline: asyncio reads on the daemon's loop), one after the other,
alternating, optionally beside ``--load-procs`` busy-looping processes (the full test suite's load on
2 shared cores). Per run, from the session (:func:`n3dr.mission.metrics.stamp_errors`): |stamp −
true exposure| and |header arrival − the lab's send| (what the host's reading adds), p50 / p95 / max.

    .venv/bin/python scripts/bench_stamps.py --json docs/bench_stamps.json [--repeats 2] [--loads 0,2]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from n3dr.mission.metrics import stamp_errors  # noqa: E402


def _burn() -> None:
    while True:
        pass


def fly(workdir: Path, args: list[str], timeout_s: float, tree: Path = REPO) -> tuple[int, Path | None, float]:
    cmd = [sys.executable, "-m", "n3dr", "fly", "--sim", "--no-tui", "--sessions", str(workdir), *args]
    t0 = time.monotonic()
    env = {**os.environ, "PYTHONPATH": str(tree)}
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s, cwd=tree, env=env)
    sess = [ln for ln in p.stdout.splitlines() if ln.startswith("session: ")]
    return p.returncode, Path(sess[-1].split(": ", 1)[1].strip()) if sess else None, time.monotonic() - t0


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--json", required=True, metavar="PATH")
    p.add_argument("--readers", default="loop,thread")
    p.add_argument("--loads", default="0,2", help="busy-looping processes beside the mission, per row (comma list)")
    p.add_argument("--repeats", type=int, default=1)
    p.add_argument("--max-images", type=int, default=40)
    p.add_argument("--workdir", default="/tmp/n3dr-bench-stamps")
    p.add_argument("--baseline-tree", default=None, metavar="DIR",
                   help="also fly from this checkout (e.g. `git archive` of the commit before the change), as reader 'before'")
    a = p.parse_args()
    work = Path(a.workdir)
    work.mkdir(parents=True, exist_ok=True)
    rows = []
    t_all = time.monotonic()
    readers = a.readers.split(",") + (["before"] if a.baseline_tree else [])
    for load in (int(x) for x in a.loads.split(",")):
        for rep in range(a.repeats):
            for reader in readers:
                burners = [mp.Process(target=_burn, daemon=True) for _ in range(load)]
                for b in burners:
                    b.start()
                try:
                    args = ["--static", "--uavs", "2", "--positioning", "optitrack", "--max-images", str(a.max_images),
                            "--time-limit", "120", "--set", "sfm.workers=1"]
                    if reader == "before":
                        rc, session, wall = fly(work, args, 300, Path(a.baseline_tree))
                    else:
                        rc, session, wall = fly(work, [*args, "--set", f"mission.flight.camera_reader={reader}"], 300)
                finally:
                    for b in burners:
                        b.terminate()
                        b.join(5)
                row = {"reader": reader, "load_procs": load, "repeat": rep, "exit_code": rc, "wall_s": round(wall, 1),
                       "session": str(session) if session else None}
                if session is not None:
                    row.update(stamp_errors(session))
                rows.append(row)
                print(json.dumps({k: v for k, v in row.items() if not isinstance(v, list)}), flush=True)
    summary = {}
    for reader in readers:
        for load in (int(x) for x in a.loads.split(",")):
            err = [abs(x) for r in rows if r["reader"] == reader and r["load_procs"] == load for x in r.get("stamp_errors_s", [])]
            late = [abs(x) for r in rows if r["reader"] == reader and r["load_procs"] == load for x in r.get("read_late_list_s", [])]
            pos = [x for r in rows if r["reader"] == reader and r["load_procs"] == load for x in r.get("position_errors_m", [])]
            if err:
                import numpy as np

                summary[f"{reader}/load{load}"] = {
                    "n": len(err),
                    "stamp_error_p50_s": round(float(np.percentile(err, 50)), 4), "stamp_error_p95_s": round(float(np.percentile(err, 95)), 4),
                    "stamp_error_max_s": round(max(err), 4),
                    "read_late_p50_s": round(float(np.percentile(late, 50)), 4), "read_late_p95_s": round(float(np.percentile(late, 95)), 4),
                    "read_late_max_s": round(max(late), 4),
                    "position_error_p50_m": round(float(np.percentile(pos, 50)), 4) if pos else None,
                    "position_error_max_m": round(max(pos), 4) if pos else None}
    out = {"command": " ".join(sys.argv), "summary": summary, "rows": rows, "wall_s": round(time.monotonic() - t_all, 1)}
    Path(a.json).parent.mkdir(parents=True, exist_ok=True)
    Path(a.json).write_text(json.dumps(out, indent=1) + "\n")
    print(json.dumps(summary, indent=1))
    print(f"wrote {a.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
