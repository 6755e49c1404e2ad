"""``n3dr evaluate``'s pipeline: load, align, measure, render, write metrics.json and a PNG.

:func:`evaluate_clouds` is pure (arrays in, a metrics dict out); :func:`evaluate_paths` adds the
files; :func:`print_table` the terminal table. metrics.json (all distances in metres)::

    {"recon": ..., "reference": ..., "n_points": {...},
     "alignment": {"method", "matrix" (4x4, recon → reference), "scale", "rotation_deg",
                   "translation_m", "fitness", "candidate", "candidates", ...},
     "hausdorff": {"symmetric_m", "recon_to_reference_m", "reference_to_recon_m", "p95_..."},
     "wasserstein": {"value_m", "estimator", "n_points", "seed"},
     "chamfer": {"mean_m", "recon_to_reference_m", "reference_to_recon_m"},
     "accuracy" / "completeness" / "fscore": {"<threshold in m>": fraction, ...},
     "psnr" / "ssim" / "lpips": {"mean", "std"[, "net"]}, "render": {views, size, shading, ...},
     "unaligned": {the same metric keys for the reconstruction as given}}

With ``registration = "none"`` (``--no-align``) the top level is the as-given evaluation and
``unaligned`` is absent.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from n3dr.evaluate.align import align_similarity, apply_similarity
from n3dr.evaluate.cloud import as_points
from n3dr.evaluate.config import EvaluationConfig
from n3dr.evaluate.distances import hausdorff, wasserstein
from n3dr.evaluate.splat import (
    RenderSettings,
    estimate_normals,
    median_spacing_m,
    render_cloud,
    shade_normals,
    virtual_cameras,
)

__all__ = ["evaluate_clouds", "evaluate_paths", "print_table"]

SPLAT_SPACING_FACTOR = 1.5
"""Splat radius in units of the cloud's median nearest-neighbour spacing (closes sampling gaps)."""
METRIC_KEYS = ("hausdorff", "wasserstein", "chamfer", "accuracy", "completeness", "fscore", "psnr", "ssim", "lpips")


def _subsample(p: np.ndarray, c: np.ndarray | None, n: int, rng: np.random.Generator):
    if len(p) <= n:
        return p, c
    i = np.sort(rng.choice(len(p), n, replace=False))
    return p[i], (c[i] if c is not None else None)


LUMA_WEIGHTS = np.array([0.299, 0.587, 0.114])
"""Rec. 601 luma weights: what a monochrome sensor's grey level approximates."""


def is_grey(colors: np.ndarray, tol: float = 4.0 / 255.0) -> bool:
    """True when 99 % of the colours (N, 3) have equal channels within ``tol`` (a monochrome capture).

    A NeRF trained on grey images predicts three channels that agree to a few 8-bit levels (the
    demo's cloud: at most 2/255 apart), a textured reference differs by up to the full range.
    """
    c = np.asarray(colors, dtype=np.float64)
    return bool(len(c) == 0 or float(np.percentile(np.ptp(c, axis=1), 99.0)) <= tol)


def to_grey(colors: np.ndarray) -> np.ndarray:
    """Colours (N, 3) → their luma repeated on three channels (N, 3)."""
    y = np.asarray(colors, dtype=np.float64) @ LUMA_WEIGHTS
    return np.repeat(y[:, None], 3, axis=1)


def _mean_std(v: list[float]) -> dict[str, float]:
    a = np.asarray(v, dtype=np.float64)
    fin = a[np.isfinite(a)]
    if len(fin) < len(a):  # identical renders give PSNR = inf
        return {"mean": float("inf"), "std": 0.0, "n": len(a)}
    return {"mean": float(a.mean()), "std": float(a.std()), "n": len(a)}


