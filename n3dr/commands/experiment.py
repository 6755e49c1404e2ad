"""``n3dr experiment``: the paper's experimental protocol (a later issue)."""

from __future__ import annotations

import argparse
from typing import Any

from n3dr.commands._pending import not_built

HELP = "run an experiment protocol (ablations, image budgets) and write tables and plots"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("protocol", help="experiment file, e.g. configs/experiments/ablation.toml")


def run(args: argparse.Namespace, config: Any) -> int:
    return not_built("experiment", "the experiment runner arrives with a later issue")
