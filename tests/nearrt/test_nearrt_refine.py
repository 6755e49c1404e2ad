"""Global BA off the owner: the refiner's snapshot BA and the owner adopting its result;
the OpenCV SIFT backend's COLMAP conventions."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import pycolmap

from n3dr.nearrt import features, live, refine
from n3dr.nearrt.colmap import T_world_cam_of, quiet_colmap_info
from n3dr.nearrt.config import SfmConfig
from n3dr.nearrt.jobs import RefineJob


def _synthetic() -> pycolmap.Reconstruction:
    """A small exact reconstruction (1 camera, 10 frames, 300 points; pycolmap's generator)."""
    o = pycolmap.SyntheticDatasetOptions()
    o.num_rigs = 1
    o.num_frames_per_rig = 10
    o.num_points3D = 300
    o.camera_model_id = pycolmap.CameraModelId.PINHOLE
    o.camera_params = [600.0, 600.0, 512.0, 384.0]
    pycolmap.set_random_seed(0)
    return pycolmap.synthesize_dataset(o)


def _perturbed(rec: pycolmap.Reconstruction, sigma: float, seed: int) -> pycolmap.Reconstruction:
    out = pycolmap.Reconstruction(rec)
    rng = np.random.default_rng(seed)
    for pid in out.point3D_ids():
        out.point3D(pid).xyz = out.point3D(pid).xyz + rng.normal(0.0, sigma, 3)
    out.update_point_3d_errors()
    return out


def _centres(rec: pycolmap.Reconstruction) -> np.ndarray:
    return np.array([T_world_cam_of(rec.image(i))[:3, 3] for i in sorted(rec.reg_image_ids())])


def test_refine_snapshot_lowers_error_and_keeps_the_frame(tmp_path: Path) -> None:
    truth = _synthetic()
    noisy = _perturbed(truth, 0.05, seed=1)
    (tmp_path / "snap").mkdir()
    noisy.write(str(tmp_path / "snap"))
    res = refine.refine_snapshot(RefineJob(str(tmp_path / "snap"), str(tmp_path / "ref"), 100, 30.0))
    assert res.num_reg == 10
    # noise-free observations: BA takes the error from pixels to (almost) nothing
    assert res.mean_reproj_error_before_px > 1.0
    assert res.mean_reproj_error_after_px < 0.05 * res.mean_reproj_error_before_px
    ref = pycolmap.Reconstruction(str(tmp_path / "ref"))
    assert set(ref.point3D_ids()) == set(noisy.point3D_ids())  # ids kept: the owner copies by id
    # the free gauge of plain BA is undone: the cameras stay where the snapshot had them
    # (the camera centres of the synthetic scene are several units apart; 1e-3 is far below)
    assert np.abs(_centres(ref) - _centres(noisy)).max() < 1e-3 * np.ptp(_centres(noisy))


def test_the_refiners_ba_keeps_colmaps_info_lines_off_stderr(tmp_path: Path, capfd) -> None:
    # pycolmap 4.2's bundle_adjustment prints "=== Global bundle adjustment ===" and its timer as
    # glog INFO lines whatever minloglevel says: they landed in `n3dr reconstruct`'s log
    noisy = _perturbed(_synthetic(), 0.05, seed=3)
    (tmp_path / "snap").mkdir()
    noisy.write(str(tmp_path / "snap"))
    capfd.readouterr()
    refine.refine_snapshot(RefineJob(str(tmp_path / "snap"), str(tmp_path / "ref"), 20, 30.0))
    err = capfd.readouterr().err
    assert "bundle adjustment" not in err.lower() and "Elapsed time" not in err


def test_quiet_colmap_info_drops_only_info_lines_and_keeps_order(capfd) -> None:
    capfd.readouterr()
    with quiet_colmap_info():
        os.write(2, b"I20261217 13:31:39.567464 140162218863488 bundle_adjustment.cc:46] === Global bundle adjustment ===\n")
        os.write(2, b"W20261217 13:31:39.600000 140162218863488 bundle_adjustment.cc:99] a warning stays\n")
        os.write(2, b"plain text from C stays\n")
        os.write(2, b"I20261217 13:31:39.985184 140162218863488 timer.cc:90] Elapsed time: 0.007 [minutes]\n")
    assert capfd.readouterr().err == "W20261217 13:31:39.600000 140162218863488 bundle_adjustment.cc:99] a warning stays\nplain text from C stays\n"
    try:  # a block that raises loses none of what it wrote, and stderr is back afterwards
        with quiet_colmap_info():
            os.write(2, b"E20261217 13:31:40.000000 1 x.cc:1] an error\n")
            raise RuntimeError("boom")
    except RuntimeError:
        pass
    os.write(2, b"after\n")
    assert capfd.readouterr().err == "E20261217 13:31:40.000000 1 x.cc:1] an error\nafter\n"


def test_adopt_copies_refined_poses_and_points_through_later_alignments(tmp_path: Path) -> None:
    truth = _synthetic()
    lm = live.LiveModel(tmp_path / "work", tmp_path, SfmConfig())
    lm.rec = _perturbed(truth, 0.05, seed=2)
    assert lm.snapshot(str(tmp_path / "snap")) == 10
    refine.refine_snapshot(RefineJob(str(tmp_path / "snap"), str(tmp_path / "ref"), 100, 30.0))
    refined = pycolmap.Reconstruction(str(tmp_path / "ref"))
    # a merge aligned the live model (a Sim3) between the snapshot and the adoption
    sim = pycolmap.Sim3d(2.0, pycolmap.Rotation3d(np.array([0.0, 0.0, 0.3, 0.9539392])), np.array([1.0, -2.0, 0.5]))
    lm.rec.transform(sim)
    lm._sims_since_snapshot.append(sim)
    err_before = lm.rec.compute_mean_reprojection_error()
    info = lm.adopt(str(tmp_path / "ref"))
    assert info["adopted"] and info["frames"] == 10 and info["points"] == refined.num_points3D()
    refined.transform(sim)
    np.testing.assert_allclose(_centres(lm.rec), _centres(refined), atol=1e-9)
    assert lm.rec.compute_mean_reprojection_error() < 0.05 * err_before
    # a snapshot of a model that was replaced since (bootstrap / re-solve) is dropped
    lm.snapshot(str(tmp_path / "snap2"))
    lm._generation += 1
    assert lm.adopt(str(tmp_path / "ref"))["adopted"] is False
    lm.close()


def test_opencv_sift_uses_colmap_conventions() -> None:
    rng = np.random.default_rng(0)
    img = cv2.GaussianBlur(rng.integers(0, 256, (244, 324)).astype(np.uint8), (0, 0), 1.5)
    kp, desc = features.opencv_sift(img, 640, 500, 0.02)
    assert kp.shape == (500, 4) and desc.shape == (500, 128) and desc.dtype == np.uint8
    # RootSIFT quantised like COLMAP's: unit L2 norm before the x512 scaling (<= by clipping)
    norms = np.linalg.norm(desc.astype(float), axis=1)
    assert np.all(norms > 440) and np.all(norms < 520)
    # COLMAP's pixel convention: OpenCV's keypoint + 0.5
    ref = cv2.SIFT_create(nfeatures=500, contrastThreshold=0.02).detect(img, None)[:500]
    np.testing.assert_allclose(kp[:, :2], np.array([k.pt for k in ref]) + 0.5, atol=1e-4)
    # a downscaled run (max size 162) gives coordinates in the full-resolution frame
    kp_small, _ = features.opencv_sift(img, 162, 500, 0.02)
    assert kp_small[:, 0].max() > 200 and kp_small[:, 0].max() <= 324 and kp_small[:, 1].max() <= 244


def test_a_model_off_its_optitrack_priors_is_resolved_again_once_it_has_grown(tmp_path: Path) -> None:
    """The broken-model rule after a backlog re-solve: a model that later deforms (cameras
    12–15 cm off mm-accurate priors, seen on two rings) is re-solved once its registered images
    grew by half; not before (no loop), and not for Loco priors, whose bias is ~0.1 m."""
    lm = live.LiveModel(tmp_path / "work", tmp_path, SfmConfig())
    lm.rec = _synthetic()  # 10 registered images
    lm.id_of = {f"im{i}": i for i in range(30)}
    lm.source_of = {n: "optitrack" for n in lm.id_of}
    assert lm._broken(0.001) == "only 10 of 30 images registered"  # 0.33 < break_min_registered_ratio
    lm._resolved_at, lm._resolved_reg = 30, 6  # a re-solve at 30 images gave 6 registered
    assert lm._broken(0.001) is None  # the database has not grown: no registration re-solve loop
    assert lm._broken(0.13) == "median camera-to-prior distance 0.13 m > 0.05 m"  # 10 >= 1.5 x 6
    lm._resolved_reg = 8
    assert lm._broken(0.13) is None  # 10 < 1.5 x 8: not again yet
    lm._resolved_reg = 6
    lm.source_of = {n: "loco" for n in lm.id_of}
    assert lm._broken(0.13) is None and lm._broken(0.6) == "median camera-to-prior distance 0.60 m > 0.50 m"
