"""Location-aware fusion configuration (owned by ``n3dr.fusion``; import-light: pydantic only)."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from n3dr.configbase import Section


class FusionConfig(Section):
    """Non-RT SfM of a session, Sim3 to the UAV positions, a pose for every image, the NeRF dataset."""

    pose_source: Literal["sfm", "uav", "fused"] = Field(
        "fused", description="Poses handed to the NeRF: aligned SfM only, UAV positions ∘ camera mount only, or fused (SfM where registered, else UAV).")
    reuse_nearrt: bool = Field(True, description="Reuse the session's near-RT SfM model when it registered enough of the images.")
    reuse_min_registered_ratio: float = Field(
        0.95, ge=0.0, le=1.0, description="A near-RT model is reused when it registered at least this fraction of the session's images.")
    resolve_below_ratio: float = Field(
        0.9, ge=0.0, le=1.0, description="The offline SfM also solves from scratch (full incremental mapping) when it registered fewer than this fraction.")
    inlier_threshold_m: float | Literal["auto"] = Field(
        "auto", description="Sim3 RANSAC inlier distance, metres; auto: 1 cm (optitrack, sim) or 30 cm (loco).")
    ransac_iterations: int = Field(400, ge=10, description="RANSAC hypotheses of the Sim3 fit.")
    min_spread_ratio: float = Field(
        0.05, gt=0.0, lt=1.0, description="Camera centres whose second/first singular value is below this count as collinear (rotation from the recorded yaw).")
    mount_max_angle_deg: float = Field(3.0, gt=0.0, description="A UAV's camera mount more than this from the fleet's is reported.")
    mount_max_offset_m: float = Field(0.05, gt=0.0, description="A UAV's camera offset more than this from the fleet's is reported.")
    bias_window_s: float = Field(
        5.0, ge=0.0, description="Unregistered images: correct the UAV position by the median SfM-vs-UAV offset of the same UAV's registered images within ±this many seconds (0: off).")
    test_every: int = Field(10, ge=0, description="Every n-th image of each UAV (capture order) is held out for NeRF metrics (0: none).")
    seed: int = Field(0, description="Seed of the RANSAC sampling.")
