"""``n3dr sim``: run the virtual lab alone (owned by the virtual-lab issue)."""

from __future__ import annotations

import argparse
from typing import Any

from n3dr.commands._pending import not_built

HELP = "run the virtual lab alone: simulated Crazyflies (CRTP/UDP) and AI-decks (CPX/TCP)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--uavs", type=int, default=2, help="number of simulated drones")


def run(args: argparse.Namespace, config: Any) -> int:
    return not_built("sim", "the virtual lab is being built")
