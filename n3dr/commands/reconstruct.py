"""``n3dr reconstruct``: train the built-in NeRF (owned by the NeRF issue)."""

from __future__ import annotations

import argparse
from typing import Any

from n3dr.commands._pending import not_built

HELP = "train the built-in hash-grid NeRF on a dataset or session and export renders, cloud, mesh, metrics"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("dataset", help="transforms.json dataset folder or session folder")


def run(args: argparse.Namespace, config: Any) -> int:
    return not_built("reconstruct", "the NeRF is being built")
