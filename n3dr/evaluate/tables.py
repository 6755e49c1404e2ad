"""An experiment's outputs: ``results.csv``, ``tables.md`` (shaped like the paper's Tables I–IV)
and one PNG per figure (metric against the image budget or the number of regions)."""

from __future__ import annotations

import csv
import io
import math
from pathlib import Path
from typing import Any

__all__ = ["write_outputs"]

FIXED = ["cell", "object", "strategy", "uavs", "regions", "budget", "phase", "poses", "images", "images_uav0", "registered",
         "posed", "fusion_from_uav", "fusion_outliers", "fusion_alignment", "fusion_scale", "fusion_error",
         "planning_steps", "stopped_early", "points_coarse", "align_shift_m", "points", "status", "hausdorff_m", "wasserstein_m", "chamfer_m"]
TAIL = ["psnr", "ssim", "lpips"]
# (key, heading, lower is better, scale, format)
METRICS = [("psnr", "PSNR ↑", False, 1.0, "{:.2f}"), ("ssim", "SSIM ↑", False, 1.0, "{:.3f}"),
           ("lpips", "LPIPS ↓", True, 1.0, "{:.3f}"), ("hausdorff_m", "HD (mm) ↓", True, 1000.0, "{:.1f}"),
           ("wasserstein_m", "WD (mm) ↓", True, 1000.0, "{:.1f}"), ("chamfer_m", "CD (mm) ↓", True, 1000.0, "{:.1f}")]
LABELS = {"psnr": "PSNR (dB)", "ssim": "SSIM", "lpips": "LPIPS", "hausdorff_m": "Hausdorff (m)", "wasserstein_m": "Wasserstein (m)",
          "chamfer_m": "chamfer (m)"}


def _columns(rows: list[dict]) -> list[str]:
    extra = sorted({k for r in rows for k in r if k.startswith(("accuracy_", "completeness_", "fscore_"))},
                   key=lambda k: (k.split("_")[0], float(k.split("_")[1])))
    nerf = [k for k in ("nerf_steps", "nerf_s", "nerf_box_offset_m") if any(k in r for r in rows)]  # cells.nonrt = "nerf"
    return FIXED + nerf + extra + TAIL


def _fmt(v: Any) -> str:
    if isinstance(v, bool):
        return str(v).lower()
    if isinstance(v, float):
        if math.isnan(v):
            return ""
        return "inf" if math.isinf(v) else f"{v:.6g}"
    return "" if v is None else str(v)


def results_csv(rows: list[dict]) -> str:
    buf = io.StringIO()
    cols = _columns(rows)
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(cols)
    for r in rows:
        w.writerow([_fmt(r.get(c)) for c in cols])
    return buf.getvalue()


def _index(rows: list[dict]) -> dict[tuple, dict]:
    return {(r["cell"], r["phase"], r["poses"]): r for r in rows}


def _table_rows(t, base, idx: dict) -> list[tuple[Any, str, str, dict | None]]:
    from n3dr.evaluate.experiment import cells_of

    out = []
    for c in cells_of(base, t.vary):
        for ph in t.phases:
            for ps in (["sfm"] if ph == "near-rt" else t.poses):
                out.append((c, ph, ps, idx.get((c.id, ph, ps))))
    return out


def _fscore_key(rows: list[dict]) -> str | None:
    keys = sorted({k for r in rows for k in r if k.startswith("fscore_")}, key=lambda k: float(k.split("_")[1]))
    return "fscore_0.01" if "fscore_0.01" in keys else (keys[0] if keys else None)


