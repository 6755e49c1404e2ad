"""Re-centring the mission's object box on the fused sparse cloud (n3dr.fusion.boxfit)."""

from __future__ import annotations

import numpy as np
import pytest

from n3dr.fusion.boxfit import box_surface_distance, fit_box_offset

C = np.array([0.0, 0.0, 1.0])
H = np.array([0.275, 0.10, 0.105])  # the printed block


def _surface(n: int, rng, top_and_bottom: bool = False) -> np.ndarray:
    """Points on the box's side faces (and top/bottom), as a scan from a level orbit sees it."""
    pts = []
    for _ in range(n):
        face = rng.integers(0, 6 if top_and_bottom else 4)
        u = rng.uniform(-1, 1, 3) * H
        axis, sign = (0, 1, 2)[face // 2] if face < 4 else 2, 1 if face % 2 else -1
        axis = [0, 0, 1, 1, 2, 2][face]
        u[axis] = sign * H[axis]
        pts.append(C + u)
    return np.array(pts)


def _clutter(n: int, rng) -> np.ndarray:
    """A pedestal's sides below the object and scattered room points around it."""
    ped = np.c_[rng.uniform(-0.15, 0.15, n // 2), np.full(n // 2, 0.12), rng.uniform(0.3, 0.895, n // 2)]
    room = rng.uniform([-0.6, -0.6, 0.5], [0.6, 0.6, 1.5], (n - n // 2, 3))
    return np.r_[ped, room]


def test_surface_distance_of_known_points() -> None:
    p = np.array([[0.0, 0.0, 1.0], [0.3, 0.0, 1.0], [0.275, 0.10, 1.105], [0.5, 0.3, 1.0], [0.0, 0.05, 1.0]])
    d = box_surface_distance(p, C, H)
    np.testing.assert_allclose(d, [-0.10, 0.025, 0.0, np.hypot(0.225, 0.2), -0.05], atol=1e-12)


@pytest.mark.parametrize("shift_cm", [(6.0, -3.0, 2.0), (-8.2, 2.9, 0.3), (0.5, 5.2, 4.0)])
def test_a_biased_world_frame_is_recovered_to_a_few_millimetres(shift_cm) -> None:
    """The Loco biases of docs/fusion.md's two UAVs (and their size): the object's sparse points,
    1.5 mm noise, with as many clutter points, shifted by the bias."""
    rng = np.random.default_rng(1)
    t = np.asarray(shift_cm) / 100
    pts = np.r_[_surface(1500, rng) + rng.normal(0, 0.0015, (1500, 3)), _clutter(1500, rng)] + t
    fit = fit_box_offset(pts, C, H)
    assert fit.applied, fit.reason
    assert np.abs(fit.offset_m - t).max() < 0.003, (fit.offset_m, t)
    assert fit.points_on_surface > 1.2 * fit.points_on_surface_before


def test_an_unbiased_frame_keeps_the_box_and_thin_clouds_are_not_trusted() -> None:
    rng = np.random.default_rng(2)
    pts = np.r_[_surface(1500, rng) + rng.normal(0, 0.0015, (1500, 3)), _clutter(1500, rng)]
    fit = fit_box_offset(pts, C, H)  # optitrack: the best box is where it is (within the noise)
    assert not fit.applied and np.all(fit.offset_m == 0) and "gains too little" in fit.reason
    few = fit_box_offset(_surface(30, rng) + 0.05, C, H)
    assert not few.applied and "only 30" in few.reason
    nan = fit_box_offset(np.full((100, 3), np.nan), C, H)  # NaN points are ignored, not propagated
    assert not nan.applied and np.all(np.isfinite(nan.offset_m))
