"""``n3dr experiment --quick``: every output file, resume, one-line errors, and the Ray path."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
import time
from pathlib import Path

import pytest

from n3dr.cli import main

PAPER = Path(__file__).resolve().parents[2] / "configs" / "experiments" / "paper.toml"


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    """The quick grid run once locally (shared by the tests of this module)."""
    out = tmp_path_factory.mktemp("quick")
    t0 = time.perf_counter()
    rc = main(["experiment", str(PAPER), "--quick", "--out", str(out), "--workers", "1"])
    return out, rc, time.perf_counter() - t0


@pytest.mark.slow
def test_quick_experiment_writes_every_file(quick_run) -> None:
    out, rc, _ = quick_run
    assert rc == 0
    from n3dr.evaluate.experiment import load_experiment

    spec = load_experiment(PAPER, quick=True)
    grid = spec.grid()
    rows = list(csv.DictReader((out / "results.csv").open()))
    assert len(rows) == 3 * len(grid)  # (near-RT, sfm), (non-RT, sfm), (non-RT, fused) per cell
    assert {r["cell"] for r in rows} == {c.id for c in grid}
    # Every row scores, except SfM in the one ill-posed cell: 2 UAVs' static 8 images are 4
    # azimuths 90 deg apart, each seen from both UAVs' altitudes (they start opposite and capture at
    # the same azimuths, as the mission's static orbit does), so no image pair across azimuths
    # shares features and no model of 3 images exists. The fused poses (UAV poses) still
    # reconstruct it: that row must score.
    # Algorithm 1 at 8 images starts from half of that sweep (4 seed images) and, with the view
    # rule (regions still to photograph first), sends each UAV to a region of its own: 3 images
    # register, enough for the non-RT triangulation but not for a near-RT cloud of 20 points.
    ill = "printed_static_u2_r4_b8"
    thin = "printed_algorithm1_u2_r4_b8"
    for r in rows:
        if r["cell"] == ill and r["poses"] == "sfm":
            assert r["status"] == "too few points" and r["registered"] == "0", r
        elif r["cell"] == thin and r["phase"] == "near-rt":
            assert r["status"] in ("ok", "too few points") and int(r["registered"]) >= 3, r
        else:
            assert r["status"] == "ok", r
        if r["phase"] == "non-rt":  # fused poses every chosen image; sfm only the registered ones
            assert int(r["posed"]) == (int(r["images"]) if r["poses"] == "fused" else int(r["registered"]))
    ok = [r for r in rows if r["status"] == "ok"]
    for r in ok:  # scores are real numbers in their ranges
        assert 0.0 < float(r["chamfer_m"]) < 0.2
        assert 0.0 <= float(r["fscore_0.01"]) <= 1.0
        assert 0.0 < float(r["ssim"]) <= 1.0
        assert float(r["hausdorff_m"]) >= float(r["chamfer_m"])
    for r in rows:  # the planner spent at most the budget; static never plans
        assert int(r["images"]) <= int(r["budget"])
        if r["strategy"] == "static":
            assert r["planning_steps"] == "0" and int(r["images"]) == int(r["budget"])
        else:
            assert int(r["planning_steps"]) >= 1
    md = (out / "tables.md").read_text()
    for tid in ("I", "II", "III", "IV"):
        assert f"### Table {tid}:" in md
    assert "near-rt" in md and "PSNR ↑" in md
    for f in spec.figures:
        assert (out / f"fig_{f.id}.png").stat().st_size > 5000
    for c in grid:
        d = json.loads((out / "cells" / f"{c.id}.json").read_text())
        assert d["id"] == c.id and len(d["selection"]) == int(d["rows"][0]["images"])


@pytest.mark.slow
def test_a_rerun_resumes_without_redoing_cells(quick_run, capsys) -> None:
    out, _, first_s = quick_run
    before = (out / "results.csv").read_text()
    mtimes = {p.name: p.stat().st_mtime_ns for p in (out / "cells").glob("*.json")}
    t0 = time.perf_counter()
    assert main(["experiment", str(PAPER), "--quick", "--out", str(out)]) == 0
    assert "0 run" in capsys.readouterr().out
    assert {p.name: p.stat().st_mtime_ns for p in (out / "cells").glob("*.json")} == mtimes
    assert (out / "results.csv").read_text() == before
    assert time.perf_counter() - t0 < first_s / 2


def _start_ray_head() -> tuple[subprocess.Popen, str]:
    """A local Ray instance in a child process: it prints its address and stops when stdin closes."""
    code = ("import sys, ray\n"
            "ray.init(num_cpus=2, include_dashboard=False, object_store_memory=80 * 1024 * 1024, log_to_driver=False)\n"
            "print(ray.get_runtime_context().gcs_address, flush=True)\n"
            "sys.stdin.read()\n"
            "ray.shutdown()\n")
    proc = subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    line = proc.stdout.readline().strip()  # type: ignore[union-attr]
    if not line:
        proc.kill()
        raise RuntimeError("the local Ray instance did not start")
    return proc, line


@pytest.mark.slow
def test_ray_fan_out_gives_the_same_results_csv(quick_run, tmp_path) -> None:
    pytest.importorskip("ray", reason="ray is part of the test extra (pip install -e .[test]); install it")
    out, rc, _ = quick_run
    assert rc == 0
    proc, address = _start_ray_head()
    try:
        rc = main(["experiment", str(PAPER), "--quick", "--out", str(tmp_path / "ray"), "--ray", address,
                   "--pools", str(out / "pools")])
    finally:
        proc.stdin.close()  # type: ignore[union-attr]
        proc.wait(timeout=60)
    assert rc == 0
    assert (tmp_path / "ray" / "results.csv").read_text() == (out / "results.csv").read_text()
    assert (tmp_path / "ray" / "tables.md").read_text() == (out / "tables.md").read_text()


def test_bad_experiment_files_are_one_line_errors(tmp_path, capfd) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "x"\n[base]\nstrategy = "random"\n[[tables]]\nid = "I"\ntitle = "t"\n')
    missing = tmp_path / "missing.toml"
    empty = tmp_path / "empty.toml"
    empty.write_text('name = "x"\n')
    for path, expect in ((bad, "base.strategy"), (missing, "does not exist"), (empty, "grid is empty")):
        assert main(["experiment", str(path), "--out", str(tmp_path / "o")]) == 2
        cap = capfd.readouterr()
        lines = [ln for ln in (cap.err + cap.out).splitlines() if ln.strip()]
        assert len(lines) == 1 and expect in lines[0], lines
    assert not (tmp_path / "o").exists()


def test_paper_grid_covers_the_protocol() -> None:
    from n3dr.evaluate.experiment import load_experiment

    spec = load_experiment(PAPER)
    grid = spec.grid()
    assert {c.strategy for c in grid} == {"static", "algorithm1", "gain"}
    assert {c.uavs for c in grid} == {1, 2}
    assert {c.regions for c in grid} == {2, 4, 6, 8}
    assert {c.budget for c in grid} >= {50, 100, 150, 200, 250}  # + table V's static counts
    assert {c.budget for c in grid if c.strategy != "static"} == {50, 100, 150, 200, 250}
    assert {c.object for c in grid} == {"printed", "tall"}
    assert len({c.id for c in grid}) == len(grid)


def test_dynamic_seed_is_fixed_or_a_share_of_the_budget() -> None:
    """``seed_images`` gives every budget the same static seed (the planner chooses the rest);
    without it the seed is ``seed_fraction`` of the budget; always >= 2 per UAV, <= the budget."""
    from n3dr.evaluate.cell import CellSettings, CellSpec, seed_size

    fixed, share = CellSettings(seed_images=24), CellSettings(seed_fraction=0.4)
    for b in (50, 100, 250):
        assert seed_size(CellSpec("printed", "algorithm1", 2, 4, b), fixed) == 24
    assert [seed_size(CellSpec("printed", "gain", 2, 4, b), share) for b in (50, 100, 250)] == [20, 40, 100]
    assert seed_size(CellSpec("printed", "algorithm1", 2, 4, 16), fixed) == 16  # capped by the budget
    assert seed_size(CellSpec("printed", "algorithm1", 2, 4, 50), CellSettings(seed_images=2)) == 4  # the bootstrap


def test_figure_against_images_used_puts_each_cell_at_its_image_count() -> None:
    """``x = "images"``: a dynamic cell that stopped early sits at the images it used, its line runs
    over the budgets; ``x = "budget"`` puts it at its budget."""
    from n3dr.evaluate.experiment import load_experiment
    from n3dr.evaluate.tables import figure_series

    spec = load_experiment(PAPER)
    fig = next(f for f in spec.figures if f.id == "images")
    by_budget = next(f for f in spec.figures if f.id == "budget")
    rows = []
    for c in spec.grid():
        used = c.budget if c.strategy == "static" else min(c.budget, 30 + c.budget // 10)
        rows.append({"cell": c.id, "phase": "non-rt", "poses": "fused", "images": used, "chamfer_m": 0.01})
    s = figure_series(fig, spec.base, rows)
    assert set(s) == {"static", "algorithm1", "gain"}
    assert [x for x, _ in s["static"]] == [50.0, 100.0, 150.0, 200.0, 250.0]
    assert [x for x, _ in s["algorithm1"]] == [35.0, 40.0, 45.0, 50.0, 55.0]
    b = figure_series(by_budget, spec.base, rows)
    assert [x for x, _ in b["algorithm1"]] == [50.0, 100.0, 150.0, 200.0, 250.0]


def test_seed_option_runs_the_grid_on_another_lab_sample(monkeypatch, tmp_path) -> None:
    """``--seed N`` replaces the pool's seed (so every pool and cell is a new sample) and, without
    ``--out``, writes to experiments/<name>-seed<N>; the file's own seed otherwise."""
    import n3dr.evaluate.experiment as E

    seen = []

    def fake_run(spec, out, **kw):
        seen.append((spec.pool.seed, Path(out), E._settings_hash(spec)))
        return {"cells": 0, "ran": 0, "resumed": 0, "elapsed_s": 0.0, "files": [], "failed": {}}

    monkeypatch.setattr(E, "run_experiment", fake_run)
    monkeypatch.chdir(tmp_path)
    assert main(["experiment", str(PAPER), "--seed", "3"]) == 0
    assert main(["experiment", str(PAPER), "--out", str(tmp_path / "o")]) == 0
    (s3, out3, h3), (s0, out0, h0) = seen
    assert (s3, out3) == (3, Path("experiments") / "paper-seed3")
    assert (s0, out0) == (0, tmp_path / "o") and h3 != h0