def table_markdown(t, base, rows: list[dict]) -> str:
    idx = _index(rows)
    trs = _table_rows(t, base, idx)
    varied = [k for k in ("object", "strategy", "uavs", "regions", "budget") if getattr(t.vary, k)]
    show_phase, show_poses = len(t.phases) > 1, len(t.poses) > 1 and "non-rt" in t.phases
    fk = _fscore_key(rows)
    metrics = list(METRICS)
    if fk:
        metrics.append((fk, f"F@{float(fk.split('_')[1]) * 1000:g}mm ↑", False, 1.0, "{:.3f}"))
    head = [*varied, *(["phase"] if show_phase else []), *(["poses"] if show_poses else []), "images", *[m[1] for m in metrics]]
    best = {}
    for key, _, low, _, _ in metrics:
        vals = [r[key] for *_, r in trs if r is not None and isinstance(r.get(key), float) and math.isfinite(r[key])]
        if vals:
            best[key] = min(vals) if low else max(vals)
    lines = [f"### Table {t.id}: {t.title}", ""]
    fixed = {k: getattr(base, k) for k in ("object", "strategy", "uavs", "regions", "budget") if k not in varied}
    note = ", ".join(f"{k} = {v}" for k, v in fixed.items())
    if not show_phase:
        note += f", phase = {t.phases[0]}"
    if not show_poses and "non-rt" in t.phases:
        note += f", poses = {t.poses[0]}"
    lines += [f"Fixed: {note}." + (f" Mirrors the paper's {t.paper}." if t.paper else ""), ""]
    lines.append("| " + " | ".join(head) + " |")
    lines.append("|" + "|".join("---" for _ in head) + "|")
    for c, ph, ps, r in trs:
        cells = [str(getattr(c, k)) for k in varied]
        if show_phase:
            cells.append(ph)
        if show_poses:
            cells.append(ps if ph == "non-rt" else "sfm")
        if r is None:
            cells += ["—"] * (1 + len(metrics))
        else:
            cells.append(str(r.get("images", "")))
            for key, _, _, scale, fmt in metrics:
                v = r.get(key)
                if not isinstance(v, float) or math.isnan(v):
                    cells.append("—")
                    continue
                s = "∞" if math.isinf(v) else fmt.format(v * scale)
                cells.append(f"**{s}**" if key in best and v == best[key] else s)
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def figure_series(f, base, rows: list[dict]) -> dict[str, list[tuple[float, dict]]]:
    """A figure's lines: label → [(x, row)] sorted by x. ``x`` is the cell's ``f.x`` setting, or
    with ``x = "images"`` the images the cell used (its series then run over the budget)."""
    idx = _index(rows)
    trs = _table_rows(f, base, idx)
    series: dict[str, list[tuple[float, dict]]] = {}
    others = [k for k in ("object", "strategy", "uavs", "regions", "budget")
              if getattr(f.vary, k) and k != f.x and not (f.x == "images" and k == "budget")]
    for c, ph, ps, r in trs:
        if r is None:
            continue
        label = ", ".join([*(f"{getattr(c, k)}" if k != "uavs" else f"{c.uavs} UAV" for k in others),
                           *([ph] if len(f.phases) > 1 else []), *([ps] if len(f.poses) > 1 and ph == "non-rt" else [])]) or "base"
        x = r.get("images") if f.x == "images" else getattr(c, f.x)
        try:
            x = float(x)
        except (TypeError, ValueError):
            continue
        series.setdefault(label, []).append((x, r))
    return {k: sorted(v, key=lambda p: p[0]) for k, v in series.items()}


def figure_png(f, base, rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    series = figure_series(f, base, rows)
    n = len(f.metrics)
    fig, axes = plt.subplots(1, n, figsize=(4.2 * n, 3.4), squeeze=False)
    for ax, m in zip(axes[0], f.metrics, strict=True):
        for label, pts in series.items():
            xs = [p[0] for p in pts]
            ys = [p[1].get(m, float("nan")) for p in pts]
            ys = [y if isinstance(y, float) else float("nan") for y in ys]
            ax.plot(xs, ys, marker="o", label=label)
        ax.set_xlabel({"budget": "image budget", "regions": "regions R", "uavs": "UAVs", "images": "images used"}[f.x])
        ax.set_ylabel(LABELS.get(m, m.replace("_", " ")))
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=7)
    fig.suptitle(f"{f.id}: {f.title}", fontsize=9)
    fig.tight_layout()
    tmp = path.with_name(path.name + ".tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    tmp.replace(path)


def write_outputs(spec, cell_results: list[dict], out_dir: Path) -> list[str]:
    """Write results.csv, tables.md and the figures from the finished cells; returns the file names."""
    from n3dr.session import atomic_write_text

    rows = [r for d in cell_results for r in d["rows"]]
    files = []
    atomic_write_text(out_dir / "results.csv", results_csv(rows))
    files.append("results.csv")
    md = [f"# Experiment {spec.name}", "", spec.description, "",
          f"{len(cell_results)} cells, {len(rows)} rows. Metrics against the true object surface; "
          "best value of each column in bold. HD = symmetric Hausdorff, WD = Wasserstein W1, CD = chamfer.", ""]
    for t in spec.tables:
        md.append(table_markdown(t, spec.base, rows))
    for f in spec.figures:
        name = f"fig_{f.id}.png"
        figure_png(f, spec.base, rows, out_dir / name)
        files.append(name)
        md += [f"### Figure {f.id}: {f.title}", "", f"![{f.id}]({name})", ""]
    atomic_write_text(out_dir / "tables.md", "\n".join(md) + "\n")
    files.append("tables.md")
    return files
