"""The numpy SIFT matcher and the trigger / candidate logic (pure functions)."""

from __future__ import annotations

import numpy as np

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


def test_idle_trigger() -> None:
    t = MergeTrigger(idle_merge_s=2.0)
    assert not t.idle_due(100.0)  # nothing received
    t.on_frame(0, None, 10.0)
    t.count()
    assert not t.idle_due(11.9)
    assert t.idle_due(12.0)
    t.merged()
    assert not t.idle_due(50.0)


def test_candidates_with_priors_are_recent_plus_nearest() -> None:
    priors = [(float(i), 0.0, 0.0) for i in range(20)]
    c = select_match_candidates((3.2, 0.0, 0.0), priors, n_neighbors=3, n_recent=2,
                                n_recent_no_prior=10, loop_stride=3, loop_max=12)
    assert c == [2, 3, 4, 18, 19]
    priors[3] = None  # an image without prior is never a position neighbour
    c = select_match_candidates((3.2, 0.0, 0.0), priors, n_neighbors=3, n_recent=2,
                                n_recent_no_prior=10, loop_stride=3, loop_max=12)
    assert c == [2, 4, 5, 18, 19]
    # wide baselines: the two others nearest to 8 m away (none nearer than 4 m)
    c = select_match_candidates((3.2, 0.0, 0.0), priors, n_neighbors=3, n_recent=2,
                                n_recent_no_prior=10, loop_stride=3, loop_max=12, n_wide=2, wide_distance_m=8.0)
    assert c == [2, 4, 5, 11, 12, 18, 19]
    few = [(0.0, 0.0, 0.0), (1.0, 0.0, 0.0), (5.0, 0.0, 0.0)]  # only one far enough (>= 4 m)
    assert select_match_candidates((0.5, 0.0, 0.0), few, n_neighbors=0, n_recent=0, n_recent_no_prior=10,
                                   loop_stride=3, loop_max=12, n_wide=2, wide_distance_m=8.0) == [2]


def test_candidates_without_priors_add_loop_closure() -> None:
    c = select_match_candidates(None, [None] * 30, n_neighbors=3, n_recent=2,
                                n_recent_no_prior=5, loop_stride=4, loop_max=3)
    # older images 0..24, newest first, every 4th, at most 3: 24, 20, 16
    assert c == [16, 20, 24, 25, 26, 27, 28, 29]
    assert select_match_candidates(None, [], n_neighbors=3, n_recent=2, n_recent_no_prior=5,
                                   loop_stride=4, loop_max=3) == []
