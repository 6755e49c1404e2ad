"""``n3dr evaluate``: metrics of a session against a reference (a later issue)."""

from __future__ import annotations

import argparse
from typing import Any

from n3dr.commands._pending import not_built

HELP = "compare a session's reconstruction with a reference object (PSNR/SSIM/LPIPS, HD/WD)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("session", help="session folder sessions/<id>/")
    p.add_argument("--reference", required=True, help="reference point cloud or mesh (PLY)")


def run(args: argparse.Namespace, config: Any) -> int:
    return not_built("evaluate", "session evaluation arrives with a later issue")
