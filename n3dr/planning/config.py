"""Coverage manager / viewpoint selection configuration (owned by ``n3dr.planning``)."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from n3dr.configbase import Section


class PlanningConfig(Section):
    """Algorithm 1 and its multi-UAV extension."""

    policy: Literal["static", "algorithm1", "gain"] = Field(
        "algorithm1", description="Viewpoint policy: the static orbit baseline, the paper's Algorithm 1, or our gain-per-metre policy."
    )
    dbscan_eps_m: float = Field(0.03, gt=0.0, description="DBSCAN neighbourhood radius for clustering the cloud.")
    dbscan_min_points: int = Field(10, ge=1, description="DBSCAN minimum points per core point.")
    slices: int = Field(24, ge=2, description="Fixed angular slices of the orbit (grouped into regions).")
    min_separation_m: float = Field(0.5, gt=0.0, description="Minimum distance between two UAVs along their paths.")
    max_speed_mps: float = Field(0.3, gt=0.0, le=2.0, description="Speed limit used to time waypoints.")
    max_yaw_rate_radps: float = Field(0.8, gt=0.0, description="Yaw-rate limit used to time waypoints.")
    geofence_min_m: tuple[float, float, float] = Field((-2.0, -2.0, 0.2), description="Lower corner of the flight volume.")
    geofence_max_m: tuple[float, float, float] = Field((2.0, 2.0, 2.0), description="Upper corner of the flight volume.")
