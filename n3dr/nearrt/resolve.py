"""Re-solving a broken live model from scratch, off the merge path.

A merge that finds the live model broken (too few images registered, or the cameras off their
position priors: :meth:`ResolveMixin._broken`) does not solve it there: it asks for a re-solve
(``MergeReport.resolve_requested``) and returns. The pipeline then

1. has the owner copy the database (:meth:`ResolveMixin.resolve_snapshot`, a consistent SQLite
   backup; tens of ms, after the merge's cloud is out),
2. runs :func:`resolve_database` (``pycolmap.incremental_mapping`` on the copy) in the refiner
   process, while the owner keeps registering into and serving the live model,
3. hands the result back (:meth:`ResolveMixin.resolve_done`). It replaces the live model only
   when it registered at least as many of the copy's images as the live model has — at least
   ``sfm.resolve_min_fraction_off_priors`` of them when the live model itself is off its priors
   at the last merge — and fits the position priors (median camera-to-prior distance within the
   broken-model threshold, after the best similarity); otherwise the live model is kept and the
   next merge's reason says why. Images registered in the live model after the copy are
   registered again into the adopted one, first thing in the next registration call.

Measured before this (session 20, 2 cores): a re-solve on the merge path took 1.9–2.9 s of
``merge_s`` and queued the next merge behind it (up to 6.1 s), the mission loop's worst p95.
"""

from __future__ import annotations

import contextlib
import math
import shutil
import sqlite3
import time
from pathlib import Path
from typing import Any

import pycolmap

from n3dr.nearrt.align import align_to_priors
from n3dr.nearrt.colmap import solve_from_scratch
from n3dr.nearrt.config import SfmConfig
from n3dr.nearrt.jobs import ResolveJob, ResolveResult


def copy_database(src: str | Path, dst: str | Path) -> None:
    """A consistent copy of the SQLite database ``src`` at ``dst`` (online backup: safe while it is open)."""
    Path(dst).unlink(missing_ok=True)
    with contextlib.closing(sqlite3.connect(Path(src).resolve().as_uri() + "?mode=ro", uri=True)) as a, contextlib.closing(
        sqlite3.connect(str(dst))
    ) as b:
        a.backup(b)


def resolve_database(job: ResolveJob) -> ResolveResult:
    """Refiner job: incremental mapping from scratch of the database copy; the largest model to ``out_dir/best``."""
    t0 = time.perf_counter()
    cfg = SfmConfig(**job.cfg_json)
    shutil.rmtree(job.out_dir, ignore_errors=True)
    rec, _ = solve_from_scratch(
        job.db_path, job.image_root, job.out_dir, cfg, refine_intrinsics=job.refine_intrinsics, use_priors=job.use_priors
    )
    if rec is None or rec.num_reg_images() == 0:
        return ResolveResult(None, 0, time.perf_counter() - t0)
    best = Path(job.out_dir) / "best"
    best.mkdir(parents=True, exist_ok=True)
    rec.write(str(best))
    return ResolveResult(str(best), int(rec.num_reg_images()), time.perf_counter() - t0)


