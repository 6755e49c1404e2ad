"""Evaluation configuration (owned by ``n3dr.evaluate``)."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from n3dr.configbase import Section


class EvaluationConfig(Section):
    """Metrics of reconstructions against a reference."""

    lpips_net: Literal["alex", "vgg"] = Field("alex", description="LPIPS backbone.")
    chamfer_points: int = Field(100_000, ge=1000, description="Points sampled per surface for Hausdorff/Wasserstein distances.")
    registration: Literal["fgr+icp", "icp", "none"] = Field("fgr+icp", description="How a reconstruction is aligned to the reference before distances.")
