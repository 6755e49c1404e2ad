"""Pose look-up by time and telemetry fan-out."""

from __future__ import annotations

import math

import pytest

from n3dr.link.crazyflie import Telemetry
from n3dr.link.hub import PoseHistory, TelemetryHub


def tel(t: float, x: float, yaw: float = 0.0) -> Telemetry:
    return Telemetry(t, int(t * 1000), (x, 0.0, 1.0), yaw)


def test_interpolates_position_and_wraps_yaw() -> None:
    h = PoseHistory()
    h.add(tel(0.0, 0.0, math.radians(170)))
    h.add(tel(0.1, 1.0, math.radians(-170)))
    pos, yaw = h.at(0.05)
    assert pos == pytest.approx((0.5, 0.0, 1.0))
    # Shortest arc through 180°, not through 0°.
    assert abs(abs(yaw) - math.pi) < 1e-9


def test_gaps_and_edges() -> None:
    h = PoseHistory()
    assert h.at(0.0) is None
    h.add(tel(1.0, 0.0))
    h.add(tel(3.0, 1.0))
    assert h.at(2.0, max_gap_s=0.5) is None  # 2 s hole: no honest pose
    assert h.at(3.2)[0] == pytest.approx((1.0, 0.0, 1.0))
    assert h.at(4.0) is None


def test_nan_and_out_of_order_are_ignored_and_horizon_bounds_memory() -> None:
    h = PoseHistory(horizon_s=1.0)
    h.add(tel(0.0, 0.0))
    h.add(Telemetry(0.05, 50, (float("nan"), 0.0, 1.0), 0.0))
    h.add(tel(-1.0, 5.0))
    assert len(h) == 1
    for i in range(1, 100):
        h.add(tel(i * 0.1, 0.0))
    assert len(h) <= 11


async def test_hub_fans_out_and_drops_oldest() -> None:
    hub = TelemetryHub()
    a, b = hub.subscribe(maxsize=2), hub.subscribe(maxsize=10)
    for i in range(5):
        hub.publish(tel(float(i), float(i)))
    assert [a.get_nowait().t_mono for _ in range(2)] == [3.0, 4.0]
    assert b.qsize() == 5