class ResolveMixin:
    """The owner's side of a background re-solve (part of :class:`~n3dr.nearrt.live.LiveModel`).

    Uses the live model's ``rec``, ``db_path``, ``image_root``, ``cfg``, ``id_of``, ``prior_of``,
    ``source_of``, ``pending``, ``fresh``, ``given_up``, ``_known_intrinsics``, ``_generation``
    and ``_global_num_reg``; its own state is set up by :meth:`_init_resolve`.
    """

    rec: Any
    db_path: Path
    image_root: Path
    cfg: SfmConfig
    id_of: dict[str, int]
    prior_of: dict[str, Any]
    source_of: dict[str, str | None]
    pending: dict[int, int]
    fresh: set[int]
    given_up: set[int]
    _known_intrinsics: bool
    _generation: int
    _global_num_reg: int

    def _num_reg(self) -> int:
        raise NotImplementedError

    def _init_resolve(self) -> None:
        self._resolved_at = 0
        self._resolved_reg = 0
        """Images in the database when the last re-solve started / registered when it ended
        (a further re-solve waits for growth)."""
        self.resolve_rejected = ""
        """Why the last re-solve was not adopted ("" when it was, or none ran)."""
        self._live_prior_err: float | None = None
        """The live model's median camera-to-prior distance at the last merge (None: not aligned)."""
        self.resolve_running = False
        """A re-solve was asked for and its result is not back yet."""
        self._resolve_ids: set[int] = set()
        """Image ids in the database copy being solved."""
        self._resolve_note = ""
        """The outcome of a re-solve that ended since the last merge (for that merge's reason)."""
        self._resolve_adopted = False
        self._last_reg = 0
        self._grew_at = 0
        """Registered images at the last merge, and the images in the database when that number last grew."""

    def _broken(self, prior_err: float | None) -> str | None:
        """Why the live model counts as broken (so a from-scratch solve may help), or None.

        A re-solve for too few registered images is only tried again once the database has
        grown by half since the last one (images that a full solve could not register either
        are not a reason to loop); one for a model off its priors once the *registered* images
        have grown by half (a model that registered well and then deformed — observed on two
        rings, every camera 12–15 cm off its OptiTrack prior, after a backlog re-solve had
        been spent on the first merge).

        A **stalled** model is broken too: ``resolve_stall_images`` images were added since the
        registered count last grew and since the last re-solve started, and none of them
        registered (:meth:`_stalled`). Measured (the crashed-UAV fault test, one UAV left): the
        re-solve adopted UAV 1's 9 images; UAV 0's images, of the object's other side, could
        not extend that model, and 9 of 16 … 24 stayed above the ratio (0.34), so the model
        stayed at 9 registered for 75 s until 9 of 27 fell below it; a from-scratch solve then
        registered UAV 0's 18.
        """
        n_in = len(self.id_of)
        stalled = self._stalled(n_in)
        grown_db = self._resolved_at == 0 or n_in >= 1.5 * self._resolved_at
        grown_reg = self._resolved_at == 0 or self._num_reg() >= 1.5 * max(self._resolved_reg, 1)
        if grown_db and n_in >= 12 and self._num_reg() < self.cfg.break_min_registered_ratio * n_in:
            return f"only {self._num_reg()} of {n_in} images registered"
        if stalled:
            return (f"stalled: none of the {n_in - max(self._grew_at, self._resolved_at)} images added since the model last "
                    f"grew registered ({self._num_reg()} of {n_in})")
        limit = self._prior_error_limit()
        if (grown_db or grown_reg) and prior_err is not None and prior_err > limit:
            return f"median camera-to-prior distance {prior_err:.2f} m > {limit:.2f} m"
        return None

    def _prior_error_limit(self) -> float:
        """The broken-model threshold (median camera-to-prior distance, m) for the images' position sources."""
        return self.cfg.break_prior_error_for(set(self.source_of.values()))

    def _stalled(self, n_in: int) -> bool:
        """The stall rule of :meth:`_broken` (updates the growth marks; call once per merge)."""
        reg = self._num_reg()
        if reg > self._last_reg or reg == 0:
            self._grew_at = n_in
        self._last_reg = reg
        k = self.cfg.resolve_stall_images
        return k > 0 and reg > 0 and n_in - max(self._grew_at, self._resolved_at) >= k

    def _request_resolve(self, reason: str) -> tuple[str, bool]:
        """A merge found the model broken: (the merge's reason, whether a re-solve is to start now)."""
        if self.resolve_running:
            return f"{reason}; a re-solve is running", False
        self.resolve_running = True
        self._resolved_at = len(self.id_of)
        return f"{reason}; re-solve started", True

    def _take_resolve_outcome(self, reason: str) -> tuple[str, bool]:
        """The merge's reason with the outcome of a re-solve that ended since the last merge, and
        whether that re-solve replaced the live model."""
        note, adopted = self._resolve_note, self._resolve_adopted
        self._resolve_note, self._resolve_adopted = "", False
        return "; ".join(s for s in (reason, note) if s), adopted

    def resolve_snapshot(self, out_dir: str) -> ResolveJob:
        """Copy the database to ``out_dir`` and return the refiner's job that solves the copy."""
        out = Path(out_dir)
        shutil.rmtree(out, ignore_errors=True)
        out.mkdir(parents=True)
        copy_database(self.db_path, out / "database.db")
        self._resolve_ids = set(self.id_of.values())
        refine = (not self._known_intrinsics) or self.cfg.refine_known_intrinsics
        return ResolveJob(str(out / "database.db"), str(self.image_root), str(out / "models"),
                          self.cfg.model_dump(mode="json"), refine, bool(self.prior_of))

    def resolve_inline(self, reason: str, out_dir: str) -> None:
        """Re-solve here and now (the end of capture, where no merge waits): copy, solve, adopt if it fits."""
        self._request_resolve(reason)
        res = resolve_database(self.resolve_snapshot(out_dir))
        self.resolve_done(res.model_dir)
        self._resolve_note = f"{reason}; re-solved at the end: {self._resolve_note}"

    def resolve_done(self, model_dir: str | None, failure: str = "") -> tuple[str, ...]:
        """Adopt the re-solved model in ``model_dir`` if it registered at least as many of the
        copy's images as the live model and fits the priors; returns the names it registered that
        the live model had not (their frames are done)."""
        self.resolve_running = False
        rec = pycolmap.Reconstruction(model_dir) if model_dir else None
        live_reg = set(self.rec.reg_image_ids()) if self.rec is not None else set()
        need = max(3, len(live_reg & self._resolve_ids))
        limit = self._prior_error_limit()
        live_off = bool(self.prior_of) and self._live_prior_err is not None and self._live_prior_err > limit
        if live_off:  # its cameras are in the wrong places: a re-solve on its priors is better with fewer
            need = max(3, math.ceil(self.cfg.resolve_min_fraction_off_priors * need))
        if rec is None or rec.num_reg_images() < need:
            got = 0 if rec is None else rec.num_reg_images()
            self.resolve_rejected = failure or f"re-solve registered {got} < {need} images: kept the live model"
        else:
            self.resolve_rejected = self._off_priors(rec)
        self._resolved_reg = self._num_reg()
        if self.resolve_rejected:
            self._resolve_note = self.resolve_rejected
            return ()
        self.rec = rec
        self._generation += 1
        reg = set(rec.reg_image_ids())
        self.pending = {i: 0 for i in self.id_of.values() if i not in reg and i not in self.given_up}
        self.fresh |= live_reg - reg  # registered after the copy: back into the model first
        self._global_num_reg = rec.num_reg_images()
        self._resolved_reg = self._num_reg()
        self._resolve_note = f"re-solve adopted ({rec.num_reg_images()} registered)" + (
            f"; the live model ({len(live_reg)} registered) was {self._live_prior_err:.2f} m off its priors" if live_off else "")
        self._resolve_adopted = True
        return tuple(rec.image(i).name for i in sorted(reg - live_reg))

    def _off_priors(self, rec: Any) -> str:
        """Why a re-solved ``rec`` is off its position priors (Sim3-aligned in place), or ""."""
        if not self.prior_of:
            return ""
        _, err = align_to_priors(rec, self.prior_of, self.cfg.alignment_std_m())
        limit = self._prior_error_limit()
        if err is None or err <= limit:
            return ""
        return f"re-solved model {err:.2f} m off its priors > {limit:.2f} m: kept the live model"
