"""Replay an image folder or a session through the streaming pipeline (``n3dr sfm``)."""

from __future__ import annotations

import asyncio
import csv
import json
import math
import statistics
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from n3dr.errors import InputError
from n3dr.geometry import CameraIntrinsics
from n3dr.nearrt.config import SfmConfig
from n3dr.nearrt.jobs import MergeReport
from n3dr.nearrt.pipeline import Frame, SfmPipeline
from n3dr.session import JsonlWriter, Session, atomic_write_json

IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm", ".webp"}


@dataclass
class ReplaySource:
    """Frames in capture order, the folder their keys are relative to, and load problems."""

    frames: list[Frame]
    image_root: Path
    problems: list[dict[str, Any]] = field(default_factory=list)
    expect_priors: bool = True
    """Frames should carry position priors (a session, or a folder with --priors)."""
    object_box_m: tuple[Any, Any] | None = None
    """The object's volume (centre, half extent), world metres: a session's ``orbit.json`` or config."""


class JsonlJournal:
    """A journal file with the :meth:`Session.journal_event` interface."""

    def __init__(self, path: Path) -> None:
        self._w = JsonlWriter(path)

    def journal_event(self, event: str, **fields: Any) -> dict[str, Any]:
        rec = {"t": time.time(), "event": event, **fields}
        self._w.append(rec)
        return rec

    def close(self) -> None:
        self._w.close()


def parse_camera(text: str, width: int, height: int) -> CameraIntrinsics:
    """``"fx,fy,cx,cy"`` → intrinsics of a ``width`` x ``height`` image."""
    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        raise InputError(f"--camera {text!r}: expected four numbers fx,fy,cx,cy") from None
    if len(vals) != 4 or not all(math.isfinite(v) and v > 0 for v in vals):
        raise InputError(f"--camera {text!r}: expected four positive numbers fx,fy,cx,cy")
    return CameraIntrinsics(int(width), int(height), *vals)


def read_priors_csv(path: Path) -> dict[str, tuple[float, float, float]]:
    """``name,x,y,z`` lines (header optional; ``#`` comments) → name (and file stem) → position.

    Non-numeric coordinates (``nan``, empty) are kept as NaN: the pipeline skips those
    priors with a reason.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"--priors {path}: no such file")
    out: dict[str, tuple[float, float, float]] = {}
    with open(path, newline="") as f:
        for n, row in enumerate(csv.reader(f), start=1):
            if not row or row[0].strip().startswith("#"):
                continue
            if len(row) < 4:
                raise InputError(f"{path.name} line {n}: expected name,x,y,z, got {len(row)} columns")
            vals = []
            for v in row[1:4]:
                try:
                    vals.append(float(v))
                except ValueError:
                    vals.append(float("nan"))
            if n == 1 and all(math.isnan(v) for v in vals):
                continue  # header
            name = row[0].strip()
            out[name] = (vals[0], vals[1], vals[2])
            out.setdefault(Path(name).name, out[name])
    return out


def frames_from_folder(
    images_dir: Path,
    *,
    camera: str | None,
    priors_csv: Path | None,
    merge_every: int,
) -> ReplaySource:
    """Every image file under ``images_dir`` in name order; a section every ``merge_every`` images."""
    images_dir = Path(images_dir)
    if not images_dir.is_dir():
        raise InputError(f"{images_dir}: not a folder of images")
    files = sorted(p for p in images_dir.rglob("*") if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
    if not files:
        raise InputError(f"{images_dir}: no image files ({', '.join(sorted(IMAGE_SUFFIXES))})")
    priors = read_priors_csv(priors_csv) if priors_csv is not None else {}
    K = None
    if camera is not None:
        import cv2

        first = None
        for p in files:
            first = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
            if first is not None:
                break
        if first is None:
            raise InputError(f"{images_dir}: no readable image to size the --camera intrinsics")
        K = parse_camera(camera, first.shape[1], first.shape[0])
    frames = []
    for i, p in enumerate(files):
        key = p.relative_to(images_dir).as_posix()
        prior = priors.get(key, priors.get(p.name)) if priors else None
        frames.append(Frame(key, str(p), 0, i // merge_every, K, prior))
    return ReplaySource(frames, images_dir, expect_priors=priors_csv is not None)


def session_object_box(session: Session, problems: list[dict[str, Any]] | None = None) -> tuple[Any, Any] | None:
    """The object's box of a session: ``orbit.json`` when it knows the size, else ``mission`` in config.json.

    None when neither knows the object's size (the pipeline then has no ROI); an unreadable file
    is reported in ``problems`` and ignored.
    """
    from n3dr.planning.orbit import plan_orbit, read_orbit_plan

    orbit = session.path / "orbit.json"
    if orbit.exists():
        try:
            box = read_orbit_plan(orbit).object_box_m()
            if box is not None:
                return box
        except InputError as e:
            if problems is not None:
                problems.append({"file": "orbit.json", "what": "orbit", "reason": e.one_line()})
    mission = _session_mission(session, problems)
    if mission is None or mission.object_size_m is None:
        return None
    return plan_orbit(mission).object_box_m()


def _session_mission(session: Session, problems: list[dict[str, Any]] | None) -> Any:
    """The session's ``mission`` configuration (config.json), or None when absent or invalid."""
    from n3dr.config import MissionConfig

    if not (session.path / session.CONFIG).exists():
        return None
    try:
        return MissionConfig.model_validate(session.read_config().get("mission", {}))
    except Exception as e:  # SessionError, pydantic ValidationError: use the frames without it
        if problems is not None:
            problems.append({"file": session.CONFIG, "what": "config", "reason": f"mission unusable: {type(e).__name__}"})
        return None


