"""Re-solving a broken live model off the merge path (:mod:`n3dr.nearrt.resolve`): the merge
only asks for it, the refiner's job solves a copy of the database, and the owner adopts the
result only when it registers as much as the live model and fits the position priors."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from n3dr.nearrt import live, resolve
from n3dr.nearrt.colmap import T_world_cam_of
from n3dr.nearrt.config import SfmConfig
from n3dr.nearrt.jobs import ResolveJob


def _synthetic(frames: int = 10) -> pycolmap.Reconstruction:
    """A small exact reconstruction (1 camera, ``frames`` frames, 300 points; pycolmap's generator)."""
    o = pycolmap.SyntheticDatasetOptions()
    o.num_rigs = 1
    o.num_frames_per_rig = frames
    o.num_points3D = 300
    o.camera_model_id = pycolmap.CameraModelId.PINHOLE
    o.camera_params = [600.0, 600.0, 512.0, 384.0]
    pycolmap.set_random_seed(0)
    return pycolmap.synthesize_dataset(o)


def _centres(rec: pycolmap.Reconstruction) -> dict[str, np.ndarray]:
    return {rec.image(i).name: T_world_cam_of(rec.image(i))[:3, 3] for i in rec.reg_image_ids()}


def _live_model(tmp_path: Path, truth: pycolmap.Reconstruction, n_images: int) -> live.LiveModel:
    """A live model holding ``truth`` with ``n_images`` in its database (ids 1…n, the first ones
    those of ``truth``), OptiTrack priors at the true centres."""
    lm = live.LiveModel(tmp_path / "work", tmp_path, SfmConfig())
    lm.rec = pycolmap.Reconstruction(truth)
    names = {i: truth.image(i).name for i in truth.reg_image_ids()}
    lm.id_of = {names.get(i, f"late{i}.png"): i for i in range(1, n_images + 1)}
    lm.source_of = dict.fromkeys(lm.id_of, "optitrack")
    lm.prior_of = _centres(truth)
    lm._global_num_reg = truth.num_reg_images()  # adjusted already (no inline global BA on this database)
    return lm


def test_a_broken_model_asks_for_a_resolve_and_the_merge_does_not_wait_for_it(tmp_path: Path, monkeypatch) -> None:
    def slow_solve(*a, **k):  # what the merge used to run inline: 1.9-2.9 s measured in missions
        raise AssertionError("a merge ran the from-scratch solve")

    monkeypatch.setattr(resolve, "solve_from_scratch", slow_solve)
    lm = _live_model(tmp_path, _synthetic(), 30)  # 10 of 30 registered: 0.33 < break_min_registered_ratio
    rep = lm.merge(0, str(tmp_path / "m0"))
    assert rep.resolve_requested and not rep.resolved_from_scratch
    assert rep.reason == "only 10 of 30 images registered; re-solve started"
    assert rep.num_reg == 10 and (tmp_path / "m0" / "model" / "images.bin").exists()  # the live model is served
    assert lm.resolve_running
    for k in range(1, 4):  # more images while it runs: broken again, but one re-solve at a time
        lm.id_of.update({f"more{k}_{j}.png": 100 * k + j for j in range(20)})
        rep = lm.merge(k, str(tmp_path / f"m{k}"))
        assert not rep.resolve_requested and rep.reason.endswith("; a re-solve is running"), rep.reason
    lm.close()


def test_the_resolve_job_solves_a_consistent_copy_of_the_database(tmp_path: Path, monkeypatch) -> None:
    truth = _synthetic()
    lm = _live_model(tmp_path, truth, 10)
    cam = lm.db.write_camera(truth.camera(1))
    for k in range(3):
        lm.db.write_image(pycolmap.Image(name=f"db{k}.png", camera_id=cam))
    job = lm.resolve_snapshot(str(tmp_path / "resolve"))
    lm.db.write_image(pycolmap.Image(name="after_the_copy.png", camera_id=cam))  # the owner goes on writing
    copy = pycolmap.Database.open(job.db_path)
    assert sorted(im.name for im in copy.read_all_images()) == ["db0.png", "db1.png", "db2.png"]
    copy.close()
    seen = {}

    def solve(db_path, image_root, out_dir, cfg, **kw):
        seen.update(db=db_path, cfg=cfg, **kw)
        return pycolmap.Reconstruction(truth), 0.0

    monkeypatch.setattr(resolve, "solve_from_scratch", solve)
    res = resolve.resolve_database(job)
    assert seen["db"] == job.db_path and seen["use_priors"] is True and seen["cfg"] == lm.cfg
    assert res.num_reg == 10 and pycolmap.Reconstruction(res.model_dir).num_reg_images() == 10
    monkeypatch.setattr(resolve, "solve_from_scratch", lambda *a, **k: (None, 0.0))
    assert resolve.resolve_database(job).model_dir is None
    lm.close()


@pytest.mark.parametrize("case", ["fits", "off_priors", "fewer_images", "fewer_images_live_off_priors"])
def test_a_resolved_model_is_adopted_only_when_it_fits_the_priors(tmp_path: Path, case: str) -> None:
    """The check of :meth:`ResolveMixin.resolve_done`. The live model has 8 of the 10 images of
    the database copy registered (plus one registered after the copy); the re-solve registered
    all 10. Off priors: alternate cameras ±0.3 units off (a median ~0.3 after the best
    similarity, mm-accurate OptiTrack priors: limit 0.05)."""
    truth = _synthetic()
    lm = _live_model(tmp_path, truth, 12)
    for i in (9, 10):
        lm.rec.deregister_frame(lm.rec.image(i).frame_id)
    lm.pending = {9: 0, 10: 0, 11: 0, 12: 0}
    lm._resolve_ids = set(range(1, 11))
    lm.resolve_running, lm._resolved_at = True, 12  # as a merge asking for it at 12 images set them
    resolved = pycolmap.Reconstruction(truth)
    if case == "off_priors":
        up = np.array([0.0, 0.0, 0.3])
        lm.prior_of = {n: c + (up if k % 2 else -up) for k, (n, c) in enumerate(lm.prior_of.items())}
    if case.startswith("fewer_images"):
        for i in (1, 2, 3):
            resolved.deregister_frame(resolved.image(i).frame_id)
    if case == "fewer_images_live_off_priors":
        # the last merge found the live model's cameras a median 0.26 m off their OptiTrack priors
        # (session 26's broken static models): a re-solve on the priors with 7 of its 8 is better
        lm._live_prior_err = 0.26
    model = tmp_path / "resolved"
    model.mkdir()
    resolved.write(str(model))
    old = lm.rec
    generation = lm._generation
    names = lm.resolve_done(str(model))
    assert not lm.resolve_running
    rep = lm.merge(0, str(tmp_path / "m0"))
    if case == "fewer_images_live_off_priors":
        assert lm.rec is not old and lm.rec.num_reg_images() == 7 and lm.resolve_rejected == ""
        assert rep.resolved_from_scratch and rep.reason == (
            "re-solve adopted (7 registered); the live model (8 registered) was 0.26 m off its priors")
        # the three it lost go back to registration, with the rest still pending
        assert lm.pending == {1: 0, 2: 0, 3: 0, 11: 0, 12: 0}
    elif case == "fits":
        assert lm.rec is not old and lm.rec.num_reg_images() == 10 and lm._generation == generation + 1
        assert sorted(names) == sorted(truth.image(i).name for i in (9, 10))
        assert lm.pending == {11: 0, 12: 0} and lm.resolve_rejected == ""
        assert rep.resolved_from_scratch and rep.reason == "re-solve adopted (10 registered)"
        # aligned to the priors on adoption: the cameras sit on them
        err = [np.linalg.norm(c - lm.prior_of[n]) for n, c in _centres(lm.rec).items()]
        assert max(err) < 1e-6
    else:
        assert lm.rec is old and lm._generation == generation and names == ()
        assert lm.pending == {9: 0, 10: 0, 11: 0, 12: 0}
        assert not rep.resolved_from_scratch and rep.reason == lm.resolve_rejected
        if case == "off_priors":
            assert lm.resolve_rejected.startswith("re-solved model 0.") and lm.resolve_rejected.endswith(
                "> 0.05 m: kept the live model")
        else:
            assert lm.resolve_rejected == "re-solve registered 7 < 8 images: kept the live model"
    assert lm.merge(1, str(tmp_path / "m1")).reason == ""  # the outcome is reported once
    lm.close()


def test_a_failed_resolve_keeps_the_live_model(tmp_path: Path) -> None:
    lm = _live_model(tmp_path, _synthetic(), 10)
    lm.resolve_running = True
    old = lm.rec
    t0 = time.perf_counter()
    assert lm.resolve_done(None, "re-solve failed: WorkerCrashed: boom") == ()
    assert time.perf_counter() - t0 < 1.0
    assert lm.rec is old and not lm.resolve_running
    assert lm.merge(0, str(tmp_path / "m0")).reason == "re-solve failed: WorkerCrashed: boom"
    lm.close()


def test_at_the_end_of_capture_a_broken_model_is_resolved_in_the_owner(tmp_path: Path, monkeypatch) -> None:
    truth = _synthetic()
    lm = _live_model(tmp_path, truth, 30)
    full = pycolmap.Reconstruction(truth)
    monkeypatch.setattr(resolve, "solve_from_scratch", lambda *a, **k: (full, 0.0))
    lm.resolve_inline("only 10 of 30 images registered", str(tmp_path / "resolve"))
    assert lm.rec is not None and lm._generation == 1 and not lm.resolve_running and lm._resolved_at == 30
    assert (tmp_path / "resolve" / "database.db").exists()
    rep = lm.merge(-1, str(tmp_path / "final"))
    assert rep.resolved_from_scratch and not rep.resolve_requested  # the final merge asks nobody
    assert rep.reason == "only 10 of 30 images registered; re-solved at the end: re-solve adopted (10 registered)"
    lm.close()


def test_resolve_job_type_is_picklable() -> None:
    import pickle

    job = ResolveJob("db", "root", "out", SfmConfig().model_dump(mode="json"), False, True)
    assert pickle.loads(pickle.dumps(job)) == job


class _Counts(resolve.ResolveMixin):
    """Only the counts :meth:`ResolveMixin._broken` reads: images in the database, registered."""

    def __init__(self, **cfg) -> None:
        self.cfg = SfmConfig(**cfg)
        self.id_of: dict[str, int] = {}
        self.source_of: dict[str, str | None] = {}
        self.reg = 0
        self._init_resolve()

    def _num_reg(self) -> int:
        return self.reg

    def merge_at(self, n_in: int, reg: int) -> str | None:
        """A merge with ``n_in`` images in the database and ``reg`` registered: the re-solve it asks for."""
        self.id_of = {f"{i}.png": i for i in range(1, n_in + 1)}
        self.source_of = dict.fromkeys(self.id_of, "optitrack")
        self.reg = reg
        why = self._broken(None)
        if why is not None:
            why, started = self._request_resolve(why)
            assert started
            self.resolve_running = False  # the re-solve ends before the next merge (kept or adopted: the counts say)
        return why


def test_a_model_that_stops_registering_is_resolved_after_a_few_images_not_after_half_again() -> None:
    """The crashed-UAV fault test's counts: a re-solve at 15 images adopted UAV 1's 9; every later image
    (UAV 0's, of the object's other side) failed. The ratio rule (9 < 0.34 · n) fired only at 27
    images, 75 s later; the stall rule fires at the 4th failing image, and again only after 4 more."""
    m = _Counts()
    assert m.cfg.resolve_stall_images == 4
    assert m.merge_at(15, 5) == "only 5 of 15 images registered; re-solve started"
    assert [m.merge_at(n, 9) for n in (16, 17, 18, 19)] == [None] * 4  # 9 registered by the re-solve at 16
    assert m.merge_at(20, 9) == ("stalled: none of the 4 images added since the model last grew registered "
                                 "(9 of 20); re-solve started")
    assert [m.merge_at(n, 9) for n in (21, 22, 23)] == [None] * 3  # that re-solve kept the live model
    assert m.merge_at(24, 9) is not None and m.merge_at(25, 10) is None  # 4 more; then it grows again
    old = _Counts(resolve_stall_images=0)  # the rule before: the ratio alone
    assert old.merge_at(15, 5) is not None
    assert [n for n in range(16, 30) if old.merge_at(n, 9) is not None] == [27]


def test_a_growing_model_is_not_stalled_however_many_images_fail() -> None:
    """Two UAVs starting apart: only one UAV's images register early on (half fail), the model
    grows with every merge: not stalled. Nothing registered yet: the no-model rule's business."""
    m = _Counts()
    assert [m.merge_at(4 + 2 * k, 3 + k) for k in range(20)] == [None] * 20
    assert [m.merge_at(n, 0) for n in range(1, 12)] == [None] * 11