def geometry_metrics(rec: np.ndarray, ref: np.ndarray, cfg: EvaluationConfig) -> dict[str, Any]:
    """Hausdorff, Wasserstein, chamfer and accuracy/completeness/F-score per threshold."""
    d_rec, _ = cKDTree(ref).query(rec, k=1)
    d_ref, _ = cKDTree(rec).query(ref, k=1)
    out: dict[str, Any] = {
        "hausdorff": hausdorff(rec, ref).to_dict(),
        "wasserstein": wasserstein(rec, ref, n_points=cfg.wasserstein_points, seed=cfg.seed).to_dict(),
        "chamfer": {"mean_m": float(0.5 * (d_rec.mean() + d_ref.mean())), "recon_to_reference_m": float(d_rec.mean()),
                    "reference_to_recon_m": float(d_ref.mean())},
        "accuracy": {}, "completeness": {}, "fscore": {},
    }
    for t in cfg.thresholds_m:
        a, c = float(np.mean(d_rec <= t)), float(np.mean(d_ref <= t))
        key = f"{t:g}"
        out["accuracy"][key], out["completeness"][key] = a, c
        out["fscore"][key] = 0.0 if a + c == 0 else 2 * a * c / (a + c)
    return out


class _Renderer:
    """Renders clouds from the shared virtual cameras with the shared splatting."""

    def __init__(self, ref: np.ndarray, cfg: EvaluationConfig, shading: str) -> None:
        lo, hi = ref.min(0), ref.max(0)
        self.center = 0.5 * (lo + hi)
        self.radius = float(np.linalg.norm(ref - self.center, axis=1).max())
        self.settings = RenderSettings(n_views=cfg.render_views, size_px=cfg.render_size_px)
        self.K, self.poses = virtual_cameras(self.center, self.radius, self.settings)
        self.shading = shading

    def render_all(self, pts: np.ndarray, cols: np.ndarray | None) -> list[np.ndarray]:
        spacing = median_spacing_m(pts)
        normals = estimate_normals(pts) if self.shading == "normals" else None
        out = []
        for T in self.poses:
            c = shade_normals(pts, normals, T[:3, 3]) if normals is not None else cols
            rgb, _ = render_cloud(pts, c, T, self.K, SPLAT_SPACING_FACTOR * max(spacing, 1e-6), self.settings.max_radius_px)
            out.append(rgb)
        return out


class _Lpips:
    """LPIPS of many renders against fixed reference renders (reference features computed once)."""

    def __init__(self, net: str) -> None:
        from n3dr.evaluate.metrics import _LPIPS_CACHE

        if net not in _LPIPS_CACHE:
            from n3dr.evaluate.lpips import LPIPS

            _LPIPS_CACHE[net] = LPIPS(net).eval()
        self.model = _LPIPS_CACHE[net]
        self.net = net
        self._ref: list | None = None

    def _feats(self, imgs: list[np.ndarray]) -> list:
        import torch

        x = torch.from_numpy(np.stack(imgs).astype(np.float32)).permute(0, 3, 1, 2) * 2 - 1
        with torch.no_grad():
            return [f / (f.pow(2).sum(1, keepdim=True).sqrt() + 1e-10) for f in self.model.features(x)]  # type: ignore[attr-defined]

    def set_reference(self, imgs: list[np.ndarray]) -> None:
        self._ref = self._feats(imgs)

    def __call__(self, imgs: list[np.ndarray]) -> list[float]:
        import torch

        assert self._ref is not None
        total = 0.0
        with torch.no_grad():
            for fa, fb, head in zip(self._feats(imgs), self._ref, self.model.heads, strict=True):  # type: ignore[attr-defined]
                total = total + head((fa - fb) ** 2).mean(dim=(2, 3))
        return [float(v) for v in total.view(-1)]  # type: ignore[union-attr]


def image_scores(a: list[np.ndarray], b: list[np.ndarray], lp: _Lpips) -> dict[str, Any]:
    """PSNR / SSIM / LPIPS mean and std over image pairs (reconstruction ``a``, reference ``b``,
    whose LPIPS features ``lp`` holds)."""
    from n3dr.evaluate.metrics import psnr, ssim

    p = [psnr(x, y) for x, y in zip(a, b, strict=True)]
    s = [ssim(x, y) for x, y in zip(a, b, strict=True)]
    return {"psnr": _mean_std(p), "ssim": _mean_std(s), "lpips": {**_mean_std(lp(a)), "net": lp.net}}


