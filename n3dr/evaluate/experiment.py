"""``n3dr experiment``: the paper's protocol over a grid of independent cells.

An experiment file (TOML, ``configs/experiments/*.toml``) names a base cell, the tables and
figures (each varies some of object / strategy / uavs / regions / budget around the base and
selects the (phase, pose source) rows it shows), the capture pool and the evaluation settings;
a ``[quick]`` table holds overrides for ``--quick``. The grid is the union of every table's and
figure's cells. Running it:

1. builds (or reuses) one capture pool per object (:mod:`n3dr.evaluate.pool`);
2. runs every cell not finished yet (:func:`n3dr.evaluate.cell.run_cell`) — in this process,
   in local worker processes, or as one Ray task per cell on an existing cluster — and writes
   each result to ``OUT/cells/<cell>.json`` as it arrives (so a rerun resumes; a cell whose
   settings changed is redone);
3. writes ``results.csv`` (every row of every cell, grid order), ``tables.md`` and the PNG
   figures (:mod:`n3dr.evaluate.tables`).
"""

from __future__ import annotations

import copy
import hashlib
import itertools
import json
import sys
import time
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from n3dr.errors import ConfigError, InputError

__all__ = ["ExperimentSpec", "load_experiment", "run_experiment"]

GRID_KEYS = ("object", "strategy", "uavs", "regions", "budget")


class _M(BaseModel):
    model_config = ConfigDict(extra="forbid")


class BaseCell(_M):
    object: str = Field("printed", description="Virtual-lab object (scene): printed (small), tall, spot.")
    strategy: Literal["static", "algorithm1", "gain"] = Field("algorithm1", description="Viewpoint strategy.")
    uavs: int = Field(2, ge=1, le=2, description="Fleet size.")
    regions: int = Field(4, ge=1, le=16, description="Coverage regions R.")
    budget: int = Field(100, ge=4, description="Image budget.")


class Vary(_M):
    object: list[str] | None = None
    strategy: list[Literal["static", "algorithm1", "gain"]] | None = None
    uavs: list[int] | None = None
    regions: list[int] | None = None
    budget: list[int] | None = None


class TableSpec(_M):
    id: str = Field(description="Short name (I, II, …): the table's heading and file anchor.")
    title: str = Field(description="What the table compares.")
    vary: Vary = Field(default_factory=Vary, description="Grid keys varied around the base cell.")
    phases: list[Literal["near-rt", "non-rt"]] = Field(default_factory=lambda: ["non-rt"], description="Phases shown.")
    poses: list[Literal["sfm", "fused"]] = Field(default_factory=lambda: ["fused"], description="Pose sources shown (non-RT rows).")
    paper: str = Field("", description="The paper's table or figure this mirrors.")


class FigureSpec(TableSpec):
    x: Literal["budget", "regions", "uavs", "images"] = Field(
        "budget", description="Horizontal axis; images: the images a cell used (a dynamic strategy can stop before its budget), its series varying over the budget.")
    metrics: list[str] = Field(default_factory=lambda: ["psnr", "chamfer_m", "fscore_0.01"], description="One panel per metric.")


class PoolSection(_M):
    images_per_uav: int = Field(96, ge=8, description="Pool images per UAV (two UAVs, Δz apart).")
    positioning: Literal["loco", "optitrack", "sim"] = Field("loco", description="Noise model of the positioning system.")
    camera_mode: Literal["bw", "rgb"] = Field("bw", description="AI-deck camera mode.")
    width_px: int = Field(324, ge=64)
    height_px: int = Field(244, ge=48)
    match_offsets_deg: list[float] = Field(default_factory=lambda: [4.0, 8.0, 12.0, 18.0, 25.0, 35.0],
                                           description="Azimuth offsets of the pool images each image is matched against (both sides; see n3dr.evaluate.pool).")
    match_rule: Literal["window", "offsets"] = Field(
        "window", description="window: every pair up to the largest offset on a ring (the second one across rings); offsets: the nearest image at each offset.")
    seed: int = 0
    top_ring: Literal["auto", "on", "off"] = Field(
        "off", description="mission.top_ring of the pool's orbit: off = the paper's level circles (the default here, so the paper's tables stay comparable); auto = the product's orbit.")


