"""The numpy SIFT matcher and the trigger / candidate logic (pure functions)."""

from __future__ import annotations

import numpy as np
import pytest

from n3dr.nearrt.matching import match_descriptors
from n3dr.nearrt.triggers import MergeTrigger, select_match_candidates


def _desc(rng: np.random.Generator, n: int) -> np.ndarray:
    d = rng.random((n, 128)) ** 2
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return np.clip(d * 512, 0, 255).astype(np.uint8)


def test_match_recovers_a_permutation() -> None:
    rng = np.random.default_rng(0)
    d1 = _desc(rng, 200)
    perm = rng.permutation(200)
    noise = rng.integers(-3, 4, size=d1.shape)
    d2 = np.clip(d1[perm].astype(int) + noise, 0, 255).astype(np.uint8)
    m = match_descriptors(d1, d2)
    # every descriptor has an exact (noisy) twin, so nearly all survive ratio + cross check
    assert len(m) >= 190
    inv = np.argsort(perm)
    assert (m[:, 1] == inv[m[:, 0]]).all()  # and every match is the right one
    assert m.dtype == np.uint32


def test_ratio_test_rejects_ambiguous_and_empty() -> None:
    rng = np.random.default_rng(1)
    d1 = _desc(rng, 1)
    d2 = np.vstack([d1, d1])  # two identical candidates: ratio 1 -> rejected
    assert len(match_descriptors(d1, d2)) == 0
    assert match_descriptors(d1[:0], d2).shape == (0, 2)
    far = 255 - d1  # nothing close: beyond max_distance
    assert len(match_descriptors(d1, far)) == 0


def test_cross_check_keeps_one_row_per_column_like_argmax() -> None:
    # two identical query descriptors tie for one target: only the first is its mutual best
    rng = np.random.default_rng(2)
    d2 = _desc(rng, 50)
    d1 = np.vstack([d2[7], d2[7], d2[3]])
    m = match_descriptors(d1, d2)
    assert m.tolist() == [[0, 7], [2, 3]]
    # without the cross check both rows keep their (shared) best
    assert match_descriptors(d1, d2, cross_check=False).tolist() == [[0, 7], [1, 7], [2, 3]]


def test_section_trigger_fires_on_change_with_enough_images() -> None:
    t = MergeTrigger(idle_merge_s=5.0, min_images=2)
    assert t.on_frame(0, 0, 0.0) is None
    t.count()
    assert t.on_frame(0, 1, 0.1) is None  # only 1 pending < min_images: wait
    t.count()
    assert t.on_frame(1, 3, 0.2) is None  # first frame of UAV 1: nothing to compare
    t.count()
    assert t.on_frame(0, 2, 0.3) == "section"
    t.merged()
    t.count()
    assert t.pending == 1


def test_last_image_trigger_merges_now_and_leaves_the_crossing_as_fallback() -> None:
    t = MergeTrigger(idle_merge_s=5.0, min_images=3)
    assert t.on_last_image(0) is None  # UAV 0 never seen
    for k in range(2):
        t.on_frame(0, 4, 0.1 * k)
        t.count()
    assert t.on_last_image(0) is None  # 2 pending < min_images: no merge, the crossing decides
    assert t.on_section(0, 5) is None  # (still 2 pending)
    t.on_frame(0, 5, 0.3)
    t.count()
    assert t.on_last_image(0) == "section"  # 3 pending: this image closes section 5
    t.merged()
    assert t.on_section(0, 6) is None  # the crossing seen later is no second merge (nothing pending)
    t.on_frame(0, 6, 0.5)
    t.count()
    assert t.pending == 1
    assert t.on_last_image(0) is None and t.on_last_image(0, min_images=1) == "section"  # one UAV's own threshold


def test_idle_trigger() -> None:
    t = MergeTrigger(idle_merge_s=2.0)
    assert not t.idle_due(100.0)  # nothing received
    t.on_frame(0, None, 10.0)
    t.count()
    assert not t.idle_due(11.9)
    assert t.idle_due(12.0)
    t.merged()
    assert not t.idle_due(50.0)


