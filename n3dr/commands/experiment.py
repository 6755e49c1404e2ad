"""``n3dr experiment``: the paper's experimental protocol over a grid of cells."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

HELP = "run an experiment protocol (strategies, fleet, regions, phase, poses, budgets) and write tables and plots"
DESCRIPTION = (
    "Run the paper's protocol from an experiment file: one exhaustive capture pool per object in the "
    "virtual lab, every grid cell (object, strategy, UAVs, regions, budget) subsamples viewpoints from "
    "it with the real planner, reconstructs (near-RT SfM; non-RT from the chosen poses) and scores "
    "against the true surface. Finished cells are not redone. Writes OUT/results.csv, OUT/tables.md "
    "and OUT/fig_*.png. Cells run in local worker processes, or one Ray task each with --ray."
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("protocol", metavar="NAME.toml", help="experiment file, e.g. configs/experiments/paper.toml")
    p.add_argument("--quick", action="store_true", help="the file's [quick] variant (a few minutes on 2 cores)")
    p.add_argument("--ray", metavar="ADDRESS", help="fan cells out over the Ray cluster at ADDRESS (ray.init(address=...); 'local' starts one); needs n3dr[ray]")
    p.add_argument("--out", metavar="DIR", help="output folder (default: experiments/<name>[-quick])")
    p.add_argument("--workers", type=int, metavar="N", help="local worker processes (default: the file's workers)")
    p.add_argument("--pools", metavar="DIR", help="where capture pools are cached (default: OUT/pools)")
    p.add_argument("--seed", type=int, metavar="N",
                   help="the virtual lab's seed for the capture pools (noise, textures) instead of the file's: "
                        "the same grid on another sample (default OUT: experiments/<name>-seed<N>)")


def run(args: argparse.Namespace, config: Any) -> int:
    from rich.console import Console

    from n3dr.errors import ConfigError
    from n3dr.evaluate.experiment import load_experiment, run_experiment

    spec = load_experiment(args.protocol, quick=args.quick)
    if args.workers is not None and args.workers < 1:
        raise ConfigError(f"--workers {args.workers}: must be at least 1")
    if args.seed is not None:
        spec = spec.model_copy(update={"pool": spec.pool.model_copy(update={"seed": int(args.seed)})})
    tag = spec.name + ("-quick" if args.quick else "") + (f"-seed{args.seed}" if args.seed is not None else "")
    out = Path(args.out) if args.out else Path("experiments") / tag
    summary = run_experiment(spec, out, ray_address=args.ray, workers=args.workers,
                             pools_dir=Path(args.pools) if args.pools else None)
    con = Console()
    con.print(f"{summary['cells']} cells ({summary['ran']} run, {summary['resumed']} resumed) in {summary['elapsed_s']:.0f} s")
    for f in summary["files"]:
        con.print(f"  {out / f}")
    for cid, why in summary["failed"].items():
        con.print(f"[red]failed[/] {cid}: {why} (rerun to retry)")
    return 1 if summary["failed"] else 0
