"""Coverage manager / viewpoint selection configuration (owned by ``n3dr.planning``).

R (``mission.regions``), τ_coverage (``mission.tau_coverage``), R_filter
(``mission.r_filter_m``), Δz (``mission.delta_z_m``), the object centroid and the orbit
(centre, radius, altitude) live in the ``mission`` section; this section holds only what
the planner adds on top of them.
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

from n3dr.configbase import Section


class PlanningConfig(Section):
    """Algorithm 1 and its multi-UAV extension."""

    policy: Literal["static", "algorithm1", "gain"] = Field(
        "algorithm1", description="Viewpoint policy: the static orbit baseline, the paper's Algorithm 1, or our gain-per-metre policy."
    )
    dbscan_eps_m: float = Field(0.03, gt=0.0, description="DBSCAN neighbourhood radius for clustering the cloud.")
    dbscan_min_points: int = Field(10, ge=1, description="DBSCAN minimum points per core point.")
    slices: int = Field(24, ge=2, le=360, description="Fixed angular slices of the orbit (grouped into regions); rounded up to a multiple of the region count.")
    region_offset_rad: float = Field(0.0, ge=-6.2832, le=6.2832, description="Azimuth where region 0 starts (about the object centroid, counter-clockwise from +x).")
    max_incidence_deg: float = Field(
        80.0, gt=0.0, le=90.0, description="Visibility rule: a point faces a region when the angle between its outward normal and the ray to some sample of the region's orbit arc is below this."
    )
    normal_radius_m: float = Field(0.06, gt=0.0, description="Neighbourhood radius for open3d normal estimation when the cloud has no normals.")
    normal_max_nn: int = Field(30, ge=3, description="Maximum neighbours for normal estimation.")
    remove_below_z_m: float | None = Field(None, description="Drop points below this height before clustering (a floor cut); none by default.")
    coverage_voxel_m: float | None = Field(
        0.01, gt=0.0, le=0.2,
        description="S_k counts one cloud point per voxel of this size, so a region's score saturates once its surface is covered (None: every point, the paper's raw |C_k|).",
    )
    tau_auto_fraction: float = Field(
        0.35, gt=0.0, le=1.0,
        description="mission.tau_coverage = auto: a region is covered when its visible surface holds this fraction of the point density of the best-covered region(s).",
    )
    visibility_from_cameras: bool = Field(
        True,
        description="With registered cameras (the near-RT SfM's cameras.json): S_k counts the points region k's own cameras faced, so a region never flown scores 0.",
    )
    tau_auto_min_points: int = Field(20, ge=1, description="mission.tau_coverage = auto: smallest τ of a region with visible surface.")
    view_min_fraction: float = Field(
        0.95, ge=0.0, le=1.0,
        description="algorithm1 with registered cameras: a region is covered only when this fraction of its visible hull (the object's box) has been seen by enough cameras (planning/view_coverage.py); 0 turns the view rule off.",
    )
    view_min_cameras: int = Field(5, ge=2, description="View rule: cameras that must face a hull sample within view_max_incidence_deg for it to count as seen.")
    view_own_cameras: int = Field(3, ge=0, description="View rule: how many of them must lie in the sample's own region (its azimuth sector), so oblique views from neighbouring regions alone do not cover it.")
    view_max_incidence_deg: float = Field(55.0, gt=0.0, le=90.0, description="View rule: largest angle between a hull sample's normal and the ray to a camera that counts as having seen it (also: which hull samples a region's arc can see at all).")
    view_max_gap_deg: float = Field(
        24.0, ge=0.0, le=90.0,
        description="View rule: a region is photographed only when no gap between neighbouring capture azimuths (about C_obj) on its arc exceeds this, degrees (even arc sampling, planning/view_coverage.py); the UAV is sent to the largest hole; 0 turns it off.",
    )
    view_max_ring_gap_deg: float = Field(
        32.0, ge=0.0, le=180.0,
        description="View rule with two or more UAVs: the same for each UAV altitude's (ring's) own captures, so every region is seen from every altitude; the UAV of the ring with the hole is sent there; 0 turns it off.",
    )
    view_top_ring_max_gap_deg: float = Field(
        0.0, ge=0.0, le=180.0,
        description="View rule on orbit plans with a top ring (mission.top_ring): the largest gap between capture azimuths on the top ring's arc, degrees; its images see the top face from above, the side rings see the rest (mission.flight.top_ring_capture_spacing_deg spaces them); 0: view_max_gap_deg.",
    )
    view_min_spread_deg: float = Field(10.0, ge=0.0, le=90.0, description="View rule: smallest spread of a seen sample's viewing rays (a well-conditioned triangulation; the evaluation's geometric coverage asks 5).")
    stall_decisions: int = Field(
        8, ge=0, le=1000,
        description="Stall rule (algorithm1, gain): a (region, ring) cell a UAV was sent to and flew in this many decisions, and for stall_s seconds, without any of its scores rising is given up: counted as covered, journaled (planning/stall.py); 0 turns it off.",
    )
    stall_s: float = Field(20.0, ge=0.0, le=3600.0, description="Stall rule: seconds a cell must be flown without progress (besides stall_decisions decisions) before it is given up.")
    min_separation_m: float = Field(0.5, gt=0.0, description="Minimum 3D distance between two UAVs, checked along their sampled paths.")
    max_speed_mps: float = Field(0.3, gt=0.0, le=2.0, description="Speed limit used to time waypoints.")
    max_yaw_rate_radps: float = Field(0.8, gt=0.0, le=10.0, description="Yaw-rate limit used to time waypoints.")
    geofence_min_m: tuple[float, float, float] = Field((-2.0, -2.0, 0.2), description="Lower corner of the flight volume.")
    geofence_max_m: tuple[float, float, float] = Field((2.0, 2.0, 2.0), description="Upper corner of the flight volume.")
    waypoint_spacing_rad: float = Field(0.26, gt=0.01, le=1.6, description="Largest azimuth step between consecutive go-to waypoints along the orbit arc.")
    sample_dt_s: float = Field(0.05, gt=0.0, le=1.0, description="Time step of the sampled trajectories used for the separation check.")
    slow_orbit_speed_mps: float = Field(0.08, gt=0.0, le=1.0, description="Speed of the slow orbit a UAV flies inside its region while it waits for the next decision.")
    slow_orbit_fraction: float = Field(0.6, ge=0.0, le=1.0, description="Slow-orbit half-amplitude as a fraction of the region's half-sector (reduced further when a neighbour is close).")
    static_laps: float = Field(1.0, gt=0.0, le=20.0, description="static policy: full orbits (shared between the UAVs) after which it terminates.")
    gain_direction_bins: int = Field(96, ge=8, le=2000, description="gain policy: number of surface-normal direction bins (Fibonacci sphere) about the centroid.")
    gain_min_points_per_bin: int = Field(8, ge=1, description="gain policy: well-triangulated points a direction bin needs to count as covered.")
    gain_min_track: int = Field(3, ge=2, description="gain policy with cameras: cameras that must face a point for it to count (track-length proxy).")
    gain_min_triangulation_deg: float = Field(5.0, ge=0.0, le=90.0, description="gain policy with cameras: smallest spread of the viewing rays of a point for it to count.")
    gain_terminate_fraction: float = Field(0.9, gt=0.0, le=1.0, description="gain policy: terminate when every region has at least this fraction of its direction bins covered.")
    gain_travel_offset_m: float = Field(0.3, gt=0.0, description="gain policy: gain per metre is gain / (travel + this), so near regions are not infinitely attractive.")

    @model_validator(mode="after")
    def _fence_ordered(self) -> PlanningConfig:
        if any(lo >= hi for lo, hi in zip(self.geofence_min_m, self.geofence_max_m, strict=True)):
            raise ValueError(f"geofence_min_m {self.geofence_min_m} must be below geofence_max_m {self.geofence_max_m} on every axis")
        return self
