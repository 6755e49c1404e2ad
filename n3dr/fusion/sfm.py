"""The session's SfM model for fusion: the near-RT model when it is good, else a non-RT run.

The non-RT run is the near-RT pipeline's own code (:func:`n3dr.nearrt.replay.replay` of the
session in capture order: OpenCV SIFT, matching against the position-nearest, wide-baseline and
most recent images, two-view verification, incremental registration with the UAV positions as
priors, and the final retry of every unregistered image plus global bundle adjustment); when it
still registers too few images, COLMAP's from-scratch incremental mapping on the same database
(full BA, :func:`n3dr.nearrt.colmap.solve_from_scratch`) is tried and the larger model kept.
No second copy of SfM code lives here.
"""

from __future__ import annotations

import asyncio
import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from n3dr.fusion.config import FusionConfig
from n3dr.nearrt.config import SfmConfig
from n3dr.session import Session


@dataclass
class SessionModel:
    """Registered cameras and points of one COLMAP model (its own frame, OpenCV cameras)."""

    model_dir: Path | None
    """Where the model is stored (None: an in-memory reconstruction)."""
    source: str
    """``given`` (handed in), ``nearrt`` (reused from ``SESSION/sfm/``), ``offline`` (the replay) or ``offline+scratch``."""
    poses: dict[str, np.ndarray]
    """Image key (path relative to ``SESSION/images``) → ``T_model_cam`` (4, 4)."""
    points_m: np.ndarray
    colours: np.ndarray
    """(P, 3) uint8."""
    mean_reproj_error_px: float
    elapsed_s: float = 0.0
    notes: list[str] = field(default_factory=list)

    @property
    def n_registered(self) -> int:
        return len(self.poses)


def image_key(session: Session, file: str) -> str:
    """The SfM key of a frames.jsonl ``file``: its path relative to ``SESSION/images``."""
    p = session.resolve(file)
    try:
        return p.relative_to(session.images_dir.resolve()).as_posix()
    except ValueError:
        return file


def _norm_name(name: str) -> str:
    """Model image names relative to ``SESSION/images`` (the daemon's model names them relative to SESSION)."""
    return name[len("images/"):] if name.startswith("images/") else name


def read_model(model_dir: Path, source: str) -> SessionModel:
    """Poses (by image name) and points of the COLMAP model in ``model_dir``."""
    import pycolmap

    return model_from_reconstruction(pycolmap.Reconstruction(str(model_dir)), Path(model_dir), source)


def model_from_reconstruction(rec: Any, model_dir: Path | None, source: str) -> SessionModel:
    """Poses (by image name, ``images/`` prefix dropped) and points of a ``pycolmap.Reconstruction``."""
    from n3dr.nearrt.colmap import T_world_cam_of

    poses = {_norm_name(rec.image(i).name): T_world_cam_of(rec.image(i)) for i in rec.reg_image_ids()}
    pts = rec.points3D
    P = np.array([p.xyz for p in pts.values()], float).reshape(-1, 3)
    C = np.array([p.color for p in pts.values()], np.uint8).reshape(-1, 3)
    mre = float(rec.compute_mean_reprojection_error()) if len(P) else float("nan")
    return SessionModel(model_dir, source, poses, P, C, mre)


def nearrt_candidates(session: Session) -> list[Path]:
    """Model folders of the near-RT SfM in ``SESSION/sfm/*/model`` (final and merges)."""
    if not session.sfm_dir.is_dir():
        return []
    return sorted(p.parent / "model" for p in session.sfm_dir.glob("*/cameras.json") if (p.parent / "model" / "images.bin").exists())


def _registered_count(cameras_json: Path, keys: set[str]) -> int:
    try:
        cams = json.loads(cameras_json.read_text())["cameras"]
    except (OSError, ValueError, KeyError):
        return 0
    return sum(1 for c in cams if _norm_name(str(c.get("name"))) in keys)


