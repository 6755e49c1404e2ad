"""NeRF training configuration (owned by ``n3dr.nerf``; import-light: no torch here)."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from n3dr.configbase import Section


class NerfConfig(Section):
    """Built-in hash-grid NeRF (nerfacto-style) with camera pose refinement."""

    preset: Literal["cpu", "gpu", "test"] = Field("cpu", description="Named preset; explicit fields below override it.")
    max_minutes: float | None = Field(None, gt=0.0, description="Wall-clock training budget; None uses the preset's.")
    seed: int = Field(0, description="Seed of sampling and initialisation.")
    device: Literal["auto", "cpu", "cuda"] = Field("auto", description="Torch device; auto uses CUDA when present.")
    camera_opt: Literal["off", "SO3xR3", "SE3"] = Field("SO3xR3", description="Camera pose refinement mode.")
