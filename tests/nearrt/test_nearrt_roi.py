"""The object's ROI: projection of a known box, feature selection, object tracks, background mask."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from n3dr.errors import InputError
from n3dr.geometry import body_to_camera_mount, pose_from_position_yaw
from n3dr.nearrt.config import PreprocessConfig, SfmConfig
from n3dr.nearrt.jobs import ExtractJob, FeatureSettings
from n3dr.nearrt.roi import (
    as_rigid_transform,
    object_track_mask,
    points_in_box,
    pose_prior_T_world_cam,
    project_box_roi,
    roi_fraction,
    select_features,
)

K = np.array([[100.0, 0.0, 160.0], [0.0, 100.0, 120.0], [0.0, 0.0, 1.0]])


def test_roi_of_a_known_pose_and_box_is_the_projected_corners() -> None:
    # camera at the origin looking along +z; box 2 m ahead: the near face (z = 1.5) bounds it
    # u = 160 ± 100 * 0.2 / 1.5 = [146.67, 173.33], v = 120 ± 100 * 0.1 / 1.5 = [113.33, 126.67]
    roi = project_box_roi(np.eye(4), K, 320, 240, np.array([0.0, 0.0, 2.0]), np.array([0.2, 0.1, 0.5]))
    assert roi == (146, 113, 175, 128)  # floor of the minimum, ceil of the maximum + 1 (exclusive)
    assert project_box_roi(np.eye(4), K, 320, 240, (0, 0, 2.0), (0.2, 0.1, 0.5), margin_px=2.0) == (144, 111, 177, 130)
    # margin_m grows the box: u = 160 ± 100 * 0.3 / 1.4 = [138.57, 181.43]
    assert project_box_roi(np.eye(4), K, 320, 240, (0, 0, 2.0), (0.2, 0.1, 0.5), margin_m=0.1)[::2] == (138, 183)
    # wholly behind the camera: empty; straddling the image plane: the whole image; clipped to the image
    assert project_box_roi(np.eye(4), K, 320, 240, (0, 0, -2.0), (0.2, 0.1, 0.5)) == (0, 0, 0, 0)
    assert project_box_roi(np.eye(4), K, 320, 240, (0, 0, 0.0), (0.2, 0.1, 0.5)) == (0, 0, 320, 240)
    assert project_box_roi(np.eye(4), K, 320, 240, (0, 0, 0.6), (1.0, 1.0, 0.1)) == (0, 0, 320, 240)
    assert roi_fraction((0, 0, 160, 120), 320, 240) == pytest.approx(0.25)


def test_pose_prior_of_a_uav_looking_at_the_object_centres_the_roi() -> None:
    # a UAV 1 m along +x from the box, yaw pi (facing -x), level camera mount
    T = pose_prior_T_world_cam(np.array([1.0, 0.0, 1.0]), math.pi, None, body_to_camera_mount(0.0))
    assert np.allclose(T, pose_from_position_yaw(np.array([1.0, 0.0, 1.0]), math.pi) @ body_to_camera_mount(0.0))
    x0, y0, x1, y1 = project_box_roi(T, K, 320, 240, np.array([0.0, 0.0, 1.0]), np.array([0.1, 0.1, 0.1]))
    assert abs(0.5 * (x0 + x1 - 1) - 160) <= 1.0 and abs(0.5 * (y0 + y1 - 1) - 120) <= 1.0
    # width: the near face at 0.9 m: 2 * 100 * 0.1 / 0.9 = 22.2 px
    assert 22 <= x1 - x0 <= 25
    # the same attitude as a quaternion (yaw pi about z) gives the same prior
    Tq = pose_prior_T_world_cam(np.array([1.0, 0.0, 1.0]), 0.0, np.array([0.0, 0.0, 1.0, 0.0]), body_to_camera_mount(0.0))
    assert np.allclose(Tq, T, atol=1e-9)


def test_feature_budget_goes_to_the_roi_first_with_a_reserve_outside() -> None:
    score = np.arange(20, dtype=float)
    inside = np.arange(20) % 2 == 0  # 10 inside (scores 0, 2, ..., 18), 10 outside
    keep = select_features(score, inside, 10, 0.3)
    assert len(keep) == 10 and inside[keep].sum() == 7  # 3 reserved outside
    assert set(keep[inside[keep]]) == {6, 8, 10, 12, 14, 16, 18}  # the best 7 inside
    assert set(keep[~inside[keep]]) == {15, 17, 19}
    # few inside: the outside takes the unused share; few outside: the ROI does
    few_in = np.arange(20) < 4
    assert few_in[select_features(score, few_in, 10, 0.3)].sum() == 4
    few_out = np.arange(20) >= 2
    assert (~few_out[select_features(score, few_out, 10, 0.3)]).sum() == 2
    assert len(select_features(score, inside, 100, 0.3)) == 20
    assert list(select_features(score, inside, 10, 0.3)) == sorted(select_features(score, inside, 10, 0.3))


def test_object_tracks_need_most_observations_inside() -> None:
    lengths = np.array([3, 2, 4, 2])
    obs = np.array([1, 1, 0, 0, 1, 1, 1, 1, 0, 1, 1], bool)
    # point 0: 2 of 3 inside; point 1: 1 of 2 (< 2); point 2: 3 of 4; point 3: 2 of 2
    assert list(object_track_mask(lengths, obs, min_inside=2, min_inside_fraction=0.5)) == [True, False, True, True]
    assert list(object_track_mask(lengths, obs, min_inside=2, min_inside_fraction=0.8)) == [False, False, False, True]
    assert object_track_mask(np.zeros(0, int), np.zeros(0, bool)).shape == (0,)
    assert list(points_in_box(np.array([[0.1, 0, 0], [0.3, 0, 0]]), (0, 0, 0), (0.2, 0.2, 0.2))) == [True, False]


def test_rigid_prior_check_rejects_bad_matrices() -> None:
    T = pose_from_position_yaw(np.array([1.0, 2.0, 3.0]), 0.3)
    assert np.allclose(as_rigid_transform(T.tolist()), T)
    bad = T.copy()
    bad[0, 0] = np.nan
    assert as_rigid_transform(bad) is None
    assert as_rigid_transform(np.eye(3)) is None
    assert as_rigid_transform(2.0 * np.eye(4)) is None  # not a rotation
    assert as_rigid_transform(np.diag([1.0, 1.0, -1.0, 1.0])) is None  # a reflection
    assert as_rigid_transform("x") is None


def test_pipeline_refuses_a_malformed_object_box(tmp_path: Path) -> None:
    from n3dr.nearrt.pipeline import SfmPipeline

    kw = {"work_dir": tmp_path / "w", "image_root": tmp_path, "merges_dir": tmp_path / "m"}
    with pytest.raises(InputError, match="half extent"):
        SfmPipeline(SfmConfig(workers=1), object_box_m=((0, 0, 0), (0.0, 1, 1)), **kw)
    with pytest.raises(InputError, match="object_box_m"):
        SfmPipeline(SfmConfig(workers=1), object_box_m=((0, 0), (1, 1, 1)), **kw)


def test_background_removal_uses_the_roi() -> None:
    from n3dr.nearrt.preprocess import foreground_mask, remove_background

    img = np.full((120, 160), 100, np.uint8)
    img[40:80, 60:100] = 200  # the object, inside the ROI
    img[5:25, 5:25] = 30  # something else, outside the ROI
    roi = (40, 20, 120, 100)
    fg = foreground_mask(img, 12.0, roi)
    assert fg[45:75, 65:95].all() and not fg[:, :40].any() and not fg[:20].any()
    assert 40 * 40 <= fg.sum() <= 46 * 46  # the square, grown by the sigma-2 blur (< 3 px a side)
    # without a ROI the border median decides: both squares are foreground
    fg_all = foreground_mask(img, 12.0)
    assert fg_all[10:20, 10:20].all() and fg_all[45:75, 65:95].all()
    assert (remove_background(img, 12.0, roi)[~fg] == 0).all()


def test_extraction_spends_the_budget_in_the_roi(tmp_path: Path) -> None:
    from n3dr.nearrt.features import extract_features, load_features, load_in_roi

    rng = np.random.default_rng(0)
    img = cv2.GaussianBlur((rng.random((244, 324)) * 255).astype(np.uint8), (0, 0), 1.2)
    p = tmp_path / "a.png"
    cv2.imwrite(str(p), img)
    cfg = SfmConfig()
    s = FeatureSettings(
        preprocess=PreprocessConfig().model_dump(mode="json"), max_image_size_px=640, max_num_features=300,
        first_octave=-1, peak_threshold=0.004, min_features=40, blank_std_max=2.0, black_mean_max=6.0,
        roi_outside_fraction=0.3,
    )
    roi = (100, 60, 220, 180)  # 18 % of the image
    res = extract_features(ExtractJob("a.png", str(p), str(tmp_path / "f" / "a.npz"), s, roi))
    assert res.skip_reason is None and res.n_features == 300
    kp, _ = load_features(res.feature_path)
    flags = load_in_roi(res.feature_path)
    assert flags is not None and len(flags) == len(kp) and res.n_in_roi == int(flags.sum()) == 210  # 70 % of 300
    x, y = kp[:, 0] - 0.5, kp[:, 1] - 0.5
    geo = (x >= 99.5) & (x < 219.5) & (y >= 59.5) & (y < 179.5)
    assert (geo == flags).mean() >= 0.99  # the flags are the ROI's (rounding at the edges aside)
    # without a ROI: no flags, and only ~18 % of the features inside it
    res0 = extract_features(ExtractJob("a.png", str(p), str(tmp_path / "f" / "b.npz"), s))
    kp0, _ = load_features(res0.feature_path)
    assert load_in_roi(res0.feature_path) is None and res0.n_in_roi == -1
    x0, y0 = kp0[:, 0], kp0[:, 1]
    assert (((x0 >= 100) & (x0 < 220) & (y0 >= 60) & (y0 < 180)).mean()) < 0.35
    assert cfg.object_roi


def test_roi_margin_follows_the_position_source(tmp_path: Path) -> None:
    """auto: motion capture (mm-accurate) gets a 1.5 cm margin, Loco and unknown sources 5 cm."""
    from n3dr.nearrt.pipeline import Frame, SfmPipeline

    cfg = SfmConfig()
    assert cfg.roi_margin_m == "auto"
    assert cfg.roi_margin_for("optitrack") == pytest.approx(0.015)
    assert cfg.roi_margin_for("loco") == pytest.approx(0.05) and cfg.roi_margin_for(None) == pytest.approx(0.05)
    assert SfmConfig(roi_margin_m=0.08).roi_margin_for("optitrack") == pytest.approx(0.08)
    with pytest.raises(ValueError):
        SfmConfig(roi_margin_m="tight")
    # the pipeline projects each frame's box with its own source's margin
    box = (np.array([0.0, 0.0, 1.0]), np.array([0.1, 0.1, 0.1]))
    pipe = SfmPipeline(SfmConfig(roi_margin_px=0.0), work_dir=tmp_path / "w", image_root=tmp_path, merges_dir=tmp_path / "m",
                       object_box_m=box)
    from n3dr.geometry import CameraIntrinsics

    cam = CameraIntrinsics(320, 240, 100.0, 100.0, 160.0, 120.0, (0.0, 0.0, 0.0, 0.0))
    T = pose_prior_T_world_cam(np.array([1.0, 0.0, 1.0]), math.pi, None, body_to_camera_mount(0.0))
    widths = {}
    for src in ("optitrack", "loco"):
        x0, _, x1, _ = pipe._roi(Frame("a.png", "a.png", camera=cam, prior_T_world_cam=T, prior_source=src))
        widths[src] = x1 - x0
    # near face at 1 - 0.1 - margin: 2 * 100 * (0.1 + m) / (0.9 - m) = 26.9 px (1.5 cm) and 35.3 px (5 cm)
    assert 26 <= widths["optitrack"] <= 29 and 34 <= widths["loco"] <= 37


def test_broken_model_threshold_follows_the_position_sources() -> None:
    """A sound model sits ~1 mm from OptiTrack priors: 5 cm off is broken; Loco's 0.1 m-biased
    priors keep the generic 0.5 m, and one Loco image among OptiTrack ones loosens it (the loosest wins)."""
    cfg = SfmConfig()
    assert cfg.break_max_prior_error_m == "auto"
    assert cfg.break_prior_error_for({"optitrack"}) == pytest.approx(0.05)
    assert cfg.break_prior_error_for({"optitrack", "loco"}) == pytest.approx(0.5)
    assert cfg.break_prior_error_for({None}) == pytest.approx(0.5) and cfg.break_prior_error_for(set()) == pytest.approx(0.5)
    assert SfmConfig(break_max_prior_error_m=0.2).break_prior_error_for({"optitrack"}) == pytest.approx(0.2)


def test_prior_weight_follows_the_position_source(tmp_path: Path) -> None:
    """Bundle adjustment weighs an OptiTrack prior at 1 cm and a Loco one at 0.1 m
    (``sfm.prior_std_m = "auto"``): at Loco's weight for every source, a static printed mission's
    OptiTrack priors let its live model drift 4-8 cm off them (docs/sfm.md)."""
    cfg = SfmConfig()
    assert cfg.prior_std_m == "auto"
    assert cfg.prior_std_for("optitrack") == pytest.approx(0.01)
    assert cfg.prior_std_for("loco") == pytest.approx(0.1) and cfg.prior_std_for(None) == pytest.approx(0.1)
    assert cfg.alignment_std_m() == pytest.approx(0.1)  # the alignment's threshold stays generic
    assert SfmConfig(prior_std_m=0.05).prior_std_for("optitrack") == pytest.approx(0.05)
    assert SfmConfig(prior_std_m=0.05).alignment_std_m() == pytest.approx(0.05)
    with pytest.raises(ValueError):
        SfmConfig(prior_std_m="tight")
    # the database's pose priors carry each image's own covariance
    from n3dr.nearrt import live
    from n3dr.nearrt.jobs import CameraSpec, ImageItem

    rng = np.random.default_rng(0)
    lm = live.LiveModel(tmp_path / "work", tmp_path, cfg)
    spec = CameraSpec("PINHOLE", 324, 244, (183.0, 183.0, 162.0, 122.0), True)
    for i, src in enumerate(("optitrack", "loco", None)):
        path = tmp_path / f"f{i}.npz"
        kp = np.column_stack([rng.uniform(0, 300, (50, 2)), np.ones(50), np.zeros(50)]).astype(np.float32)
        np.savez(path, keypoints=kp, descriptors=rng.integers(0, 255, (50, 128), dtype=np.uint8), size=np.array([324, 244]))
        lm.add_image(ImageItem(f"im{i}.png", 0, str(path), spec, (float(i), 0.0, 1.0), src))
    var = {round(float(pp.position[0])): float(np.asarray(pp.position_covariance)[0, 0]) for pp in lm.db.read_all_pose_priors()}
    lm.close()
    assert var == pytest.approx({0: 0.01**2, 1: 0.1**2, 2: 0.1**2})
