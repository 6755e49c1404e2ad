"""Location-aware fusion: non-RT SfM of a session, Sim3 to the UAV positions, a pose for every image.

Interface 5 of docs/architecture.md: :func:`fuse_session` → :class:`FusionResult` with one
:class:`FusedFrame` per image taken (:func:`fuse_frames` → :class:`FramePoses` for a given list of
frames and SfM model), and :func:`write_transforms` (the NeRF dataset, interface 6).
Modules: ``config`` (pydantic only, imported by n3dr.config), ``sim3`` and ``mount`` (pure math),
``sfm`` (the session's SfM model through n3dr.nearrt), ``fuse`` (the poses), ``export``
(transforms.json, world-frame COLMAP model and cloud), ``report`` (figures, report.md) and
``reconstruct`` (``n3dr reconstruct SESSION``). This file stays import-light.
"""

from __future__ import annotations

from typing import Any

__all__ = ["FramePoses", "FusedFrame", "FusionResult", "fuse_frames", "fuse_session", "write_transforms"]


def __getattr__(name: str) -> Any:
    if name in ("FramePoses", "FusedFrame", "FusionResult", "fuse_frames", "fuse_session"):
        from n3dr.fusion import fuse

        return getattr(fuse, name)
    if name == "write_transforms":
        from n3dr.fusion.export import write_transforms

        return write_transforms
    raise AttributeError(name)
