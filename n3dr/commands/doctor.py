"""``n3dr doctor``: check the environment (filled in by the foundation)."""

from __future__ import annotations

import argparse
from typing import Any

HELP = "check the environment: packages, libusb, Crazyradio, AI-decks, OptiTrack, GPU"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--timeout-s", type=float, default=1.0, help="per-host reachability timeout")


def run(args: argparse.Namespace, config: Any) -> int:
    print("doctor: pending")
    return 0