class CellSection(_M):
    combos: list[tuple[Literal["near-rt", "non-rt"], Literal["sfm", "fused"]]] = Field(
        default_factory=lambda: [("near-rt", "sfm"), ("non-rt", "sfm"), ("non-rt", "fused")],
        description="(phase, pose source) rows every cell produces.")
    seed_fraction: float = Field(0.4, gt=0.0, le=1.0, description="Dynamic strategies: share of the budget flown as a static seed (when seed_images is not set).")
    seed_images: int | None = Field(
        None, ge=2, description="Dynamic strategies: a static seed of this many images (all UAVs) whatever the budget; unset: seed_fraction x budget.")
    step_images: int = Field(4, ge=1, description="Dynamic strategies: images per UAV per planner decision.")
    crop_margin_m: float = Field(0.03, ge=0.0, description="Aligned clouds are cropped to the object box plus this margin before scoring.")
    coarse_margin_m: float = Field(
        0.15, ge=0.0, description="World-frame clouds are first cropped to the object box plus this margin (room for the positioning bias, Loco up to ~0.1 m), then aligned.")
    reference_points: int = Field(30_000, ge=1000, description="Reference surface points (seeded subsample of truth/object.ply).")
    nonrt: Literal["triangulation", "nerf"] = Field(
        "triangulation", description="The non-RT reconstruction: nerf (our NeRF, the cpu preset, as n3dr reconstruct: minutes per cell) or triangulation (every verified match triangulated with the cell's poses; seconds).")
    nerf_minutes: float = Field(3.0, gt=0.0, le=60.0, description="nonrt = nerf: training minutes per cell and pose source (one core per cell).")
    nerf_iters: int | None = Field(
        None, ge=1, description="nonrt = nerf: also stop after this many training steps (whichever comes first; the tests use it so a cell trains the same steps on a loaded machine).")


class ExperimentSpec(_M):
    name: str
    description: str = ""
    workers: int = Field(1, ge=1, le=64, description="Local worker processes (without --ray).")
    base: BaseCell = Field(default_factory=BaseCell)
    pool: PoolSection = Field(default_factory=PoolSection)
    cells: CellSection = Field(default_factory=CellSection)
    evaluation: dict[str, Any] = Field(default_factory=dict, description="Overrides of [evaluation] for the scores.")
    tables: list[TableSpec] = Field(default_factory=list)
    figures: list[FigureSpec] = Field(default_factory=list)
    quick: dict[str, Any] = Field(default_factory=dict, description="Overrides applied with --quick.")

    def grid(self) -> list[Any]:
        """Every distinct cell of the tables and figures, in first-mention order."""
        from n3dr.evaluate.cell import CellSpec

        out: dict[str, CellSpec] = {}
        for t in [*self.tables, *self.figures]:
            for c in cells_of(self.base, t.vary):
                out.setdefault(c.id, c)
        return list(out.values())


def cells_of(base: BaseCell, vary: Vary) -> list[Any]:
    from n3dr.evaluate.cell import CellSpec

    axes = [(k, getattr(vary, k) or [getattr(base, k)]) for k in GRID_KEYS]
    out = []
    for combo in itertools.product(*[v for _, v in axes]):
        d = dict(zip([k for k, _ in axes], combo, strict=True))
        if d["uavs"] > d["regions"]:
            continue  # each UAV needs its own region
        out.append(CellSpec(**d))
    return out


def _merge(a: dict, b: dict) -> dict:
    out = copy.deepcopy(a)
    for k, v in b.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else copy.deepcopy(v)
    return out


