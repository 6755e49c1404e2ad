"""The NeRF benchmark suite: scenes of different kinds with fixed splits, held-out metrics over time.

Scenes (:data:`SUITE`), each a dataset folder built once and cached (``build_scene``):

* ``spot``, ``printed``, ``tall``, ``stack``, ``rock`` — simulated objects alone before the smooth
  studio backdrop (:func:`n3dr.sim.dataset.render_nerf_dataset`, 3×3 supersampled, object masks,
  exact poses), 100 training / 16 held-out views at 324×244 on 4 rings, the camera distance set by
  the object's size (0.55 m for the ~0.25 × 0.25 × 0.45 m objects);
* ``fox`` — the instant-NGP fox photographs (``../shared/datasets/fox``), every 10th held out;
* ``room`` — the virtual lab's room at the mission's orbit geometry
  (:func:`n3dr.sim.dataset.render_orbit_capture`: the default mission's planned orbit, two UAVs,
  the AI-deck's grey images and lens blur), at the true poses, every 8th view held out, object
  masks of the held-out views from the renderer.

:func:`train_and_measure` trains one configuration and measures, at the given held-out poses (no
pose refinement), full-frame PSNR, object PSNR (object mask dilated by ``mask_dilate_px``), SSIM
and LPIPS at training-time checkpoints (the clock stops while evaluating).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal

import numpy as np

FOX_DIR = Path(__file__).resolve().parents[2] / ".." / "shared" / "datasets" / "fox"
SCENE_VERSION = 1  # bump when a scene's construction changes (invalidates the cache)


@dataclass(frozen=True)
class SuiteScene:
    """One benchmark scene and its fixed train/held-out split."""

    name: str
    kind: Literal["object", "fox", "room"]
    sim_scene: str = ""
    n_train: int = 100
    n_test: int = 16
    width_px: int = 324
    height_px: int = 244
    supersample: int = 3
    seed: int = 0

    def key(self) -> str:
        h = hashlib.sha1(json.dumps({**asdict(self), "v": SCENE_VERSION}, sort_keys=True).encode()).hexdigest()
        return f"{self.name}-{h[:10]}"


SUITE: tuple[SuiteScene, ...] = (
    SuiteScene("spot", "object", "spot"),
    SuiteScene("printed", "object", "printed"),
    SuiteScene("tall", "object", "tall"),
    SuiteScene("stack", "object", "stack"),
    SuiteScene("rock", "object", "rock"),
    SuiteScene("fox", "fox", n_train=45, n_test=5),
    SuiteScene("room", "room", "printed", n_train=140, n_test=20, supersample=1),
)
QUICK = SuiteScene("quick", "object", "stack", n_train=16, n_test=2, width_px=64, height_px=48, supersample=2)
SCENES = {s.name: s for s in (*SUITE, QUICK)}


def object_camera_radius_m(object_radius_m: float, K_height_px: int, fy_px: float, fill: float = 1.3) -> float:
    """Orbit radius (m) at which the object's bounding sphere spans 1/``fill`` of the image height (≥ 0.55 m)."""
    tan_half = 0.5 * K_height_px / fy_px
    return max(0.55, fill * object_radius_m / tan_half)


def _build_object(spec: SuiteScene, out: Path) -> None:
    from n3dr.sim.dataset import default_intrinsics, render_nerf_dataset
    from n3dr.sim.scenes import load_scene

    sc = load_scene(spec.sim_scene, spec.seed)
    K = default_intrinsics(spec.width_px, spec.height_px)
    R = 0.5 * float(np.linalg.norm(sc.object_bbox_m[1] - sc.object_bbox_m[0]))
    r = object_camera_radius_m(R, K.height, K.fy)
    cz = float(sc.center_m[2])
    render_nerf_dataset(out, scene=spec.sim_scene, n_train=spec.n_train, n_test=spec.n_test, width_px=spec.width_px,
                        height_px=spec.height_px, seed=spec.seed, radius_m=r,
                        altitude_range_m=(cz - 0.25 * r, cz + 0.6 * r), environment="sky",
                        supersample=spec.supersample)


