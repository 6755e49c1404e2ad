"""``n3dr sfm``: replay images through the near-RT SfM pipeline (owned by the near-RT issue)."""

from __future__ import annotations

import argparse
from typing import Any

from n3dr.commands._pending import not_built

HELP = "replay an image folder or session through the streaming SfM pipeline"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("images", nargs="?", help="folder of images in capture order")
    p.add_argument("--out", help="output folder")


def run(args: argparse.Namespace, config: Any) -> int:
    return not_built("sfm", "the near-RT SfM pipeline is being built")