def frames_from_session(session: Session) -> ReplaySource:
    """The session's frames in capture order (``t_capture``), keys relative to ``images/``.

    Each frame's camera pose prior is the recorded body pose times the camera mount of the
    session's ``mission.camera`` (level, forward-looking when config.json is absent); the
    object's box comes from :func:`session_object_box`.
    """
    from n3dr.geometry import body_to_camera_mount
    from n3dr.nearrt.roi import pose_prior_T_world_cam

    recs, problems = session.read_frames()
    if not recs and not problems:
        raise InputError(f"{session.path}: the session has no frames")
    recs = sorted(recs, key=lambda r: (r.t_capture, r.uav, r.index))
    skipped = [{"file": "frames.jsonl", "what": "record", "reason": p} for p in problems]
    mission = _session_mission(session, skipped)
    T_body_cam = body_to_camera_mount(mission.camera.mount_pitch_down_rad if mission is not None else 0.0)
    root = session.images_dir
    frames = []
    for r in recs:
        path = session.resolve(r.file)
        try:
            key = path.relative_to(root.resolve()).as_posix()
        except ValueError:
            key = r.file
        prior = tuple(r.pose.position_m) if r.pose is not None else None
        source = r.pose.source if r.pose is not None else None
        T_prior = None
        if r.pose is not None and r.pose.is_finite():
            T_prior = pose_prior_T_world_cam(np.asarray(r.pose.position_m), r.pose.yaw_rad, r.pose.quat_xyzw, T_body_cam)
        frames.append(Frame(key, str(path), r.uav, r.section, r.camera, prior, T_prior, source))  # type: ignore[arg-type]
    box = session_object_box(session, skipped)
    return ReplaySource(frames, root, skipped, object_box_m=box)


async def replay(
    source: ReplaySource,
    cfg: SfmConfig,
    out_dir: Path,
    *,
    rate_hz: float = 0.0,
    progress: bool = True,
) -> dict[str, Any]:
    """Run ``source`` through :class:`SfmPipeline`; write ``out_dir`` (model/, points.ply, stats.json)."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    journal = JsonlJournal(out_dir / "journal.jsonl")
    t0 = time.perf_counter()
    pipe = SfmPipeline(
        cfg, work_dir=out_dir / "work", image_root=source.image_root, merges_dir=out_dir / "merges",
        journal=journal, rel_root=out_dir, expect_priors=source.expect_priors, object_box_m=source.object_box_m,
    )
    for p in source.problems:
        pipe.skipped.append(p)
        journal.journal_event("sfm_skip", **p)
    cols = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(), TextColumn("{task.fields[info]}"))
    try:
        with Progress(*cols, disable=not progress, transient=False) as bar:
            task = bar.add_task("sfm", total=len(source.frames), info="")
            await pipe.start()
            next_t = time.monotonic()
            for fr in source.frames:
                if rate_hz > 0:
                    delay = next_t - time.monotonic()
                    if delay > 0:
                        await asyncio.sleep(delay)
                    next_t += 1.0 / rate_hz
                await pipe.submit(fr)
                last = pipe.merges[-1] if pipe.merges else None
                info = f"registered {len(pipe.registered)}" + (f"  merge {last.iteration}: {last.latency_s:.2f} s" if last else "")
                bar.update(task, advance=1, info=info)
            bar.update(task, description="sfm (final merge + global refinement)")
            final = await pipe.finish(out_dir)
            bar.update(task, info=f"registered {final.num_reg}/{len(source.frames)}")
        stats = stats_json(pipe, final, len(source.frames), time.perf_counter() - t0)
        write_stats(out_dir / "stats.json", stats)
        return stats
    finally:
        await pipe.close()
        journal.close()


def stats_json(pipeline: SfmPipeline, final: MergeReport, total: int, wall_s: float) -> dict[str, Any]:
    """The ``stats.json`` document of a replay."""
    lat = [m.latency_s for m in pipeline.merges]
    return _finite_deep(
        {
            "registered": final.num_reg,
            "total": total,
            "registered_ratio": final.num_reg / total if total else 0.0,
            "num_points": final.num_points,
            "points_in_object": final.points_in_object,
            "object_points": final.object_points,
            "roi_frames": pipeline.roi_frames,
            "pairs_prior_rejected": pipeline.pairs_prior_rejected,
            "mean_reproj_error_px": final.mean_reproj_error_px,
            "aligned": final.aligned,
            "prior_error_median_m": final.prior_error_median_m,
            "merge_latencies_s": lat,
            "merges": [asdict(m) for m in pipeline.merges],
            "skipped": pipeline.skipped,
            "timings_s": {**pipeline.timings, "wall_s": wall_s},
            "owner_calls_s": pipeline.owner_s,
            "owner_calls_max_s": pipeline.owner_max_s,
            "frame_latency_p50_s": statistics.median(pipeline.frame_s) if pipeline.frame_s else None,
            "frame_latency_max_s": max(pipeline.frame_s) if pipeline.frame_s else None,
            "errors": pipeline.errors,
            "global_refinements": pipeline.refinements,
            "resolves": pipeline.resolves,
            "worker_restarts": pipeline.workers.restarts,
            "owner_restarts": pipeline.owner.restarts,
        }
    )


def _finite_deep(o: Any) -> Any:
    if isinstance(o, float):
        return o if math.isfinite(o) else None
    if isinstance(o, dict):
        return {k: _finite_deep(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_finite_deep(v) for v in o]
    return o


def write_stats(path: Path, stats: dict[str, Any]) -> None:
    atomic_write_json(path, stats)
    json.loads(Path(path).read_text())  # fail loudly here rather than in a reader
