"""What the streaming SfM pipeline takes and gives: :class:`Frame` (one captured image) and
:class:`MergeOutcome` (one merge, also its ``sfm_update`` journal record), and the checks of
their fields (finite positions, the object box, JSON-safe records)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from n3dr.errors import InputError
from n3dr.geometry import CameraIntrinsics


@dataclass(frozen=True)
class Frame:
    """One captured image handed to the pipeline."""

    key: str
    """Unique image name, relative to the pipeline's ``image_root`` (POSIX)."""
    path: str
    uav: int = 0
    section: int | None = None
    camera: CameraIntrinsics | None = None
    """Calibrated intrinsics; ``None`` = unknown (estimated by bundle adjustment)."""
    prior_m: tuple[float, float, float] | None = None
    """UAV position (world, metres) when captured; ``None`` or non-finite = no prior."""
    prior_T_world_cam: Any = None
    """(4, 4) camera pose prior (OpenCV camera → world) from the UAV pose and the camera mount
    (:func:`~n3dr.nearrt.roi.pose_prior_T_world_cam`); with the pipeline's ``object_box_m`` it
    gives the image's ROI. ``None`` or not a finite rigid 4x4 = no ROI."""
    prior_source: str | None = None
    """Where the prior came from (``optitrack``, ``loco``, …: the frame record's ``pose.source``);
    sets the ROI's margin when ``sfm.roi_margin_m`` is auto."""


@dataclass(frozen=True)
class MergeOutcome:
    """What one merge produced (also the ``sfm_update`` journal record)."""

    iteration: int
    out_dir: str
    trigger: str
    n_images: int
    """Images received since the previous merge."""
    num_images: int
    """Images in the database so far."""
    num_reg: int
    num_points: int
    mean_reproj_error_px: float
    latency_s: float
    """From the last image of the merge submitted to the cloud written."""
    merge_s: float
    """Time the owner spent on the merge itself (alignment, checks, writing)."""
    aligned: str
    prior_error_median_m: float | None
    resolved_from_scratch: bool
    """A re-solve from scratch replaced the live model since the previous merge (``reason`` says so)."""
    reason: str
    """Why the model counts as broken, and the outcome of a re-solve that ended since the previous merge."""
    trigger_delay_s: float = 0.0
    """Part of ``latency_s`` before the trigger fired: from the last image in to the frame
    that showed its UAV had left the section (one capture interval), or ``idle_merge_s``."""
    points_in_object: int = -1
    """Points of the model inside the object's box (-1: the pipeline has no ``object_box_m``)."""
    object_points: int = -1
    """Points in the merge's ``points.ply``: the object's tracks when the images had ROIs."""
    queue_s: float = 0.0
    """Part of ``latency_s`` from the trigger until this merge started (an earlier merge still running)."""
    images_s: float = 0.0
    """Part of ``latency_s`` from this merge's start until its images were extracted, matched and registered."""
    refining: bool = False
    """A global BA of a snapshot (refiner process) was running when the merge started."""
    resolving: bool = False
    """A re-solve from scratch (refiner process) was running when the merge ended: started by
    this merge (the model is broken, ``reason``) or an earlier one; the merge did not wait for it."""


def _as_position(p: Any) -> tuple[float, float, float] | None:
    """A finite (x, y, z) tuple of floats, or None when ``p`` is absent or not one."""
    if p is None:
        return None
    try:
        vals = tuple(float(v) for v in p)
    except (TypeError, ValueError):
        return None
    if len(vals) != 3 or not all(math.isfinite(v) for v in vals):
        return None
    return vals  # type: ignore[return-value]


def _as_box(box: Any) -> tuple[np.ndarray, np.ndarray] | None:
    """``(centre (3,), half extent (3,))`` as finite float arrays; :class:`InputError` when malformed."""
    if box is None:
        return None
    try:
        c, h = (np.asarray(v, dtype=float).reshape(3) for v in box)
    except (TypeError, ValueError):
        raise InputError(f"object_box_m must be (centre (3,), half extent (3,)), got {box!r}") from None
    if not (np.all(np.isfinite(c)) and np.all(np.isfinite(h)) and np.all(h > 0)):
        raise InputError(f"object_box_m: centre and half extent must be finite, half extent > 0, got {box!r}")
    return c, h


def _finite(d: dict[str, Any]) -> dict[str, Any]:
    """JSON-safe copy: NaN/inf become None."""
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in d.items()}
