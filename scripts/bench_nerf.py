#!/usr/bin/env python
"""NeRF benchmark: field throughput against a naive hash grid, and PSNR against wall time.

    python scripts/bench_nerf.py [--quick] [--json PATH] [--threads 2]
        [--scene sim|sphere|fox|none] [--minutes M] [--sampler proposal|occupancy|both]
    python scripts/bench_nerf.py --suite [--minutes M] [--scenes ...] [--baseline] [--quick] --json PATH

0. ``--suite``: seven scenes of different kinds with fixed splits (n3dr/nerf/benchsuite.py), the
   ``cpu`` preset with its defaults and, with ``--baseline``, the preset as issue #14 found it, in
   the same run; object / full-frame PSNR, SSIM and LPIPS at 2, 5, 10 minutes (those inside
   ``--minutes``) at the given held-out poses; a markdown table, JSON and a PNG plot beside it.

1. Field samples/s (forward + backward, 32 768 points, the cpu preset's field) with our hash
   grid against the naive one (every level hashed, one gather per level and corner, the way
   nerfstudio's pure-torch fallback does it), both in this run. Goal: ≥ 3×.
2. PSNR of held-out views (two views per intermediate point, all at the end) against training wall time (the clock stops while evaluating) on
   a simulated object (``n3dr.sim.dataset.render_nerf_dataset``; full-frame and object-mask
   PSNR) and on fox (every 10th frame held out). The final point refines the held-out poses
   with the field frozen, as ``n3dr reconstruct`` does; intermediate points do not.

The machine is shared: the load average before and after each part is printed and stored.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MALLOC_MMAP_MAX_", "0")

import numpy as np  # noqa: E402
import torch  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from n3dr.nerf.encodings import NaiveHashEncoding  # noqa: E402
from n3dr.nerf.field import NerfactoField  # noqa: E402
from n3dr.nerf.presets import CPU, GPU  # noqa: E402
from n3dr.nerf.trainer import make_adam  # noqa: E402

FOX = Path("/work/shared/datasets/fox")


def load() -> float:
    return os.getloadavg()[0]


def field_throughput(naive: bool, params, n_points: int, reps: int) -> float:
    """Samples/s of field forward + backward + Adam step on random points."""
    torch.manual_seed(0)
    f = NerfactoField(100, params.n_levels, params.log2_table_size, params.base_res, params.max_res,
                      hidden_dim=params.hidden_dim, appearance_dim=params.appearance_dim)
    if naive:
        f.encoding = NaiveHashEncoding(params.n_levels, 2, params.log2_table_size, params.base_res, params.max_res)
    opt = make_adam(list(f.parameters()), 1e-3)  # the same (fused) Adam for both
    x = torch.rand(n_points, 3) * 2 - 1
    d = torch.nn.functional.normalize(torch.randn(n_points, 3), dim=-1)
    idx = torch.randint(0, 100, (n_points,))
    times = []
    for r in range(reps + 1):
        t = time.perf_counter()
        dens, rgb = f(x, d, idx)
        (dens.mean() + rgb.mean()).backward()
        opt.step()
        opt.zero_grad(set_to_none=True)
        if r:
            times.append(time.perf_counter() - t)
    return n_points / statistics.median(times)


def bench_field(quick: bool) -> dict:
    from n3dr.nerf.cpu_kernels import hashgrid_ext

    out = {}
    configs = [("cpu", CPU)] if quick else [("cpu", CPU), ("gpu-sized", GPU)]
    kernel = hashgrid_ext() is not None
    for name, p in configs:
        la = load()
        ours = field_throughput(False, p, 32768, 3 if quick else 5)
        os.environ["N3DR_NERF_KERNELS"] = "torch"
        try:
            torch_only = field_throughput(False, p, 32768, 3 if quick else 5)
        finally:
            os.environ.pop("N3DR_NERF_KERNELS", None)
        naive = field_throughput(True, p, 32768, 2 if quick else 3)
        out[name] = {"ours_samples_per_s": ours, "ours_pure_torch_samples_per_s": torch_only,
                     "naive_samples_per_s": naive, "speedup": ours / naive, "speedup_pure_torch": torch_only / naive,
                     "cpu_kernel": kernel, "levels": p.n_levels, "log2_table": p.log2_table_size,
                     "load_before": la, "load_after": load()}
        print(f"field [{name}: L{p.n_levels} T=2^{p.log2_table_size}] ours {ours:,.0f} samples/s "
              f"({'CPU kernel' if kernel else 'no kernel'}), ours in pure torch {torch_only:,.0f}, naive {naive:,.0f} "
              f"→ {ours / naive:.2f}x ({torch_only / naive:.2f}x pure torch) (load {la:.1f}→{load():.1f})", flush=True)
    return out


def fox_splits(tmp: Path) -> Path:
    meta = json.loads((FOX / "transforms.json").read_text())
    frames = meta.pop("frames")
    for f in frames:
        f["file_path"] = str((FOX / f["file_path"]).resolve())
    test = frames[::10]
    train = [f for i, f in enumerate(frames) if i % 10]
    (tmp / "transforms.json").write_text(json.dumps({**meta, "frames": train}))
    (tmp / "transforms_test.json").write_text(json.dumps({**meta, "frames": test}))
    return tmp


# the cpu preset as it was before the CPU kernel (issue #6, second pass): pure-torch encoding
# (set through N3DR_NERF_KERNELS=torch), the first 48 occupied candidates of a ray, a near-empty
# initial density, 768 rays, pose gradients every step at 10x the learning rate
OLD_CPU = {"occ_spread": False, "average_init_density": 0.01, "rays_per_batch": 768, "camera_lr": 1e-3,
           "camera_lr_final": 1e-4, "camera_opt_every": 1}


def parse_params(items: list[str]) -> dict:
    """``key=value`` overrides of the preset (values parsed as Python literals when they parse)."""
    import ast

    out = {}
    for it in items:
        k, _, v = it.partition("=")
        try:
            out[k.strip()] = ast.literal_eval(v)
        except (ValueError, SyntaxError):
            out[k.strip()] = v
    return out


def psnr_curve(dataset: Path, minutes: float, sampler: str, threads: int, eval_every_s: float,
               camera_opt: str = "SO3xR3", baseline: bool = False, overrides: dict | None = None) -> dict:
    """Train the cpu preset for ``minutes`` and evaluate held-out PSNR every ``eval_every_s``."""
    from n3dr.evaluate.metrics import psnr
    from n3dr.nerf.config import NerfConfig
    from n3dr.nerf.data import load_dataset_dir
    from n3dr.nerf.export import render_image
    from n3dr.nerf.pipeline import evaluate_heldout
    from n3dr.nerf.trainer import Trainer, resolve_params, to_tensors

    cfg = NerfConfig(preset="cpu", max_minutes=minutes, sampler=sampler, threads=threads, camera_opt=camera_opt)
    params = resolve_params(cfg)
    if baseline:
        params = params.with_(**OLD_CPU)
        os.environ["N3DR_NERF_KERNELS"] = "torch"
    else:
        os.environ.pop("N3DR_NERF_KERNELS", None)
    if overrides:
        params = params.with_(**overrides)
    splits = load_dataset_dir(dataset, params.max_width_px)
    assert splits.test is not None
    curve: list[dict] = []
    state = {"next": eval_every_s}
    test_t = None

    def evaluate(tr: Trainer, step: int) -> None:
        nonlocal test_t
        if tr.elapsed_s < state["next"]:
            return
        t0 = time.perf_counter()
        if test_t is None:
            test_t = to_tensors(splits.test, tr.norm, tr.device)
        tr.model.eval()
        full, obj = [], []
        for i in range(min(test_t.n, 2)):  # two full-size views per point: CPU rendering is slow
            r = render_image(tr.model, test_t.rays, i, test_t.hw)
            gt = splits.test.images[i] / 255.0
            full.append(psnr(r["rgb"], gt))
            if splits.test.masks is not None:
                obj.append(psnr(r["rgb"], gt, splits.test.masks[i]))
        tr.model.train()
        pt = {"train_s": round(tr.elapsed_s, 1), "step": step, "psnr": float(np.mean(full)),
              "psnr_object": float(np.mean(obj)) if obj else None, "load": load()}
        curve.append(pt)
        print(f"  {dataset.name} [{sampler}] t={pt['train_s']:6.1f}s step {step:5d}: PSNR {pt['psnr']:.2f}"
              + (f", object {pt['psnr_object']:.2f}" if obj else "") + f" (load {pt['load']:.1f})", flush=True)
        state["next"] += eval_every_s
        tr.paused_s += time.perf_counter() - t0

    with tempfile.TemporaryDirectory() as run:
        la = load()
        tr = Trainer(splits.train, cfg, Path(run), params=params, callbacks=[evaluate])
        summary = tr.train()
        tr.model.eval()
        final = evaluate_heldout(tr, splits.test, Path(run) / "renders", lpips_net="alex")
    m = final["mean"]
    print(f"  {dataset.name} [{sampler}] final after {summary['elapsed_s']:.0f}s, {summary['steps']} steps "
          f"({summary['it_per_s']:.2f} it/s, {summary['samples_per_s']:,.0f} samples/s), "
          f"held-out poses {'refined' if final['test_poses_refined'] else 'as given'}: "
          + ", ".join(f"{k} {v:.3f}" for k, v in m.items()), flush=True)
    return {"curve": curve, "final": m, "train": summary, "sampler": sampler, "minutes": minutes,
            "overrides": overrides or {}, "camera_opt": camera_opt,
            "load_before": la, "load_after": load(), "n_train": len(splits.train), "n_test": len(splits.test),
            "image_hw": [splits.train.height, splits.train.width]}


def run_suite(args) -> int:
    """``--suite``: every scene (or ``--scenes``), the preset as it is now and, with ``--baseline``, as it was."""
    from rich.console import Console

    from n3dr.nerf import benchsuite as B
    from n3dr.nerf.presets import CPU as CPU_NOW
    from n3dr.nerf.presets import CPU_ISSUE14_BASELINE

    console = Console(stderr=True)
    torch.set_num_threads(args.threads)
    bad = [fa for fa in args.final_also if ":" not in fa or "=" not in fa]
    if bad:
        print(f"error: --final-also {bad[0]!r} is not LABEL:KEY=VALUE[,KEY=VALUE]", file=sys.stderr)
        return 2
    names = ["quick"] if args.quick else (args.scenes or [s.name for s in B.SUITE])
    unknown = [n for n in names if n not in B.SCENES]
    if unknown:
        print(f"error: unknown scene(s) {', '.join(unknown)}; choose from {', '.join(B.SCENES)}", file=sys.stderr)
        return 2
    minutes = args.minutes or (0.12 if args.quick else 10.0)
    ckpts = [minutes / 2, minutes] if args.quick else B.checkpoints_for(minutes)
    cache = args.cache or (ROOT / ".cache" / "bench_nerf")
    res: dict = json.loads(args.json.read_text()) if (args.append and args.json and args.json.exists()) else {}
    res.setdefault("results", {})
    res["meta"] = {"threads": args.threads, "torch": torch.__version__, "cpus": os.cpu_count(), "minutes": minutes,
                   "checkpoints_min": ckpts, "eval_views": args.eval_views, "mask_dilate_px": 4,
                   "note": "metrics at the given held-out poses (no pose refinement); object PSNR over the "
                           "object mask dilated by 4 px; intermediate checkpoints on eval_views held-out "
                           "views, the last on all of them; the clock stops while evaluating"}
    variants = [(args.variant, CPU_NOW.with_(**parse_params(args.param)), args.camera_opt_new, args.normalization,
                 args.unbounded)]
    if args.baseline_only:  # one variant per invocation keeps each run short (a shared CPU lock)
        variants = []
    if args.baseline or args.baseline_only:
        variants.append(("baseline", CPU_ISSUE14_BASELINE, "SO3xR3", "cameras", "off"))
    for name in names:
        spec = B.SCENES[name]
        t = time.perf_counter()
        path = B.build_scene(spec, cache)
        console.print(f"scene {name}: {path} ({time.perf_counter() - t:.0f} s to build or load)")
        for vname, params, cam, norm, unb in variants:
            console.print(f"[bold]{name}[/] / {vname}: {minutes:g} min, checkpoints {ckpts}")
            r = B.train_and_measure(path, params=params, camera_opt=cam, normalization=norm, checkpoints_min=ckpts,
                                    eval_views=args.eval_views, final_views=args.final_views, lpips_net="alex",
                                    threads=args.threads, console=console,
                                    render_dir=None if args.renders is None else args.renders / name / vname,
                                    unbounded=unb,
                                    run_dir=None if args.keep_runs is None else args.keep_runs / name / vname,
                                    final_also={lbl: parse_params(kv.split(",")) for lbl, kv in
                                                (fa.split(":", 1) for fa in args.final_also)} if vname != "baseline" else None)
            r["variant_args"] = {"param": args.param, "camera_opt": cam, "normalization": norm, "unbounded": unb}
            r["load_after"] = load()
            res["results"].setdefault(name, {})[vname] = r
            if args.json:  # after every run, so that a cut-off suite keeps what it measured
                args.json.write_text(json.dumps(res, indent=1, default=float))
    table = B.table_markdown(res["results"])
    print(table)
    if args.json:
        res["table_markdown"] = table
        args.json.write_text(json.dumps(res, indent=1, default=float))
        png = B.plot_png(res["results"], args.json.with_suffix(".png"))
        print(f"wrote {args.json} and {png}")
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--suite", action="store_true",
                    help="the benchmark suite: spot, printed, tall, stack, rock, fox, room (see n3dr/nerf/benchsuite.py)")
    ap.add_argument("--scenes", nargs="+", help="with --suite: only these scenes")
    ap.add_argument("--eval-views", type=int, default=8, help="with --suite: held-out views at intermediate checkpoints")
    ap.add_argument("--variant", default="new", help="with --suite: the label of the current preset's runs")
    ap.add_argument("--final-views", type=int, help="with --suite: held-out views at the last checkpoint (default: all)")
    ap.add_argument("--normalization", choices=["object", "cameras"], default="object",
                    help="with --suite: scene normalisation of the current preset's runs (object: the product's, from the n3dr block)")
    ap.add_argument("--camera-opt-new", default="auto", choices=["auto", "off", "SO3xR3", "SE3"],
                    help="with --suite: camera_opt of the current preset's runs")
    ap.add_argument("--unbounded", default="auto", choices=["auto", "on", "off"],
                    help="with --suite: nerf.unbounded of the current preset's runs")
    ap.add_argument("--renders", type=Path, help="with --suite: write the last checkpoint's renders (above ground truth) here")
    ap.add_argument("--baseline-only", action="store_true", help="with --suite: only the baseline variant (see --baseline)")
    ap.add_argument("--keep-runs", type=Path, help="with --suite: keep each run folder (checkpoint) under DIR/SCENE/VARIANT")
    ap.add_argument("--final-also", action="append", default=[], metavar="LABEL:KEY=VALUE[,KEY=VALUE]",
                    help="with --suite: also measure the final checkpoint with these render-time parameters "
                         "(e.g. coarse:occ_eval_subdivide=1), the same field rendered differently")
    ap.add_argument("--append", action="store_true", help="with --suite: add to the results already in --json")
    ap.add_argument("--cache", type=Path, help="with --suite: dataset cache (default .cache/bench_nerf)")
    ap.add_argument("--quick", action="store_true", help="short runs (1.5 min per scene)")
    ap.add_argument("--json", type=Path, help="write the figures here")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--scene", choices=["sim", "fox", "both", "none"], default="both")
    ap.add_argument("--minutes", type=float, help="training minutes per run (default 9, quick 1.5)")
    ap.add_argument("--sampler", choices=["proposal", "occupancy", "both"], default="occupancy")
    ap.add_argument("--n-train", type=int, default=100, help="simulated training views")
    ap.add_argument("--sim-scene", default="spot", help="simulated object (default spot)")
    ap.add_argument("--environment", choices=["sky", "room"], default="sky",
                    help="sky: object alone before a smooth backdrop (default); room: the virtual lab")
    ap.add_argument("--skip-field", action="store_true")
    ap.add_argument("--baseline", action="store_true", help="train the cpu preset as it was before the CPU kernel (pure torch)")
    ap.add_argument("--dataset", type=Path, help="use this simulated dataset folder instead of rendering one")
    ap.add_argument("--param", action="append", default=[], metavar="KEY=VALUE", help="override a preset parameter (repeatable)")
    ap.add_argument("--camera-opt", default="SO3xR3", choices=["off", "SO3xR3", "SE3"])
    args = ap.parse_args()
    if args.suite:
        return run_suite(args)
    torch.set_num_threads(args.threads)
    res: dict = {"threads": args.threads, "torch": torch.__version__, "cpus": os.cpu_count(),
                 "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None}
    if not args.skip_field:
        res["field"] = bench_field(args.quick)
    minutes = args.minutes or (1.5 if args.quick else 9.0)
    samplers = ["proposal", "occupancy"] if args.sampler == "both" else [args.sampler]
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        scenes = []
        if args.scene in ("sim", "both") and args.dataset:
            scenes.append(("sim", args.dataset))
        elif args.scene in ("sim", "both"):
            from n3dr.sim.dataset import render_nerf_dataset

            t = time.perf_counter()
            # the studio setting of the goal: the object alone before a smooth backdrop, cameras at
            # 0.6–0.72 m, 3×3 supersampled pixels (``--environment room``: the lab, printed block, 1 m)
            if args.environment == "sky":
                sim = render_nerf_dataset(tmp / "sim", scene=args.sim_scene, n_train=args.n_train, n_test=10,
                                          radius_m=0.6, environment="sky", supersample=3)
            else:
                sim = render_nerf_dataset(tmp / "sim", scene=args.sim_scene, n_train=args.n_train, n_test=10)
            print(f"simulated dataset: {args.n_train} + 10 views in {time.perf_counter() - t:.0f}s", flush=True)
            scenes.append(("sim", sim))
        if args.scene in ("fox", "both"):
            scenes.append(("fox", fox_splits(Path(tempfile.mkdtemp(dir=tmp)))))
        for name, path in scenes:
            for s in samplers:
                res[f"psnr_{name}_{s}"] = psnr_curve(path, minutes, s, args.threads,
                                                     eval_every_s=minutes * 60 / 4, baseline=args.baseline,
                                                     camera_opt=args.camera_opt, overrides=parse_params(args.param))
    if args.json:
        args.json.write_text(json.dumps(res, indent=2, default=float))
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