def evaluate_clouds(recon_m: np.ndarray, reference_m: np.ndarray, cfg: EvaluationConfig | None = None, *,
                    recon_colors: np.ndarray | None = None, reference_colors: np.ndarray | None = None,
                    keep_renders: int = 4) -> tuple[dict[str, Any], dict[str, list[np.ndarray]]]:
    """All metrics of ``recon_m`` (N, 3) against ``reference_m`` (M, 3): ``(metrics, renders)``.

    ``renders`` holds ``keep_renders`` evenly spread views of ``reference`` and ``recon`` (the
    aligned one when aligning) for the side-by-side figure.
    """
    cfg = cfg or EvaluationConfig()
    rec = as_points(recon_m, "reconstruction")
    ref = as_points(reference_m, "reference")
    rng = np.random.default_rng(cfg.seed)
    rec_g, _ = _subsample(rec, None, cfg.chamfer_points, rng)
    ref_g, _ = _subsample(ref, None, cfg.chamfer_points, rng)
    shading = "colors" if recon_colors is not None and reference_colors is not None else "normals"
    if shading == "colors" and (is_grey(recon_colors) or is_grey(reference_colors)):
        # a monochrome capture (the AI-deck's BW camera) against a coloured reference: compare both
        # in grey, else PSNR / SSIM / LPIPS score the reference's hue, which no grey cloud can have
        shading = "grey"
        recon_colors, reference_colors = to_grey(recon_colors), to_grey(reference_colors)
    rec_r, rec_c = _subsample(rec, recon_colors, cfg.render_points, rng)
    ref_r, ref_c = _subsample(ref, reference_colors, cfg.render_points, rng)
    renderer = _Renderer(ref, cfg, shading)
    ref_imgs = renderer.render_all(ref_r, ref_c)
    lp = _Lpips(cfg.lpips_net)
    lp.set_reference(ref_imgs)

    def block(T: np.ndarray | None) -> tuple[dict[str, Any], list[np.ndarray]]:
        g = geometry_metrics(rec_g if T is None else apply_similarity(T, rec_g), ref_g, cfg)
        imgs = renderer.render_all(rec_r if T is None else apply_similarity(T, rec_r), rec_c)
        g.update(image_scores(imgs, ref_imgs, lp))
        return g, imgs

    metrics: dict[str, Any] = {"n_points": {"recon": len(rec), "reference": len(ref), "distances": [len(rec_g), len(ref_g)],
                                            "rendered": [len(rec_r), len(ref_r)]}}
    if cfg.registration == "none":
        T = np.eye(4)
        metrics["alignment"] = {"method": "none", "matrix": T.tolist(), "scale": 1.0}
        main, rec_imgs = block(None)
        metrics.update(main)
    else:
        res = align_similarity(rec, ref, seed=cfg.seed, use_fgr=cfg.registration == "fgr+icp")
        metrics["alignment"] = {"method": cfg.registration, **res.to_dict()}
        main, rec_imgs = block(res.T)
        metrics.update(main)
        metrics["unaligned"], _ = block(None)
    metrics["render"] = {"views": cfg.render_views, "size_px": cfg.render_size_px, "hfov_deg": renderer.settings.hfov_deg,
                         "elevation_deg": list(renderer.settings.elevation_deg), "shading": shading,
                         "center_m": renderer.center.tolist(), "camera_distance_m": float(np.linalg.norm(renderer.poses[0][:3, 3] - renderer.center))}
    pick = np.unique(np.linspace(0, len(ref_imgs) - 1, min(keep_renders, len(ref_imgs))).round().astype(int))
    return metrics, {"reference": [ref_imgs[i] for i in pick], "recon": [rec_imgs[i] for i in pick]}