def _build_fox(spec: SuiteScene, out: Path) -> None:
    fox = FOX_DIR.resolve()
    meta = json.loads((fox / "transforms.json").read_text())
    frames = meta.pop("frames")
    for f in frames:
        f["file_path"] = str((fox / f["file_path"]).resolve())
    test = frames[::10]
    train = [f for i, f in enumerate(frames) if i % 10]
    out.mkdir(parents=True, exist_ok=True)
    (out / "transforms.json").write_text(json.dumps({**meta, "frames": train}))
    (out / "transforms_test.json").write_text(json.dumps({**meta, "frames": test}))


def _build_room(spec: SuiteScene, out: Path) -> None:
    from n3dr.geometry import opengl_to_opencv
    from n3dr.session import atomic_write_image
    from n3dr.sim.camera import Renderer
    from n3dr.sim.dataset import default_intrinsics, nerf_dataset_meta, render_orbit_capture
    from n3dr.sim.scenes import load_scene

    n = spec.n_train + spec.n_test
    session = render_orbit_capture(out / "session", scene=spec.sim_scene, n_images=n, seed=spec.seed,
                                   width_px=spec.width_px, height_px=spec.height_px)
    truth = json.loads((session / "truth" / "transforms.json").read_text())
    frames = truth.pop("frames")
    every = max(2, round(n / max(spec.n_test, 1)))
    sc = load_scene(spec.sim_scene, spec.seed)
    K = default_intrinsics(spec.width_px, spec.height_px)
    renderer = Renderer(sc, K, nthreads=0)
    (out / "masks").mkdir(parents=True, exist_ok=True)
    train, test = [], []
    for i, f in enumerate(frames):
        rel = os.path.relpath((session / "truth" / f["file_path"]).resolve(), out.resolve())  # survives the rename
        f = {**f, "file_path": rel, "pose_source": "exact"}
        if i % every == every // 2 and len(test) < spec.n_test:
            mask = renderer.render(opengl_to_opencv(np.asarray(f["transform_matrix"]))).object_mask
            name = f"test_{len(test):04d}.png"
            atomic_write_image(out / "masks" / name, (mask * 255).astype(np.uint8))
            f["mask_path"] = f"masks/{name}"
            test.append(f)
        else:
            train.append(f)
    head = {**truth, "n3dr": nerf_dataset_meta(sc), "scene": spec.sim_scene, "environment": "room"}
    (out / "transforms.json").write_text(json.dumps({**head, "frames": train}))
    (out / "transforms_test.json").write_text(json.dumps({**head, "frames": test}))


