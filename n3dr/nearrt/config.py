"""Near-RT preprocessing and SfM configuration (owned by ``n3dr.nearrt``)."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from n3dr.configbase import Section

PreprocessStep = Literal["unsharp", "highpass", "equalize", "clahe", "gamma", "background"]


class PreprocessConfig(Section):
    """The image preprocessing chain applied before feature extraction (the paper's by default)."""

    steps: list[PreprocessStep] = Field(
        default_factory=lambda: ["unsharp", "highpass", "equalize", "gamma"],
        description="Ordered preprocessing steps.",
    )
    unsharp_sigma_px: float = Field(1.5, gt=0.0, description="Gaussian sigma of unsharp masking, pixels.")
    unsharp_amount: float = Field(1.0, ge=0.0, description="Strength of unsharp masking.")
    highpass_strength: float = Field(0.3, ge=0.0, description="Weight of the high-pass sharpening kernel.")
    clahe_clip_limit: float = Field(2.0, gt=0.0, description="CLAHE contrast clip limit.")
    clahe_tile_px: int = Field(8, ge=2, description="CLAHE tile grid size.")
    gamma: float = Field(1.0, gt=0.0, description="Gamma correction exponent (1 = none).")


class SfmConfig(Section):
    """Streaming incremental SfM on a process pool (pycolmap)."""

    workers: int = Field(4, ge=1, le=64, description="Feature-extraction/matching worker processes.")
    max_image_size_px: int = Field(640, ge=64, description="Longest image side fed to SIFT.")
    max_num_features: int = Field(4096, ge=64, description="SIFT features kept per image.")
    match_neighbors: int = Field(8, ge=1, description="Nearest images by UAV position matched against each new image.")
    match_recent: int = Field(4, ge=0, description="Most recent images also matched against each new image.")
    idle_merge_s: float = Field(5.0, gt=0.0, description="Merge when no image has arrived for this long.")
    use_pose_priors: bool = Field(True, description="Use UAV positions as pose priors (metric, world-frame model).")
    prior_std_m: float = Field(0.1, gt=0.0, description="Standard deviation of the position priors, metres.")
    camera_model: Literal["SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "OPENCV"] = Field(
        "PINHOLE", description="COLMAP camera model for the UAV cameras."
    )
    preprocess: PreprocessConfig = Field(default_factory=PreprocessConfig, description="Image preprocessing chain.")
