"""Mission-daemon knobs (``mission.flight``), owned by :mod:`n3dr.mission` (pydantic only: cheap to import)."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from n3dr.configbase import Section


class FlightConfig(Section):
    """How ``n3dr fly`` flies, captures and watches the drones (the policy lives in ``planning``)."""

    capture_spacing_deg: float = Field(
        16.0, gt=0.1, le=90.0,
        description="Dynamic policies: an image is stored when its UAV moved at least this orbit arc (radius x angle) or turned this much since its last stored image (about 20 degrees apart with the lab's 5 fps frames at 0.3 m/s; the planner's arc rule, planning.view_max_gap_deg / view_max_ring_gap_deg, asks for no larger holes).",
    )
    lowest_ring_capture_spacing_deg: float | None = Field(
        9.0, gt=0.1, le=90.0,
        description="Dynamic policies on orbit plans with several rings: the capture spacing on each UAV's lowest ring (the object's lowest parts and down-facing relief are seen from there only: a denser lowest ring reached the static orbit's coverage on printed, session 29); none: capture_spacing_deg everywhere.",
    )
    top_ring_capture_spacing_deg: float | None = Field(
        None, gt=0.1, le=90.0,
        description="Dynamic policies on orbit plans with a top ring (mission.top_ring): the capture spacing on it (planning.view_top_ring_max_gap_deg is its arc rule's gap); none: capture_spacing_deg.",
    )
    capture_in_covered_regions: bool = Field(
        False,
        description="Dynamic policies: also store images where the latest coverage decision already has the region covered (S_k >= tau_k), e.g. flying through it to the next region; off: those frames are skipped (counted as covered_region), the budget goes to regions still uncovered.",
    )
    capture_novel_only: bool = Field(
        True,
        description="Dynamic policies: skip a scan frame closer than the capture arc (radius x capture_spacing_deg, 3D) to any image already stored (counted as revisit): a slow orbit's way back over its arc adds no new viewpoint.",
    )
    stall_valve_per_uav: bool = Field(
        True,
        description="Dynamic policies: a UAV that stored no image for 3 s in a cell the planner still wants photographed gets the stall valve (half the capture spacing, also for the revisit rule) on its own, not only when no UAV stored one; without it an arc hole narrower than twice the capture spacing is never filled.",
    )
    static_capture_spacing_deg: float | Literal["auto"] = Field(
        "auto",
        description="Static orbit: arc between stored images, or auto: the UAVs' whole orbit (rings x 360 degrees each; the shared top ring 360/n_uavs) spread evenly over the image budget.",
    )
    static_speed_mps: float = Field(0.25, gt=0.0, le=1.0, description="Static orbit: speed along the circle.")
    static_revolutions: float = Field(1.0, gt=0.0, le=3.0, description="Static orbit: turns per ring.")
    bootstrap_offset_m: float = Field(
        0.08, ge=0.0, le=0.5, description="Bootstrap: the second front-facing image is taken this far to the side of the first (SfM parallax)."
    )
    settle_s: float = Field(0.8, ge=0.0, le=10.0, description="Hover time before a bootstrap image (lets the drone settle).")
    telemetry_period_ms: int = Field(20, ge=10, le=1000, description="Period of the state-estimate log block (20 ms = 50 Hz).")
    telemetry_record_hz: float = Field(2.0, gt=0.0, le=50.0, description="Rate at which telemetry is written to the session's telemetry.jsonl.")
    telemetry_timeout_s: float = Field(1.5, gt=0.1, le=30.0, description="No state estimate for this long: the link is lost (the firmware's watchdog stops the drone).")
    image_queue_size: int = Field(32, ge=1, le=4096, description="Frames waiting to be journaled per camera; a frame arriving at a full queue is counted and journaled as dropped.")
    camera_reader: Literal["thread", "loop"] = Field(
        "thread",
        description="How each AI-deck stream is read: thread (a dedicated thread reads the socket and stamps each image at its header's recv, so a busy event loop cannot delay the stamp) or loop (asyncio on the daemon's loop; the stamp waits for the loop: the baseline of scripts/bench_stamps.py).",
    )
    takeoff_min_battery_v: float = Field(3.8, ge=3.0, le=4.3, description="Pre-flight: smallest resting battery voltage to take off.")
    battery_low_hold_s: float = Field(1.0, ge=0.0, le=30.0, description="A UAV returns and lands once its loaded voltage stays below mission.battery_land_v this long.")
    preflight_timeout_s: float = Field(10.0, gt=0.0, le=120.0, description="Pre-flight: how long to wait for a converged estimate and a camera image.")
    estimator_max_var_m2: float = Field(0.01, gt=0.0, le=1.0, description="Pre-flight: the estimator has converged when kalman.varPX/PY/PZ are all below this.")
    camera_min_std: float = Field(6.0, ge=0.0, le=128.0, description="Pre-flight: the camera sees something when the pixel standard deviation of its image exceeds this (a covered or blind camera is nearly uniform).")
    land_duration_s: float = Field(2.5, gt=0.0, le=20.0, description="Duration of the high-level commander's landing.")
    final_merge_timeout_s: float = Field(60.0, gt=0.0, le=900.0, description="After landing: the last near-RT merge is awaited at most this long.")
    status_period_s: float = Field(2.0, gt=0.1, le=60.0, description="Plain-text status line period (no terminal or --no-tui).")
    dashboard_hz: float = Field(4.0, ge=1.0, le=30.0, description="Refresh rate of the rich dashboard.")
    mocap_command_port: int = Field(1510, ge=1, le=65535, description="OptiTrack: NatNet command port of Motive (mission.mocap_host).")
    mocap_interface_ip: str = Field("0.0.0.0", min_length=7, description="OptiTrack: local interface address the NatNet data stream is received on.")
    mocap_min_rate_hz: float = Field(50.0, gt=0.0, le=1000.0, description="OptiTrack: poses forwarded to each drone at least this often, else a fault.")
    mocap_stale_s: float = Field(0.5, gt=0.0, le=10.0, description="OptiTrack: no pose of a rigid body for this long is a stale stream (fault: that UAV lands).")
