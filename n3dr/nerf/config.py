"""NeRF training configuration (owned by ``n3dr.nerf``; import-light: no torch here).

The preset (:mod:`n3dr.nerf.presets`) holds every hyper-parameter; the fields below are the
knobs a user turns, and any that is set overrides the preset's value.
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from n3dr.configbase import Section


class NerfConfig(Section):
    """Built-in hash-grid NeRF (nerfacto-style) with camera pose refinement."""

    preset: Literal["cpu", "gpu", "test"] = Field("cpu", description="Named preset of every hyper-parameter (n3dr/nerf/presets.py); fields below override it.")
    max_minutes: float | None = Field(None, gt=0.0, description="Wall-clock training budget in minutes; None uses the preset's.")
    max_iters: int | None = Field(None, ge=1, description="Training iterations; None uses the preset's.")
    seed: int = Field(0, description="Seed of ray sampling, jitter and initialisation.")
    device: Literal["auto", "cpu", "cuda"] = Field("auto", description="Torch device; auto uses CUDA when present.")
    camera_opt: Literal["auto", "off", "SO3xR3", "SE3"] = Field("auto", description="Camera pose refinement mode; auto: off when the dataset declares its poses exact (transforms.json n3dr.pose_source), else SO3xR3.")
    unbounded: Literal["auto", "on", "off"] = Field("auto", description="Occupancy sampler with an object box: also sample outside the box in contracted space (a second occupancy grid); auto: off when the dataset bounds its object (transforms.json n3dr block), else on when training rays leave the box.")
    sampler: Literal["preset", "proposal", "occupancy"] = Field("preset", description="Sample placement: proposal networks or an occupancy grid; preset keeps the preset's choice.")
    rays_per_batch: int | None = Field(None, ge=16, description="Rays per training step; None uses the preset's.")
    max_width_px: int | None = Field(None, ge=16, description="Downscale wider images to this width; None uses the preset's.")
    coarse_to_fine: bool = Field(True, description="BARF-style unlocking of hash levels when the preset defines it.")
    refine_test_poses: bool = Field(True, description="Refine held-out poses with the field frozen before metrics (honest numbers with camera refinement).")
    threads: int | None = Field(None, ge=1, description="Torch CPU threads; None leaves torch's default.")
    resume: bool = Field(True, description="Continue from the last checkpoint in the run folder when one exists.")
    export_mesh: bool = Field(True, description="Export point_cloud.ply and a Poisson mesh.ply after training.")
    export_video: bool = Field(True, description="Render an orbit video after training.")
    video_frames: int = Field(24, ge=2, description="Frames of the orbit video.")
    export_scale: float = Field(0.5, gt=0.0, le=1.0, description="Image scale of the orbit video and the point-cloud renders (CPU rendering is slow).")
    point_cloud_views: int = Field(
        48, ge=1,
        description="Training views rendered (at export_scale) for the depth point cloud; 8 saw too little of a 250-image session's object (completeness 0.47 at 1 cm against 0.79 with 24, same model), 24 too little of the demo's (0.711 against 0.749 with 48).",
    )