def load_experiment(path: str | Path, *, quick: bool = False) -> ExperimentSpec:
    """Read and validate an experiment file (with its ``[quick]`` overrides when ``quick``)."""
    try:
        import tomllib
    except ImportError:  # Python 3.10
        import tomli as tomllib  # type: ignore[no-redef]

    p = Path(path)
    if not p.exists():
        alt = Path("configs/experiments") / f"{p.name}{'' if p.suffix else '.toml'}"
        if alt.exists():
            p = alt
        else:
            raise InputError(f"experiment file {path} does not exist", hint="see configs/experiments/")
    try:
        raw = tomllib.loads(p.read_text())
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as e:
        raise ConfigError(f"{p}: not a valid TOML file: {e}") from None
    if quick:
        raw = _merge(raw, raw.get("quick", {}))
    try:
        spec = ExperimentSpec.model_validate(raw)
    except Exception as e:  # pydantic.ValidationError: first error in one line
        errs = getattr(e, "errors", lambda: [])()
        if errs:
            first = errs[0]
            raise ConfigError(f"{p}: {'.'.join(str(x) for x in first['loc'])}: {first['msg']}") from None
        raise ConfigError(f"{p}: {e}") from None
    from n3dr.evaluate.config import EvaluationConfig

    try:
        EvaluationConfig(**spec.evaluation)
    except Exception as e:
        raise ConfigError(f"{p}: [evaluation]: {str(e).splitlines()[0]}") from None
    if not spec.tables and not spec.figures:
        raise ConfigError(f"{p}: no [[tables]] or [[figures]]: the grid is empty")
    return spec


def _cell_settings(spec: ExperimentSpec):
    from n3dr.evaluate.cell import CellSettings

    c = spec.cells
    return CellSettings(combos=tuple(tuple(x) for x in c.combos), seed_fraction=c.seed_fraction, seed_images=c.seed_images,
                        step_images=c.step_images,
                        crop_margin_m=c.crop_margin_m, coarse_margin_m=c.coarse_margin_m, reference_points=c.reference_points,
                        nonrt=c.nonrt, nerf_minutes=c.nerf_minutes, nerf_iters=c.nerf_iters,
                        evaluation=dict(spec.evaluation))


def _settings_hash(spec: ExperimentSpec) -> str:
    from n3dr.evaluate.cell import PROTOCOL

    blob = json.dumps({"pool": spec.pool.model_dump(), "cells": spec.cells.model_dump(), "evaluation": spec.evaluation,
                       "protocol": PROTOCOL},
                      sort_keys=True, default=str).encode()
    return hashlib.sha1(blob).hexdigest()[:12]


def _pool_spec(spec: ExperimentSpec, scene: str):
    from n3dr.evaluate.pool import PoolSpec

    p = spec.pool
    return PoolSpec(scene=scene, images_per_uav=p.images_per_uav, positioning=p.positioning, camera_mode=p.camera_mode,
                    width_px=p.width_px, height_px=p.height_px, seed=p.seed,
                    match_offsets_deg=tuple(p.match_offsets_deg), match_rule=p.match_rule, top_ring=p.top_ring)


def cell_job(pool_root: str, cell: dict, settings: dict, work_dir: str) -> dict:
    """One cell, in whatever process runs it (local worker or Ray task): plain data in and out."""
    import torch

    from n3dr.evaluate.cell import CellSettings, CellSpec, run_cell
    from n3dr.evaluate.pool import load_pool

    torch.set_num_threads(1)  # deterministic reductions, and one core per cell
    st = CellSettings(**{**settings, "combos": tuple(tuple(x) for x in settings["combos"])})
    return run_cell(load_pool(Path(pool_root)), CellSpec(**cell), st, Path(work_dir)).to_dict()


