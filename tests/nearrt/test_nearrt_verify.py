"""Two-view verification of the match job with a lower RANSAC trial floor (sfm.verify_min_ransac_trials)."""

from __future__ import annotations

import pickle

import numpy as np
import pytest

from n3dr.geometry import CameraIntrinsics, pose_from_position_yaw
from n3dr.nearrt.config import SfmConfig
from n3dr.nearrt.features import match_image, opencv_sift
from n3dr.nearrt.jobs import CameraSpec, MatchJob, MatchSettings
from n3dr.sim.camera import Renderer, apply_sensor
from n3dr.sim.scenes import load_scene, scene_center_m

K = CameraIntrinsics(324, 244, 183.0, 183.0, 162.0, 122.0, (0.0,) * 4)
MOUNT = np.array([[0.0, 0, 1, 0], [-1, 0, 0, 0], [0, -1, 0, 0], [0, 0, 0, 1]])  # body x forward → camera z


@pytest.fixture(scope="module")
def orbit_features(tmp_path_factory: pytest.TempPathFactory) -> list[str]:
    """SIFT features of 5 views 6° apart on a 0.65 m orbit round the printed block (the mission's spacing)."""
    out = tmp_path_factory.mktemp("verify")
    scene = load_scene("printed")
    c = scene_center_m("printed")
    r = Renderer(scene, K)
    rng = np.random.default_rng(0)
    paths = []
    for k in range(5):
        az = np.deg2rad(6.0 * k)
        pos = c + np.array([0.65 * np.cos(az), 0.65 * np.sin(az), 0.0])
        img = apply_sensor(r.render(pose_from_position_yaw(pos, az + np.pi) @ MOUNT).rgb, mode="bw", rng=rng, noise_std=2.0,
                           optical_blur_sigma_px=0.7)
        kp, d = opencv_sift(img, 640, 1024, 0.02)
        p = out / f"{k}.npz"
        np.savez(p, keypoints=kp, descriptors=d, size=np.array([324, 244]))
        paths.append(str(p))
    return paths


def _verify(paths: list[str], tmp_path, trials: int) -> list[int]:
    cam = CameraSpec.from_intrinsics(K)
    job = MatchJob(paths[-1], paths[-1], cam, tuple((p, p, cam) for p in paths[:-1]), str(tmp_path / f"m{trials}.pkl"),
                   MatchSettings(4.0, 15, 0.0, trials))
    res = match_image(job)
    assert res.n_pairs == len(paths) - 1
    with open(res.out_path, "rb") as f:
        pairs = pickle.load(f)
    return [len(tvg.inlier_matches) for _, _, _, tvg in pairs]


def test_a_lower_trial_floor_verifies_the_same_pairs(orbit_features: list[str], tmp_path) -> None:
    # COLMAP's floor (100 trials) against the default (20): neighbouring views are ~99 % inliers,
    # so the confidence rule needs only a few trials, and every pair keeps its inliers (RANSAC is
    # random: each count within 10 % of the 100-trial one, the total within 3 %)
    full = _verify(orbit_features, tmp_path, 100)
    low = _verify(orbit_features, tmp_path, SfmConfig().verify_min_ransac_trials)
    assert SfmConfig().verify_min_ransac_trials == 20
    assert len(full) == len(low) == 4 and min(full) >= 100  # all four pairs verified, with many inliers
    assert all(abs(a - b) <= 0.1 * a for a, b in zip(full, low, strict=True))
    assert abs(sum(low) - sum(full)) <= 0.03 * sum(full)
