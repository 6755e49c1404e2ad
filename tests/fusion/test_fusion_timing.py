"""The stamp-lag estimate of n3dr.fusion.timing on tracks with known lags."""

from __future__ import annotations

import numpy as np
import pytest

from n3dr.fusion.timing import stamp_lag_s, velocities_mps


def _stop_and_go(t: np.ndarray) -> np.ndarray:
    """A UAV that flies 0.25 m/s legs along x and y with hovers between (positions at times t)."""
    x = 0.25 * np.clip(t, 0, 4) + 0.25 * np.clip(t - 6, 0, 3)
    y = 0.25 * np.clip(t - 11, 0, 4)
    return np.stack([x, y, np.full_like(t, 1.0)], axis=1)


@pytest.mark.parametrize("lag_s", [0.0, 0.12, 0.3, -0.08])
def test_lag_is_recovered_from_moving_images(lag_s: float) -> None:
    rng = np.random.default_rng(0)
    t = np.arange(0.0, 16.0, 0.2)
    truth = _stop_and_go(t)                     # where the camera was at exposure (SfM's centres)
    recorded = _stop_and_go(t + lag_s) + rng.normal(0, 0.001, truth.shape)  # OptiTrack-grade noise
    v = velocities_mps(t, recorded)
    est = stamp_lag_s(truth - recorded, v)
    assert est is not None
    # 1 mm noise over ~50 moving images at 0.25 m/s: the estimate is good to ~5 ms; legs' ends
    # (central differences across a stop) bias it by a few per cent of the lag
    assert est == pytest.approx(lag_s, abs=0.01 + 0.08 * abs(lag_s))


def test_hovering_gives_no_estimate() -> None:
    t = np.arange(0.0, 5.0, 0.2)
    p = np.tile([0.0, 0.0, 1.0], (len(t), 1)) + np.random.default_rng(1).normal(0, 0.003, (len(t), 3))
    assert stamp_lag_s(np.zeros_like(p), velocities_mps(t, p)) is None


def test_gaps_leave_no_velocity() -> None:
    t = np.array([0.0, 0.2, 5.0, 5.2])
    v = velocities_mps(t, np.stack([t, 0 * t, 0 * t], axis=1))
    assert np.isnan(v[1]).all() and np.isnan(v[2]).all()
    assert v[0] == pytest.approx([1.0, 0.0, 0.0]) and v[3] == pytest.approx([1.0, 0.0, 0.0])