def session_model(session: Session, keys: list[str], sfm_cfg: SfmConfig, cfg: FusionConfig, out_dir: Path, *,
                  log: Callable[[str], None] = print, progress: bool = False) -> SessionModel | None:
    """The SfM model of the session's images ``keys`` (None when nothing could be registered).

    Order: a near-RT model under ``SESSION/sfm/`` that registered ``reuse_min_registered_ratio`` of
    the images (a daemon's merge — no ``stats.json`` of a finished replay beside it — gets a global
    BA first, :func:`n3dr.nearrt.refine.refine_snapshot`); the model of an earlier run in ``out_dir`` for the same images; a new non-RT run
    into ``out_dir`` (plus a from-scratch solve when it registered fewer than ``resolve_below_ratio``).
    """
    t0 = time.perf_counter()
    want = set(keys)
    n = max(len(want), 1)
    if cfg.reuse_nearrt:
        best = max(nearrt_candidates(session), key=lambda m: _registered_count(m.parent / "cameras.json", want), default=None)
        if best is not None:
            k = _registered_count(best.parent / "cameras.json", want)
            if k >= cfg.reuse_min_registered_ratio * n:
                log(f"sfm: reusing the near-RT model {best} ({k}/{len(want)} images registered)")
                model = best
                if not (best.parent / "stats.json").exists():  # a merge of the daemon, not a finished replay
                    from n3dr.nearrt.jobs import RefineJob
                    from n3dr.nearrt.refine import refine_snapshot

                    rr = refine_snapshot(RefineJob(str(best), str(Path(out_dir) / "nearrt_ba"), 100, sfm_cfg.final_ba_max_time_s))
                    log(f"sfm: global BA of the near-RT model in {rr.elapsed_s:.1f} s (reprojection "
                        f"{rr.mean_reproj_error_before_px:.3f} → {rr.mean_reproj_error_after_px:.3f} px)")
                    model = Path(rr.out_dir)
                m = read_model(model, "nearrt")
                m.elapsed_s = time.perf_counter() - t0
                return m
            log(f"sfm: near-RT model {best} registered {k}/{len(want)} images (< {cfg.reuse_min_registered_ratio:.0%}): "
                "running the non-RT SfM")
    out_dir = Path(out_dir)
    stats_path = out_dir / "stats.json"
    if stats_path.exists() and (out_dir / "fusion_sfm.json").exists():
        prev = json.loads((out_dir / "fusion_sfm.json").read_text())
        if sorted(prev.get("keys", [])) == sorted(want) and Path(prev["model_dir"]).exists():
            log(f"sfm: reusing this folder's earlier non-RT model ({prev['registered']}/{len(want)} registered)")
            m = read_model(Path(prev["model_dir"]), prev["source"])
            m.elapsed_s = time.perf_counter() - t0
            return m
    from n3dr.nearrt.replay import frames_from_session, replay

    src = frames_from_session(session)
    src.frames = [f for f in src.frames if f.key in want]
    log(f"sfm: non-RT SfM of {len(src.frames)} images (near-RT pipeline code, spatial matching on the UAV positions, final global BA)")
    stats = asyncio.run(replay(src, sfm_cfg, out_dir, progress=progress))
    model_dir, source = out_dir / "model", "offline"
    reg = int(stats["registered"])
    log(f"sfm: registered {reg}/{len(src.frames)} images, {stats['num_points']} points")
    db = out_dir / "work" / "database.db"
    if reg < cfg.resolve_below_ratio * n and db.exists():
        from n3dr.nearrt.colmap import solve_from_scratch

        log(f"sfm: {reg}/{len(want)} registered: from-scratch incremental mapping with full BA on the same matches")
        rec, dt = solve_from_scratch(db, session.images_dir, out_dir / "scratch", sfm_cfg, refine_intrinsics=False, use_priors=True)
        if rec is not None and rec.num_reg_images() > reg:
            model_dir, source = out_dir / "model_scratch", "offline+scratch"
            model_dir.mkdir(parents=True, exist_ok=True)
            rec.write(str(model_dir))
            log(f"sfm: from scratch registered {rec.num_reg_images()} images in {dt:.1f} s (kept)")
            reg = rec.num_reg_images()
    if reg == 0 or not (model_dir / "images.bin").exists():
        return None
    m = read_model(model_dir, source)
    from n3dr.session import atomic_write_json

    atomic_write_json(out_dir / "fusion_sfm.json", {"keys": sorted(want), "model_dir": str(model_dir), "source": source,
                                                    "registered": m.n_registered})
    m.elapsed_s = time.perf_counter() - t0
    return m


def model_to_world(model_dir: Path, sim: Any, out_dir: Path) -> Path:
    """Write the COLMAP model of ``model_dir`` transformed by ``sim`` (:class:`~n3dr.fusion.sim3.Sim3`) to ``out_dir``,
    plus its sparse cloud as ``out_dir.parent / 'sparse_world.ply'``; returns the cloud path."""
    import shutil

    import pycolmap

    rec = pycolmap.Reconstruction(str(model_dir))
    R = np.asarray(sim.R, float)
    rec.transform(pycolmap.Sim3d(float(sim.scale), pycolmap.Rotation3d(R), np.asarray(sim.t, float)))
    tmp = out_dir.with_name(out_dir.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    rec.write(str(tmp))
    shutil.rmtree(out_dir, ignore_errors=True)
    tmp.rename(out_dir)
    ply = out_dir.parent / "sparse_world.ply"
    rec.export_PLY(str(ply))
    return ply
