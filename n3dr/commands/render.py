"""``n3dr render``: render cameras from a trained NeRF run (owned by the NeRF issue)."""

from __future__ import annotations

import argparse
from typing import Any

from n3dr.commands._pending import not_built

HELP = "render given cameras (and depth/accumulation) from a trained NeRF run"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("run_dir", help="NeRF run folder")


def run(args: argparse.Namespace, config: Any) -> int:
    return not_built("render", "the NeRF is being built")