class _Progress:
    """A rich progress bar on a terminal, plain lines otherwise."""

    def __init__(self, total: int, console: Any) -> None:
        self.total, self.done, self.console = total, 0, console
        self.tty = console.is_terminal
        self.bar = None
        if self.tty:
            from rich.progress import (
                BarColumn,
                MofNCompleteColumn,
                Progress,
                TextColumn,
                TimeElapsedColumn,
            )

            self.bar = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                                TextColumn("{task.fields[info]}"), console=console)
            self.task = self.bar.add_task("cells", total=total, info="")
            self.bar.start()

    def note(self, text: str) -> None:
        if self.bar is not None:
            self.bar.update(self.task, info=text)
        else:
            print(text, file=sys.stderr, flush=True)

    def advance(self, text: str) -> None:
        self.done += 1
        if self.bar is not None:
            self.bar.update(self.task, advance=1, info=text)
        else:
            print(f"[{self.done}/{self.total}] {text}", file=sys.stderr, flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.stop()


def run_experiment(spec: ExperimentSpec, out_dir: Path, *, ray_address: str | None = None, workers: int | None = None,
                   pools_dir: Path | None = None, console: Any = None) -> dict[str, Any]:
    """Run (or resume) the grid of ``spec`` into ``out_dir``; returns a summary."""
    from rich.console import Console

    from n3dr.evaluate.pool import ensure_pool
    from n3dr.evaluate.tables import write_outputs
    from n3dr.session import atomic_write_json

    console = console or Console(stderr=True)
    out_dir = Path(out_dir)
    cells_dir = out_dir / "cells"
    cells_dir.mkdir(parents=True, exist_ok=True)
    pools_dir = Path(pools_dir) if pools_dir else out_dir / "pools"
    grid = spec.grid()
    shash = _settings_hash(spec)
    atomic_write_json(out_dir / "experiment.json", {"spec": spec.model_dump(mode="json"), "settings_hash": shash,
                                                    "cells": [c.id for c in grid]})
    results: dict[str, dict] = {}
    failed: dict[str, str] = {}
    for c in grid:
        f = cells_dir / f"{c.id}.json"
        if f.exists():
            try:
                d = json.loads(f.read_text())
            except ValueError:
                continue
            if d.get("settings_hash") == shash:
                results[c.id] = d
    todo = [c for c in grid if c.id not in results]
    prog = _Progress(len(grid), console)
    prog.done = len(results)
    t0 = time.perf_counter()
    try:
        pools = {}
        for obj in sorted({c.object for c in todo}):
            pools[obj] = ensure_pool(pools_dir, _pool_spec(spec, obj), progress=prog.note).root
        settings = _cell_settings(spec).__dict__
        settings = {**settings, "combos": [list(x) for x in settings["combos"]]}
        work = out_dir / "work"
        jobs = [(str(pools[c.object]), c.__dict__, settings, str(work)) for c in todo]

        def store(c, get) -> None:
            try:
                d = get()
            except Exception as e:  # one broken cell does not stop the grid; a rerun retries it
                failed[c.id] = f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}"
                prog.advance(f"{c.id} FAILED ({failed[c.id]})")
                return
            d["settings_hash"] = shash
            atomic_write_json(cells_dir / f"{c.id}.json", d)
            results[c.id] = d
            prog.advance(f"{c.id} ({d['elapsed_s']:.1f} s)")

        if not todo:
            pass
        elif ray_address:
            _run_ray(ray_address, todo, jobs, store)
        elif (workers or spec.workers) > 1 and len(todo) > 1:
            import multiprocessing as mp
            from concurrent.futures import ProcessPoolExecutor, as_completed

            with ProcessPoolExecutor(max_workers=workers or spec.workers, mp_context=mp.get_context("spawn")) as ex:
                futs = {ex.submit(cell_job, *j): c for c, j in zip(todo, jobs, strict=True)}
                for fu in as_completed(futs):
                    store(futs[fu], fu.result)
        else:
            for c, j in zip(todo, jobs, strict=True):
                prog.note(f"running {c.id}")
                store(c, lambda j=j: cell_job(*j))
    finally:
        prog.close()
    ordered = [results[c.id] for c in grid if c.id in results]
    files = write_outputs(spec, ordered, out_dir)
    return {"cells": len(grid), "ran": len(todo), "resumed": len(grid) - len(todo), "elapsed_s": time.perf_counter() - t0,
            "files": files, "failed": failed}


def _run_ray(address: str, todo: list, jobs: list, store) -> None:
    """One Ray task per cell on the cluster at ``address`` (``local``: a fresh local instance)."""
    try:
        import ray
    except ImportError:
        raise InputError("--ray needs the ray package", hint="pip install 'n3dr[ray]'") from None
    started = False
    if not ray.is_initialized():
        try:
            if address == "local":
                ray.init(include_dashboard=False, log_to_driver=False)
            else:
                ray.init(address=address, log_to_driver=False)
        except (ConnectionError, ValueError, RuntimeError) as e:
            raise InputError(f"cannot connect to the Ray cluster at {address}: {str(e).splitlines()[0]}") from None
        started = True
    try:
        remote = ray.remote(num_cpus=1)(cell_job)
        pending = {remote.remote(*j): c for c, j in zip(todo, jobs, strict=True)}
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            for r in ready:
                store(pending.pop(r), lambda r=r: ray.get(r))
    finally:
        if started:
            ray.shutdown()
