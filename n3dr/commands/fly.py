"""``n3dr fly``: the mission daemon (a later issue)."""

from __future__ import annotations

import argparse
from typing import Any

from n3dr.commands._pending import not_built

HELP = "fly the mission: drones orbit, stream images, near-RT SfM, coverage planning"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--sim", action="store_true", help="fly against the built-in virtual lab (loads the sim preset)")
    p.add_argument("--uavs", type=int, help="number of drones to fly (1 or 2)")
    p.add_argument("--regions", type=int, help="number R of angular regions")
    p.add_argument("--policy", help="viewpoint policy: static, algorithm1, gain")
    p.add_argument("--session-dir", help="folder new sessions are created in")


def config_overrides(args: argparse.Namespace) -> dict[str, Any]:
    if args.sim and not args.config:
        args.config = "sim"
    return {
        "mission.n_uavs": args.uavs,
        "mission.regions": args.regions,
        "planning.policy": args.policy,
        "sessions_dir": args.session_dir,
    }


def run(args: argparse.Namespace, config: Any) -> int:
    return not_built("fly", "the mission daemon arrives with a later issue; the virtual lab (`n3dr sim`), `n3dr sfm`, `n3dr plan` and `n3dr reconstruct` run on their own")
