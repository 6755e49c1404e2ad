"""``report.md`` with PNG figures for a reconstructed session (matplotlib, Agg backend).

Figures (``OUT/report/``): ``tracks.png`` (UAV tracks top-down, image positions by pose source,
the object box), ``coverage.png`` (points per region over time, from ``coverage.jsonl``),
``residuals.png`` (SfM-vs-UAV distance per image, per UAV, against capture time),
``renders.png`` (held-out renders beside the captured images) and ``timings.png`` (stages; the
NeRF's evaluation + export bar split into held-out evaluation, video, point cloud and mesh).
A figure whose data the session lacks is replaced by a sentence saying so.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from n3dr.fusion.fuse import FusionResult
from n3dr.fusion.reconstruct import PHASES_KEY, stage_timings

UAV_COLOURS = ["#1f77b4", "#d62728", "#2ca02c", "#9467bd"]


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def fig_tracks(result: FusionResult, path: Path) -> str:
    plt = _plt()
    from n3dr.fusion.fuse import body_pose
    from n3dr.session import Session

    recs, _ = Session.open(result.session_dir).read_frames()
    fig, ax = plt.subplots(figsize=(6.4, 6.0), dpi=110)
    for k in sorted({r.uav for r in recs}):
        pos = np.array([body_pose(r)[:3, 3] for r in sorted(recs, key=lambda r: r.t_capture) if r.uav == k and r.pose is not None])
        if len(pos):
            ax.plot(pos[:, 0], pos[:, 1], "-", lw=0.8, color=UAV_COLOURS[k % 4], alpha=0.6, label=f"UAV {k} track (positioning)")
    for src, marker in (("sfm", "o"), ("uav", "x")):
        fr = [f for f in result.frames if f.source == src]
        if fr:
            c = np.array([f.T_world_cam[:3, 3] for f in fr])
            ax.scatter(c[:, 0], c[:, 1], s=14, marker=marker, c=[UAV_COLOURS[f.uav % 4] for f in fr],
                       label=f"image, pose from {src} ({len(fr)})")
    lo, hi = result.object_bbox_m
    ax.add_patch(plt.Rectangle((lo[0], lo[1]), hi[0] - lo[0], hi[1] - lo[1], fill=False, ec="k", lw=1.2, label="object box"))
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title("UAV tracks and image positions (top-down, world frame)")
    ax.legend(fontsize=7, loc="upper right")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return f"![tracks]({path.parent.name}/{path.name})"


def fig_coverage(session_dir: Path, path: Path) -> str:
    from n3dr.session import read_jsonl

    recs = [r for r in read_jsonl(Path(session_dir) / "coverage.jsonl").records if isinstance(r.get("points"), list)]
    if not recs:
        return "_No coverage.jsonl records in this session (the static orbit, or no planner update): no coverage figure._"
    plt = _plt()
    t0 = recs[0].get("t", 0.0)
    t = np.array([r.get("t", 0.0) - t0 for r in recs])
    n_reg = max(len(r["points"]) for r in recs)
    fig, ax = plt.subplots(figsize=(7.0, 3.6), dpi=110)
    for k in range(n_reg):
        pts = [r["points"][k] if k < len(r["points"]) else np.nan for r in recs]
        ax.step(t, pts, where="post", label=f"region {k}")
    taus = [r.get("tau") for r in recs if isinstance(r.get("tau"), int | float)]
    if taus:
        ax.axhline(taus[-1], color="k", ls="--", lw=0.8, label="τ (last)")
    ax.set_xlabel("time since the first planner update (s)")
    ax.set_ylabel("object points seen (S_k)")
    ax.set_title("coverage per region over time")
    ax.legend(fontsize=7, ncol=2)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return f"![coverage]({path.parent.name}/{path.name})"


def fig_residuals(result: FusionResult, path: Path) -> str:
    fr = [f for f in result.frames if f.residual_m is not None]
    if not fr:
        return "_No image was both registered by SfM and positioned by the UAV: no residuals._"
    plt = _plt()
    t0 = min(f.t_capture for f in result.frames)
    fig, ax = plt.subplots(figsize=(7.0, 3.4), dpi=110)
    for k in sorted({f.uav for f in fr}):
        ff = [f for f in fr if f.uav == k]
        ax.plot([f.t_capture - t0 for f in ff], [100 * f.residual_m for f in ff], ".", ms=4, color=UAV_COLOURS[k % 4],
                label=f"UAV {k}: RMSE {100 * result.residuals_per_uav[k]['rmse_m']:.2f} cm")
    ax.axhline(100 * result.threshold_m, color="k", ls="--", lw=0.8, label=f"inlier threshold {100 * result.threshold_m:.0f} cm")
    ax.set_yscale("log")
    ax.set_xlabel("capture time (s)")
    ax.set_ylabel("|SfM centre − UAV camera position| (cm)")
    ax.set_title(f"pose residuals after the Sim3 ({result.alignment})")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3, which="both")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return f"![residuals]({path.parent.name}/{path.name})"


def fig_renders(out_dir: Path, metrics: dict, path: Path, max_views: int = 6) -> str:
    import cv2

    views = (metrics.get("test") or {}).get("per_view") or []
    pairs = []
    for v in views[:max_views]:
        stem = Path(v["file"]).stem
        r = cv2.imread(str(out_dir / "renders" / "test" / f"{stem}.png"))
        g = cv2.imread(str((out_dir / "dataset" / v["file"]).resolve()))
        if r is not None and g is not None:
            pairs.append((stem, g[..., ::-1], r[..., ::-1], v.get("psnr")))
    if not pairs:
        return "_No held-out views were rendered: no render grid._"
    plt = _plt()
    fig, axes = plt.subplots(len(pairs), 2, figsize=(6.0, 2.3 * len(pairs)), dpi=100, squeeze=False)
    for row, (stem, g, r, psnr) in zip(axes, pairs, strict=True):
        row[0].imshow(g)
        row[0].set_title(f"captured {stem}", fontsize=8)
        row[1].imshow(r)
        row[1].set_title(f"NeRF render ({psnr:.1f} dB)" if psnr is not None else "NeRF render", fontsize=8)
        for a in row:
            a.axis("off")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return f"![renders]({path.parent.name}/{path.name})"


PHASE_COLOURS = {"eval_s": "#dd8452", "video_s": "#55a868", "cloud_s": "#c44e52", "mesh_s": "#8172b3"}
"""Segments of the ``nerf_eval_export`` bar in ``timings.png``; what is left of the bar (loading) stays blue."""


def fig_timings(timings: dict, path: Path) -> str:
    """Bars of the stages (seconds); the ``nerf_eval_export`` bar stacked by its phases when they are known."""
    plt = _plt()
    flat = stage_timings(timings)
    items = [(k.removesuffix("_s"), v) for k, v in flat.items() if k != "total_s"]
    phases = timings.get(PHASES_KEY) or {}
    fig, ax = plt.subplots(figsize=(6.0, 2.6), dpi=110)
    ax.barh([k for k, _ in items], [v for _, v in items], color="#4c72b0")
    for i, (k, v) in enumerate(items):
        ax.text(v, i, f" {v:.1f} s", va="center", fontsize=8)
        if k == "nerf_eval_export" and phases:
            left = 0.0
            for name, x in phases.items():
                ax.barh([i], [x], left=left, color=PHASE_COLOURS.get(name, "#937860"), label=name.removesuffix("_s"))
                left += x
    if phases:
        ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.12, 0.5), title="eval + export", title_fontsize=7)
    ax.set_xlabel("seconds")
    ax.set_title(f"stage timings (total {timings.get('total_s', sum(v for _, v in items)):.0f} s)")
    fig.tight_layout()
    fig.savefig(path, bbox_inches="tight")
    plt.close(fig)
    return f"![timings]({path.parent.name}/{path.name})"


def write_report(result: FusionResult, metrics: dict, out_dir: Path) -> Path:
    """Write ``out_dir/report.md`` and ``out_dir/report/*.png``; returns the report's path."""
    out_dir = Path(out_dir)
    figs = out_dir / "report"
    figs.mkdir(parents=True, exist_ok=True)
    s = result.summary()
    test = (metrics.get("test") or {}).get("mean", {})
    lines = [
        f"# Reconstruction of `{result.session_dir.name}`", "",
        f"Pose source **{result.pose_source}**; {s['images_used']} of {s['images_taken']} images used "
        f"({', '.join(f'{v} from {k}' for k, v in s['frames_by_source'].items())}); SfM registered {s['registered']} "
        f"(model: {s['sfm_source']}). World frame = the positioning system's ({result.positioning}), metres.", "",
        "## Alignment", "",
        f"Similarity SfM → world by **{result.alignment}**: scale {result.sim3.scale:.5f}, translation "
        f"{np.round(result.sim3.t, 4).tolist()} m, inlier threshold {100 * result.threshold_m:.0f} cm.", "",
        "| UAV | images | inliers | RMSE (cm) | median (cm) | max (cm) | stamp lag (ms) |", "|---|---|---|---|---|---|---|",
    ]
    for k, v in result.residuals_per_uav.items():
        lag = v.get("stamp_lag_s")
        lines.append(f"| {k} | {v['n']} | {v['inliers']} | {100 * (v['rmse_m'] or 0):.2f} | {100 * (v['median_m'] or 0):.2f} | "
                     f"{100 * (v['max_m'] or 0):.2f} | {'n/a' if lag is None else f'{1000 * lag:+.0f}'} |")
    lines += ["", "Stamp lag: how late the image stamps are behind the exposures, from the residuals of the moving "
              "images (positive: add it to `mission.camera.capture_latency_s`; n/a: too little motion; a lag "
              "that is the same for a whole constant-speed orbit looks like a rotation, which the similarity absorbs)."]
    m = result.mount
    off = "estimated" if m.offset_estimated else f"configured; the positions scatter {100 * m.offset_spread_m:.1f} cm, too much to estimate it"
    lines += ["", f"Camera mount ({m.source}): offset {np.round(m.T_body_cam[:3, 3] * 100, 2).tolist()} cm in the body frame ({off}); "
              f"UAVs agree within {m.max_uav_angle_deg:.2f}° / {100 * m.max_uav_offset_m:.2f} cm"
              + ("." if m.consistent else f" — **{'; '.join(m.warnings)}**."),
              "", f"Object ({result.object_source}): centre {np.round(result.object_center_m, 3).tolist()} m, "
              f"bounding radius {result.object_radius_m:.3f} m.", ""]
    if result.skipped or result.problems:
        lines += ["Left out / tolerated:", ""] + [f"- `{d['file']}`: {d['reason']}" for d in result.skipped[:20]] + \
                 [f"- {p}" for p in result.problems] + [""]
    lines += ["## UAV tracks", "", fig_tracks(result, figs / "tracks.png"), "",
              "## Coverage over time", "", fig_coverage(result.session_dir, figs / "coverage.png"), "",
              "## Pose residuals", "", fig_residuals(result, figs / "residuals.png"), "",
              "## Held-out views", ""]
    if test:
        lines += [", ".join(f"{k} {v:.4f}" for k, v in test.items()) + f" (mean of {metrics['test']['n_views']} views)", ""]
    timings = metrics.get("timings_s", {})
    lines += [fig_renders(out_dir, metrics, figs / "renders.png"), "", "## Timings", "",
              fig_timings(timings, figs / "timings.png"), ""]
    if timings.get(PHASES_KEY):
        ph = timings[PHASES_KEY]
        lines += [f"NeRF evaluation + export {timings.get('nerf_eval_export_s', 0.0):.1f} s: held-out evaluation "
                  f"{ph.get('eval_s', 0.0):.1f} s, orbit video {ph.get('video_s', 0.0):.1f} s, depth point cloud "
                  f"{ph.get('cloud_s', 0.0):.1f} s, mesh (outlier removal, normals, Poisson) {ph.get('mesh_s', 0.0):.1f} s; "
                  "the rest is the run's set-up (dataset, model) and its bookkeeping.", ""]
    lines += ["## Outputs", "", "`transforms.json` (every image, pose source per frame), `colmap_world/` and "
              "`sparse_world.ply` (SfM in the world frame), `point_cloud.ply` and `mesh.ply` (NeRF, world frame, metres), "
              "`renders/test/`, `metrics.json`, `fusion.json`.", ""]
    path = out_dir / "report.md"
    from n3dr.session import atomic_write_text

    atomic_write_text(path, "\n".join(lines))
    return path