@pytest.mark.slow
def test_nerf_non_rt_cell_scores_the_nerf_cloud(quick_run, tmp_path) -> None:
    """``cells.nonrt = "nerf"`` (paper-nerf.toml): the non-RT row of a cell is our NeRF's exported
    cloud, trained 250 steps (``nerf_iters``; at most 2 minutes) on one core on the quick pool's 16
    static images (shared with the quick grid through ``--pools``). 12 of those 16 images have
    only their Loco UAV pose (SfM registers 4), so after 250 steps the field is barely opaque and
    the export's size swings between runs (62–1 238 points in five runs on this machine) while its
    points stay on the object (accuracy at 2 cm 0.68–0.87 after the cell's alignment). A NeRF that
    learnt nothing exports no opaque pixel (too few points to score) or fog filling its box, most
    of it off the surface; the test asks for a scored cloud of ≥ 50 points with accuracy ≥ 0.5 at
    2 cm."""
    out, _, _ = quick_run
    nerf_toml = PAPER.parent / "paper-nerf.toml"
    dst = tmp_path / "nerf"
    assert main(["experiment", str(nerf_toml), "--quick", "--out", str(dst), "--pools", str(out / "pools"), "--workers", "1"]) == 0
    assert not (dst / "pools").exists()  # the quick grid's pool was reused, not rendered again
    rows = {r["phase"]: r for r in csv.DictReader((dst / "results.csv").open())}
    assert set(rows) == {"near-rt", "non-rt"}
    nerf = rows["non-rt"]
    brief = {k: nerf[k] for k in ("status", "nerf_steps", "nerf_s", "points", "accuracy_0.02", "completeness_0.02")}
    assert nerf["status"] == "ok" and int(nerf["nerf_steps"]) == 250, brief
    assert int(nerf["posed"]) == int(nerf["images"]) == 16
    assert int(nerf["points"]) >= 50 and float(nerf["accuracy_0.02"]) >= 0.5, brief
    assert rows["near-rt"]["nerf_steps"] == ""  # the near-RT row is the SfM cloud, no NeRF


def test_every_experiment_file_loads_and_the_nerf_files_use_the_nerf() -> None:
    """configs/experiments/*.toml are valid (full and --quick); the paper-nerf files train the NeRF
    as their non-RT phase on paper.toml's pool (the same pool spec, so `--pools` shares it)."""
    from n3dr.evaluate.experiment import _pool_spec, load_experiment

    files = sorted(PAPER.parent.glob("*.toml"))
    assert {f.stem for f in files} >= {"paper", "paper-nerf", "paper-nerf-poses"}
    paper = load_experiment(PAPER)
    for f in files:
        for quick in (False, True):
            spec = load_experiment(f, quick=quick)
            assert spec.grid(), f
        spec = load_experiment(f)
        if f.stem.startswith("paper-nerf"):
            assert spec.cells.nonrt == "nerf" and spec.cells.nerf_minutes >= 1.0
            assert _pool_spec(spec, "printed").key() == _pool_spec(paper, "printed").key()
            assert {ph for ph, _ in spec.cells.combos} >= {"non-rt"}
