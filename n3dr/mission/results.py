"""What the mission daemon reports: the outcome of a mission (:class:`MissionResult`) and what the
dashboard shows of each UAV (:class:`UavView`)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from n3dr.link.crazyflie import Telemetry

COMPLETED = ("covered", "budget", "orbit_flown")


@dataclass
class MissionResult:
    outcome: str
    """covered | budget | orbit_flown | time_limit | no_uav_left | interrupted | error."""
    reason: str
    exit_code: int
    summary: dict[str, Any] = field(default_factory=dict)


@dataclass
class UavView:
    """What the dashboard shows of one UAV (refreshed by the daemon, read by the status task)."""

    name: str
    state: str = "connect"
    reason: str = ""
    telemetry: Telemetry | None = None
    region: int | None = None
    target: tuple[float, float, float, float] | None = None
    tel_rate_hz: float = 0.0
    """State-estimate samples received over the last second (the radio link's health)."""
