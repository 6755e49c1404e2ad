"""``n3dr plan``: one coverage-manager step on a point cloud (owned by the planning issue)."""

from __future__ import annotations

import argparse
from typing import Any

from n3dr.commands._pending import not_built

HELP = "score coverage regions of a point cloud and choose the next waypoints"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--cloud", help="point cloud (PLY)")


def run(args: argparse.Namespace, config: Any) -> int:
    return not_built("plan", "the coverage planner is being built")