def test_candidates_with_priors_are_nearest_plus_recent() -> None:
    priors = [(float(i), 0.0, 0.0) for i in range(20)]
    kw = dict(n_recent_no_prior=10, loop_stride=3, loop_max=12)
    c = select_match_candidates((3.2, 0.0, 0.0), priors, n_neighbors=3, n_recent=2, **kw)
    assert c == [2, 3, 4, 18, 19]
    priors[3] = None  # an image without prior is never a position neighbour
    c = select_match_candidates((3.2, 0.0, 0.0), priors, n_neighbors=3, n_recent=2, **kw)
    assert c == [2, 4, 5, 18, 19]
    # the recent images count among the nearest: at the end of the track they are the nearest
    c = select_match_candidates((19.2, 0.0, 0.0), priors, n_neighbors=3, n_recent=2, **kw)
    assert c == [17, 18, 19]
    # wide baselines: the two others nearest to 8 m away (none nearer than 4 m)
    c = select_match_candidates((3.2, 0.0, 0.0), priors, n_neighbors=3, n_recent=2, n_wide=2, wide_distance_m=8.0, **kw)
    assert c == [2, 4, 5, 11, 12, 18, 19]
    few = [(0.0, 0.0, 0.0), (1.0, 0.0, 0.0), (5.0, 0.0, 0.0)]  # only one far enough (>= 4 m)
    assert select_match_candidates((0.5, 0.0, 0.0), few, n_neighbors=0, n_recent=0, n_wide=2, wide_distance_m=8.0, **kw) == [2]


def test_recent_candidates_are_the_own_uavs() -> None:
    """Two UAVs on opposite sides of a 1 m orbit, frames interleaved: the other UAV's latest
    frames show the far side (none of those pairs verified in a static mission), so "recent"
    means the new image's own UAV's latest."""
    ang = np.radians(np.arange(10) * 8.0)
    priors, uavs = [], []
    for a in ang:  # UAV 0 from azimuth 0, UAV 1 from 180 degrees, alternating
        priors += [(np.cos(a), np.sin(a), 1.0), (-np.cos(a), -np.sin(a), 1.1)]
        uavs += [0, 1]
    new = (np.cos(ang[-1] + 0.14), np.sin(ang[-1] + 0.14), 1.0)  # UAV 0's next frame
    kw = dict(n_neighbors=2, n_recent=3, n_recent_no_prior=4, loop_stride=3, loop_max=2)
    c = select_match_candidates(new, priors, uav=0, uavs=uavs, **kw)
    assert c == [14, 16, 18]  # UAV 0's three latest (the two nearest among them)
    assert all(uavs[i] == 0 for i in c)
    c_all = select_match_candidates(new, priors, **kw)  # without UAV ids: the latest of all
    assert c_all == [16, 17, 18, 19]
    # without priors, the own UAV's latest plus loop closure over every older image
    c = select_match_candidates(None, [None] * 20, uav=1, uavs=uavs, **kw)
    # UAV 1's four latest (13, 15, 17, 19); older, newest first, every 3rd, at most 2: 18, 12
    assert c == [12, 13, 15, 17, 18, 19]
    with pytest.raises(ValueError, match="UAV ids"):
        select_match_candidates(new, priors, uav=0, uavs=uavs[:-1], **kw)


def test_candidates_without_priors_add_loop_closure() -> None:
    c = select_match_candidates(None, [None] * 30, n_neighbors=3, n_recent=2,
                                n_recent_no_prior=5, loop_stride=4, loop_max=3)
    # older images 0..24, newest first, every 4th, at most 3: 24, 20, 16
    assert c == [16, 20, 24, 25, 26, 27, 28, 29]
    assert select_match_candidates(None, [], n_neighbors=3, n_recent=2, n_recent_no_prior=5,
                                   loop_stride=4, loop_max=3) == []


