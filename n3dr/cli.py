"""``n3dr`` command line: argparse → load config → the command's ``run``; nothing else.

Each subcommand lives in ``n3dr/commands/<name>.py`` and exposes:

* ``HELP`` — one line shown in ``n3dr --help``;
* ``add_arguments(parser)`` — its own flags (imports there must stay light: no torch,
  pycolmap or open3d at module level, so that ``--help`` is instant);
* ``config_overrides(args) -> dict`` (optional) — dotted config keys set by its flags;
* ``run(args, config) -> int`` — the work; heavy imports go inside;
* ``SINGLE_THREAD_BLAS = True`` (optional) — an event-loop process whose numpy work is small:
  its BLAS pool is pinned to one thread before numpy loads (:mod:`n3dr.threads`).
"""

from __future__ import annotations

import argparse
import importlib
import sys
from types import ModuleType

from n3dr import __version__
from n3dr.errors import N3drError

COMMANDS: dict[str, str] = {
    "fly": "n3dr.commands.fly",
    "sim": "n3dr.commands.sim",
    "reconstruct": "n3dr.commands.reconstruct",
    "render": "n3dr.commands.render",
    "sfm": "n3dr.commands.sfm",
    "plan": "n3dr.commands.plan",
    "evaluate": "n3dr.commands.evaluate",
    "experiment": "n3dr.commands.experiment",
    "doctor": "n3dr.commands.doctor",
}


def _formatter() -> type[argparse.HelpFormatter]:
    try:
        from rich_argparse import RichHelpFormatter

        return RichHelpFormatter
    except ImportError:  # pragma: no cover - rich-argparse is a dependency
        return argparse.HelpFormatter


def _add_common(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("configuration")
    g.add_argument("--config", metavar="PRESET|FILE", help="preset in configs/ (default, sim, lab-loco, lab-optitrack) or a TOML file, merged over configs/default.toml")
    g.add_argument("--set", dest="sets", action="append", default=[], metavar="SECTION.KEY=VALUE", help="override one config value (repeatable), e.g. --set mission.regions=6")


def build_parser() -> tuple[argparse.ArgumentParser, dict[str, ModuleType]]:
    fmt = _formatter()
    parser = argparse.ArgumentParser(
        prog="n3dr",
        description="Autonomous 3D scanning of small objects with Crazyflie drones.",
        formatter_class=fmt,
    )
    parser.add_argument("--version", action="version", version=f"n3dr {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    modules: dict[str, ModuleType] = {}
    for name, modname in COMMANDS.items():
        mod = importlib.import_module(modname)
        modules[name] = mod
        p = sub.add_parser(name, help=mod.HELP, description=getattr(mod, "DESCRIPTION", mod.HELP), formatter_class=fmt)
        mod.add_arguments(p)
        _add_common(p)
    return parser, modules


def main(argv: list[str] | None = None) -> int:
    from rich.console import Console

    err = Console(stderr=True, highlight=False)
    parser, modules = build_parser()
    args = parser.parse_args(argv)
    if not args.command:
        parser.print_help()
        return 2
    mod = modules[args.command]
    if getattr(mod, "SINGLE_THREAD_BLAS", False):
        from n3dr.threads import pin_blas_threads

        pin_blas_threads()
    try:
        from n3dr.config import load_config

        overrides = mod.config_overrides(args) if hasattr(mod, "config_overrides") else {}
        config = load_config(args.config, overrides=overrides, sets=args.sets)
        return int(mod.run(args, config) or 0)
    except N3drError as e:
        err.print(f"[bold red]error:[/] {e.one_line()}", markup=True, soft_wrap=True)
        return e.exit_code
    except KeyboardInterrupt:
        err.print("interrupted")
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