def build_scene(spec: SuiteScene, cache_dir: Path) -> Path:
    """The dataset folder of ``spec`` under ``cache_dir`` (built on first use, then reused)."""
    out = Path(cache_dir) / spec.key()
    if (out / "DONE").exists():
        return out
    tmp = out.with_name(out.name + f".tmp{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    {"object": _build_object, "fox": _build_fox, "room": _build_room}[spec.kind](spec, tmp)
    (tmp / "DONE").write_text(json.dumps(asdict(spec)))
    shutil.rmtree(out, ignore_errors=True)
    tmp.rename(out)
    return out


def dilate(masks: np.ndarray, px: int) -> np.ndarray:
    """Masks (N, H, W) bool grown by ``px`` pixels (a (2 px + 1)² square)."""
    import cv2

    if px <= 0:
        return masks
    k = np.ones((2 * px + 1, 2 * px + 1), np.uint8)
    return np.stack([cv2.dilate(m.astype(np.uint8), k) > 0 for m in masks])


def heldout_metrics(model, rays, hw: tuple[int, int], images: np.ndarray, masks: np.ndarray | None,
                    views: list[int], lpips_net: str | None, render_dir: Path | None = None) -> dict:
    """Mean metrics over ``views`` rendered at the given poses: psnr, psnr_object, ssim, lpips_<net>.

    ``render_dir``: also write ``view_XXXX.png`` (render above ground truth) there.
    """
    from n3dr.evaluate.metrics import image_metrics
    from n3dr.nerf.export import render_image

    per = []
    for i in views:
        r = render_image(model, rays, i, hw)
        gt = images[i].astype(np.float32) / 255.0
        per.append(image_metrics(r["rgb"], gt, None if masks is None else masks[i], lpips_net))
        if render_dir is not None:
            import cv2

            Path(render_dir).mkdir(parents=True, exist_ok=True)
            both = (np.concatenate([r["rgb"], gt], axis=0)[..., ::-1] * 255 + 0.5).clip(0, 255).astype(np.uint8)
            cv2.imwrite(str(Path(render_dir) / f"view_{i:04d}.png"), both)
    return {k: float(np.mean([p[k] for p in per])) for k in per[0]} | {"n_views": len(views)}


def checkpoints_for(minutes: float) -> list[float]:
    """Evaluation times (minutes): the issue's 2, 5, 10 that fall inside the budget, and the budget."""
    pts = [c for c in (2.0, 5.0, 10.0) if c < minutes - 1e-6]
    return [*pts, float(minutes)]


def train_and_measure(dataset_dir: Path, *, params, camera_opt: str, normalization: Literal["object", "cameras"],
                      checkpoints_min: list[float], eval_views: int, final_views: int | None = None,
                      lpips_net: str | None = "alex",
                      threads: int | None = 2, seed: int = 0, mask_dilate_px: int = 4, console=None,
                      render_dir: Path | None = None, unbounded: str = "auto", run_dir: Path | None = None,
                      final_also: dict[str, dict] | None = None) -> dict:
    """Train ``params`` on a dataset folder; held-out metrics at each checkpoint (the last on every view).

    ``run_dir``: keep the run folder (run.json, last checkpoint) there instead of a temporary one.
    ``final_also``: label → render-time parameter overrides (e.g. ``{"occ_eval_subdivide": 1}``),
    each measured on the final checkpoint as well (the same field, rendered differently).
    """
    import tempfile

    import torch
    from rich.console import Console

    from n3dr.nerf.config import NerfConfig
    from n3dr.nerf.data import load_dataset_dir
    from n3dr.nerf.trainer import Trainer, to_tensors

    console = console or Console(stderr=True)
    minutes = max(checkpoints_min)
    params = params.with_(max_minutes=minutes, max_iters=10**9)
    cfg = NerfConfig(preset="cpu", camera_opt=camera_opt, threads=threads, seed=seed, max_minutes=minutes,  # type: ignore[arg-type]
                     unbounded=unbounded, resume=False)  # type: ignore[arg-type]
    splits = load_dataset_dir(Path(dataset_dir), params.max_width_px)
    test = splits.test
    assert test is not None, f"{dataset_dir} has no held-out split"
    masks = None if test.masks is None else dilate(test.masks, mask_dilate_px)
    norm = _object_normalization(splits.train) if normalization == "object" else None
    n_all = len(test)
    sub = sorted({int(round(k)) for k in np.linspace(0, n_all - 1, min(eval_views, n_all))})
    curve: list[dict] = []
    pending = [c for c in checkpoints_min if c < minutes - 1e-6]
    state: dict = {"test": None}

    def measure(tr: Trainer, views: list[int], at_min: float, render_to: Path | None = None) -> None:
        t0 = time.perf_counter()
        if state["test"] is None:
            state["test"] = to_tensors(test, tr.norm, tr.device)
        tt = state["test"]
        tr.model.eval()
        with torch.no_grad():
            m = heldout_metrics(tr.model, tt.rays, tt.hw, test.images, masks, views, lpips_net, render_to)
        tr.model.train()
        occ = tr.model.occupancy
        pt = {"minutes": at_min, "train_s": round(tr.elapsed_s, 1), "step": tr.step, **m, "load": os.getloadavg()[0],
              "render_s": round(time.perf_counter() - t0, 1),
              "occupied": None if occ is None else float(occ.occupied.float().mean())}
        curve.append(pt)
        console.print(f"  {Path(dataset_dir).name} {at_min:4.1f} min step {tr.step:6d}: PSNR {m['psnr']:.2f}"
                      + (f", object {m['psnr_object']:.2f}" if "psnr_object" in m else "")
                      + f", SSIM {m['ssim']:.3f} ({m['n_views']} views, load {pt['load']:.1f})")
        tr.paused_s += time.perf_counter() - t0

    def callback(tr: Trainer, step: int) -> None:
        if pending and tr.elapsed_s >= 60.0 * pending[0]:
            measure(tr, sub, pending.pop(0))

    with tempfile.TemporaryDirectory() as tmp_run:
        run = Path(tmp_run) if run_dir is None else Path(run_dir)
        tr = Trainer(splits.train, cfg, run, params=params, console=console, callbacks=[callback],
                     normalization=norm)
        summary = tr.train()
        last = list(range(n_all)) if final_views is None or final_views >= n_all else \
            sorted({int(round(k)) for k in np.linspace(0, n_all - 1, final_views)})
        measure(tr, last, minutes, render_dir)
        also: dict[str, dict] = {}
        for label, overrides in (final_also or {}).items():
            t_also = time.perf_counter()
            tr.model.params = params.with_(**overrides)
            tr.model.eval()
            with torch.no_grad():
                tt = state["test"]
                also[label] = heldout_metrics(tr.model, tt.rays, tt.hw, test.images, masks, last, lpips_net) | {
                    "overrides": overrides, "render_s": round(time.perf_counter() - t_also, 1)}
            tr.model.params = params
            console.print(f"  {Path(dataset_dir).name} final, {label}: PSNR {also[label]['psnr']:.2f}"
                          + (f", object {also[label]['psnr_object']:.2f}" if "psnr_object" in also[label] else ""))
    return {"curve": curve, "final": curve[-1], "final_also": also, "train": summary, "camera_opt": tr.camera_opt_mode,
            "unbounded": tr.unbounded,
            "normalization": normalization, "n_train": len(splits.train), "n_test": n_all,
            "image_hw": [splits.train.height, splits.train.width], "params": params.to_dict()}


def _object_normalization(train):
    """Object-centred normalisation from the dataset's n3dr block (interface 6), or None (fit to the cameras)."""
    from n3dr.nerf.data import object_normalization

    return object_normalization(train.meta)


# ----------------------------------------------------------------------------- reporting


def table_markdown(results: dict) -> str:
    """A markdown table: per scene and variant, object / full-frame PSNR at each checkpoint, final SSIM, LPIPS."""
    rows = []
    mins = sorted({pt["minutes"] for sc in results.values() for v in sc.values() for pt in v["curve"]})
    head = "| scene | variant | " + " | ".join(f"{m:g} min obj / full" for m in mins) + " | SSIM | LPIPS | steps | it/s |"
    rows.append(head)
    rows.append("|" + "---|" * (head.count("|") - 1))
    for scene, variants in results.items():
        for name, r in variants.items():
            by = {pt["minutes"]: pt for pt in r["curve"]}
            cells = []
            for m in mins:
                pt = by.get(m)
                if pt is None:
                    cells.append("–")
                else:
                    o = pt.get("psnr_object")
                    cells.append(f"{o:.2f} / {pt['psnr']:.2f}" if o is not None else f"– / {pt['psnr']:.2f}")
            f = r["final"]
            lp = next((v for k, v in f.items() if k.startswith("lpips")), float("nan"))
            rows.append(f"| {scene} | {name} | " + " | ".join(cells)
                        + f" | {f['ssim']:.3f} | {lp:.3f} | {r['train']['steps']} | {r['train']['it_per_s']:.1f} |")
    return "\n".join(rows)


def plot_png(results: dict, path: Path) -> Path:
    """PSNR (object solid, full frame dashed) against training minutes, one panel per scene."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(results)
    cols = min(4, n)
    rows = math.ceil(n / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.6 * cols, 2.9 * rows), squeeze=False)
    colours = {"new": "tab:blue", "baseline": "tab:grey"}  # other variants: one colour each, same in every panel
    others = iter(["tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown", "tab:pink", "tab:olive", "tab:cyan"])
    for variants in results.values():
        for name in variants:
            if name not in colours:
                colours[name] = next(others, "black")
    for ax, (scene, variants) in zip(axes.flat, results.items(), strict=False):
        for name, r in variants.items():
            t = [pt["minutes"] for pt in r["curve"]]
            c = colours[name]
            if all("psnr_object" in pt for pt in r["curve"]):
                ax.plot(t, [pt["psnr_object"] for pt in r["curve"]], "o-", color=c, label=f"{name} object")
            ax.plot(t, [pt["psnr"] for pt in r["curve"]], "s--", color=c, label=f"{name} full", alpha=0.7)
        ax.set_title(scene)
        ax.set_xlabel("training minutes")
        ax.set_ylabel("PSNR (dB)")
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[n:]:
        ax.axis("off")
    for ax, variants in zip(axes.flat, results.values(), strict=False):
        if variants:
            ax.legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)