def test_prior_epipolar_error_accepts_a_true_pair_and_rejects_a_look_alike() -> None:
    """The pose-prior check of a verified pair (sfm.pair_prior_max_epipolar_px = 8 px).

    Two cameras 8 cm apart on a 0.7 m orbit: the true correspondences sit on the priors'
    epipolar lines (< 0.5 px with 0.3 px keypoint noise; a 1 cm prior error adds ~2–3 px). The
    false pair of the tall scene: a camera of the upper ring (0.45 m higher: vertical epipolar
    lines) "matched" to a look-alike view of the lower ring 40° round the orbit (a body of
    revolution looks alike from every side): its keypoints lie a median 15.8 px across those
    lines (> 8 px). (A displacement *along* the lines,
    e.g. a look-alike on the same ring, is beyond any epipolar check.)
    """
    from n3dr.geometry import CameraIntrinsics, pose_from_position_yaw
    from n3dr.nearrt.colmap import camera_from_spec
    from n3dr.nearrt.features import prior_epipolar_error_px
    from n3dr.nearrt.jobs import CameraSpec

    cam = camera_from_spec(CameraSpec.from_intrinsics(CameraIntrinsics(324, 244, 183.0, 183.0, 162.0, 122.0, (0.0,) * 4)))
    K = np.array([[183.0, 0, 162.0], [0, 183.0, 122.0], [0, 0, 1]])
    mount = np.array([[0.0, 0, 1, 0], [-1, 0, 0, 0], [0, -1, 0, 0], [0, 0, 0, 1]])  # body x forward → camera z

    def cam_at(az: float, z: float = 1.0) -> np.ndarray:
        pos = np.array([0.7 * np.cos(az), 0.7 * np.sin(az), z])
        return pose_from_position_yaw(pos, az + np.pi) @ mount

    rng = np.random.default_rng(0)
    X = rng.uniform([-0.2, -0.2, -0.3], [0.2, 0.2, 0.3], (200, 3)) + [0, 0, 1.0]  # the tall object's size

    def project(T: np.ndarray) -> np.ndarray:
        pc = (X - T[:3, 3]) @ T[:3, :3]
        uv = (K @ pc.T).T
        return uv[:, :2] / uv[:, 2:] + 0.5 + rng.normal(scale=0.3, size=(len(X), 2))  # COLMAP's +0.5

    T1, T2, T_far = cam_at(0.0), cam_at(0.08 / 0.7), cam_at(np.deg2rad(40))
    m = np.column_stack([np.arange(len(X)), np.arange(len(X))])
    xy1 = project(T1)
    assert prior_epipolar_error_px(T1, T2, cam, cam, xy1, project(T2), m) < 0.5
    T2_noisy = T2.copy()
    T2_noisy[:3, 3] += [0.01, 0.0, 0.0]  # a 1 cm prior error stays well inside 8 px
    assert prior_epipolar_error_px(T1, T2_noisy, cam, cam, xy1, project(T2), m) < 4.0
    T_up = cam_at(0.02, 1.45)
    assert prior_epipolar_error_px(T1, T_up, cam, cam, xy1, project(T_up), m) < 0.5
    # the look-alike: keypoints of a lower-ring view 40° further round, checked against the priors of T1, T_up
    assert prior_epipolar_error_px(T1, T_up, cam, cam, xy1, project(T_far), m) > 8.0


async def test_last_image_merges_at_a_uavs_threshold_unless_a_merge_is_in_flight(tmp_path) -> None:
    """`SfmPipeline.note_last_image`: a closed section merges with the caller's (one UAV's) threshold,
    but while an earlier merge is queued or running only with `sfm.min_merge_images` pending (a merge
    then would wait behind it). The merge loop is not started, so a scheduled merge stays in flight."""
    from types import SimpleNamespace

    from n3dr.nearrt.config import SfmConfig
    from n3dr.nearrt.pipeline import SfmPipeline

    p = SfmPipeline(SfmConfig(min_merge_images=8), work_dir=tmp_path / "w", image_root=tmp_path, merges_dir=tmp_path / "m")

    def arrive(n: int) -> None:
        for _ in range(n):
            p.trigger.on_frame(0, 3, 0.0)
            p.trigger.count()
            p._since_merge.append(SimpleNamespace(t_in=0.0))

    arrive(3)
    p.note_last_image(0, min_images=4)
    assert p._merge_requests.qsize() == 0  # 3 < 4 pending
    arrive(1)
    p.note_last_image(0, min_images=4)
    assert p._merge_requests.qsize() == 1 and p.trigger.pending == 0  # merged at the UAV's threshold
    arrive(4)
    p.note_last_image(0, min_images=4)
    assert p._merge_requests.qsize() == 1 and p.trigger.pending == 4  # the first merge is in flight: wait
    arrive(4)
    p.note_last_image(0, min_images=4)
    assert p._merge_requests.qsize() == 2 and p.trigger.pending == 0  # sfm.min_merge_images reached
    trig, batch, _, _ = p._merge_requests.get_nowait()
    assert trig == "last_image" and len(batch) == 4