def _finite(obj: Any) -> Any:
    """JSON-safe copy: non-finite floats become None (strict JSON has no inf/NaN)."""
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_finite(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def save_side_by_side(renders: dict[str, list[np.ndarray]], path: Path, title: str = "") -> None:
    """A PNG with the reference's renders on top and the reconstruction's below."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(renders["reference"])
    fig, axes = plt.subplots(2, n, figsize=(2.6 * n, 5.4), squeeze=False)
    for row, key in enumerate(("reference", "recon")):
        for j, img in enumerate(renders[key]):
            ax = axes[row][j]
            ax.imshow(np.clip(img, 0, 1))
            ax.set_xticks([])
            ax.set_yticks([])
            if j == 0:
                ax.set_ylabel("reference" if key == "reference" else "reconstruction")
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    tmp = path.with_name(path.name + ".tmp.png")
    fig.savefig(tmp, dpi=100)
    plt.close(fig)
    tmp.replace(path)


def evaluate_paths(recon: str | Path, reference: str | Path, out_json: Path, cfg: EvaluationConfig) -> dict[str, Any]:
    """Load both inputs, evaluate, write ``out_json`` and ``<out_json stem>_renders.png`` beside it."""
    from n3dr.errors import InputError
    from n3dr.evaluate.io import load_geometry, resolve_recon
    from n3dr.session import atomic_write_json

    rec_path = resolve_recon(recon)
    g_rec = load_geometry(rec_path, mesh_points=cfg.chamfer_points, seed=cfg.seed, what="reconstruction")
    g_ref = load_geometry(reference, mesh_points=cfg.chamfer_points, seed=cfg.seed + 1, what="reference")
    metrics, renders = evaluate_clouds(g_rec.points_m, g_ref.points_m, cfg, recon_colors=g_rec.colors,
                                       reference_colors=g_ref.colors)
    metrics = {"recon": str(rec_path), "recon_kind": g_rec.kind, "reference": str(g_ref.path), "reference_kind": g_ref.kind,
               **metrics}
    png = out_json.with_name(out_json.stem + "_renders.png")
    metrics["figure"] = str(png)
    try:
        out_json.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_json(out_json, _finite(metrics))
        save_side_by_side(renders, png, f"{rec_path.name} vs {g_ref.path.name}")
    except OSError as e:
        raise InputError(f"cannot write {out_json}: {e.strerror or e}", hint="pass --out to a writable folder") from e
    return metrics


def _fmt(v: Any, unit: str = "") -> str:
    if v is None:
        return "—"
    if isinstance(v, float):
        if not math.isfinite(v):
            return "∞"
        if unit == "mm":
            return f"{v * 1000:.2f} mm"
        return f"{v:.4f}" if abs(v) < 10 else f"{v:.2f}"
    return str(v)


def metric_rows(m: dict[str, Any]) -> list[tuple[str, str]]:
    """(label, value) rows of one metrics block, in the table's order."""
    rows = [
        ("Hausdorff (symmetric)", _fmt(m["hausdorff"]["symmetric_m"], "mm")),
        ("  recon → reference", _fmt(m["hausdorff"]["recon_to_reference_m"], "mm")),
        ("  reference → recon", _fmt(m["hausdorff"]["reference_to_recon_m"], "mm")),
        ("Wasserstein W1", _fmt(m["wasserstein"]["value_m"], "mm")),
        ("chamfer", _fmt(m["chamfer"]["mean_m"], "mm")),
    ]
    for k in m["accuracy"]:
        t = f"{float(k) * 1000:g} mm"
        rows += [(f"accuracy @ {t}", _fmt(m["accuracy"][k])), (f"completeness @ {t}", _fmt(m["completeness"][k])),
                 (f"F-score @ {t}", _fmt(m["fscore"][k]))]
    for k, label, nd in (("psnr", "PSNR (dB)", 2), ("ssim", "SSIM", 4), ("lpips", "LPIPS", 4)):
        mu, sd = m[k]["mean"], m[k]["std"]
        rows.append((label, "∞" if mu is None or not math.isfinite(mu) else f"{mu:.{nd}f} ± {sd:.{nd}f}"))
    return rows


def print_table(metrics: dict[str, Any], console: Any = None) -> None:
    """A rich table: metric | aligned | as given."""
    from rich.console import Console
    from rich.table import Table

    con = console or Console()
    al = metrics["alignment"]
    t = Table(title=f"{Path(metrics.get('recon', 'recon')).name} vs {Path(metrics.get('reference', 'reference')).name}")
    t.add_column("metric")
    unaligned = metrics.get("unaligned")
    t.add_column("aligned" if unaligned else "as given (no alignment)", justify="right")
    if unaligned:
        t.add_column("as given", justify="right")
    main = metric_rows(metrics)
    other = metric_rows(unaligned) if unaligned else None
    for i, (label, val) in enumerate(main):
        t.add_row(label, val, *([other[i][1]] if other else []))
    con.print(t)
    if al["method"] != "none":
        con.print(f"alignment ({al['method']}, best start {al['candidate']}): scale {al['scale']:.4f}, "
                  f"rotation {al['rotation_deg']:.2f}°, translation ({', '.join(f'{v:.3f}' for v in al['translation_m'])}) m, "
                  f"fitness {al['fitness']:.3f} at {al['threshold_m'] * 1000:.1f} mm")
    if "figure" in metrics:
        con.print(f"renders: {metrics['figure']}")
