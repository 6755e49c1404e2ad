"""Virtual-lab configuration (owned by ``n3dr.sim``)."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from n3dr.configbase import Section


class FaultsConfig(Section):
    """Scripted faults injected by the virtual lab. Times are simulation seconds since the lab started."""

    uavs: list[int] | None = Field(None, description="Indices of the UAVs the faults apply to (None: all of them).")
    radio_loss_pct: float = Field(0.0, ge=0.0, le=100.0, description="Percentage of CRTP datagrams dropped in each direction.")
    link_drop_at_s: float | None = Field(None, ge=0.0, description="Simulation time at which the radio link drops (None: never).")
    link_drop_duration_s: float | None = Field(None, gt=0.0, description="How long the link stays down; None means for good.")
    camera_stall_at_s: float | None = Field(None, ge=0.0, description="Time at which the camera stops sending frames (None: never).")
    camera_stall_duration_s: float | None = Field(None, gt=0.0, description="Length of the camera stall; None means for good.")
    camera_disconnect_at_s: float | None = Field(None, ge=0.0, description="Time at which the AI-deck drops its TCP client.")
    lens_covered_at_s: float | None = Field(
        None, ge=0.0, description="Time from which the camera's lens is covered (0: from the start; None: never): the frames still stream, showing only the light leaking round the cover plus sensor noise."
    )
    lens_covered_duration_s: float | None = Field(None, gt=0.0, description="How long the lens stays covered; None means for good.")
    cpx_corrupt_pct: float = Field(0.0, ge=0.0, le=100.0, description="Percentage of image frames sent with corrupted bytes.")
    cpx_truncate_pct: float = Field(0.0, ge=0.0, le=100.0, description="Percentage of image frames cut short.")
    motor_fail_at_s: float | None = Field(
        None, ge=0.0, description="Time at which a motor fails (None: never): no more lift, the drone tips over and falls; the firmware's supervisor then reports it tumbled and crashed (supervisor.info), as after a real crash."
    )
    battery_sag_v: float = Field(0.0, ge=0.0, le=1.0, description="Extra battery voltage sag under load, volts.")
    uwb_outlier_rate_hz: float = Field(0.0, ge=0.0, description="Extra UWB outliers per second (on top of the nominal rate).")
    uwb_dropout_at_s: float | None = Field(None, ge=0.0, description="Time at which UWB positioning drops out.")
    uwb_dropout_duration_s: float | None = Field(None, gt=0.0, description="Length of the UWB dropout; None means for good.")
    mocap_dropout_at_s: float | None = Field(None, ge=0.0, description="Time at which mocap poses stop arriving.")
    mocap_dropout_duration_s: float | None = Field(None, gt=0.0, description="Length of the mocap dropout; None means for good.")


class SimConfig(Section):
    """The built-in virtual lab: simulated Crazyflie firmware and AI-deck cameras on loopback."""

    host: str = Field("127.0.0.1", description="Address the simulated radios and cameras bind to.")
    crtp_base_port: int = Field(19850, ge=1024, le=65000, description="UDP port of UAV 0's simulated firmware; UAV i uses base+i.")
    cpx_base_port: int = Field(5000, ge=1024, le=65000, description="TCP port of UAV 0's simulated AI-deck; UAV i uses base+i.")
    scene: str = Field("printed", description="Scene name (printed, spot, tall, stack, rock) or path to a mesh file.")
    seed: int = Field(0, description="Seed of every random process in the lab (noise, faults, textures).")
    camera_rate_hz: float = Field(5.0, gt=0.0, le=60.0, description="Frames per second each simulated AI-deck streams.")
    camera_latency_s: float = Field(
        0.3, ge=0.0, le=2.0, description="Fixed delay from a frame's exposure to its image header leaving the simulated AI-deck (readout, GAP8 to ESP32 hand-off), simulation seconds; frames rendered too late for it are not sent. The host's camera.capture_latency_s should match it."
    )
    camera_format: Literal["raw", "jpeg"] = Field("raw", description="Image payload format of the simulated streamer.")
    camera_pitch_down_rad: float = Field(0.0, ge=-1.6, le=1.6, description="True camera mount tilt below the body's forward axis (mission.camera holds the calibrated one; a difference simulates a mount error).")
    camera_offset_m: tuple[float, float, float] = Field((0.0, 0.0, 0.0), description="True camera centre in the body frame (x forward, y left, z up), metres.")
    body_rest_height_m: float = Field(
        0.03, ge=0.0, le=0.2, description="Height of the body origin above the floor when a drone stands on it (Crazyflie 2.1 with AI-deck: about 3 cm), so a landed drone's camera sees the room, not the floor plane."
    )
    start_facing_object: bool = Field(True, description="Drones stand on the floor facing the object centre (as the operator places them before take-off).")
    sensor_noise_std: float = Field(2.0, ge=0.0, description="Gaussian pixel noise, in 8-bit grey levels.")
    motion_blur: bool = Field(True, description="Blur images along the image-plane motion from the current velocity.")
    camera_antialias: bool = Field(
        True, description="Each pixel integrates its footprint on the textures (mip-mapped trilinear lookups); false: one nearest texel per pixel (aliased)."
    )
    optical_blur_sigma_px: float = Field(
        0.7, ge=0.0, le=5.0, description="Standard deviation of the AI-deck lens's Gaussian point-spread function, pixels (0: a perfect lens)."
    )
    mocap_rate_hz: float = Field(120.0, gt=1.0, le=1000.0, description="Frame rate of the OptiTrack (NatNet) peer, simulation time (optitrack positioning).")
    gust_std_mps: float = Field(0.0, ge=0.0, description="Standard deviation of random wind gusts.")
    hover_drift_std_m: float = Field(0.005, ge=0.0, description="Standard deviation of hover position wobble.")
    battery_full_v: float = Field(4.2, gt=3.0, le=4.4, description="Battery voltage at take-off from full.")
    real_time_factor: float = Field(1.0, gt=0.0, le=20.0, description="Simulation speed relative to the wall clock.")
    physics_rate_hz: float = Field(100.0, ge=50.0, le=1000.0, description="Rate of the flight model, estimator and log scheduler (simulation time).")
    require_arming: bool = Field(False, description="Motors need an explicit arming request (Brushless builds); the CF 2.1 auto-arms.")
    camera_exposure_s: float = Field(0.008, gt=0.0, le=0.1, description="Exposure time used for motion blur.")
    camera_exposure_gain: float = Field(1.0, gt=0.0, le=4.0, description="Brightness gain of the simulated sensor.")
    jpeg_quality: int = Field(85, ge=10, le=100, description="JPEG quality when camera_format is jpeg.")
    truth_dir: str | None = Field(None, description="Folder the lab writes ground truth into (object.ply, frames.jsonl); None: none.")
    write_truth_images: bool = Field(False, description="Also save every served image under truth_dir/images (debugging).")
    faults: FaultsConfig = Field(default_factory=FaultsConfig, description="Scripted faults.")
