"""Small picklable dataclasses the near-RT processes exchange (no pycolmap here).

Workers receive paths and these records and return these records; features and
matches travel through files (``.npz`` / ``.pkl`` under the SfM work folder) and only
the owner process writes them into the COLMAP database.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from n3dr.geometry import CameraIntrinsics


@dataclass(frozen=True)
class CameraSpec:
    """A COLMAP camera: model name, size and parameters; ``known`` = calibrated (kept fixed)."""

    model: str
    width: int
    height: int
    params: tuple[float, ...]
    known: bool

    @staticmethod
    def from_intrinsics(cam: CameraIntrinsics, model: str = "PINHOLE") -> CameraSpec:
        """COLMAP parameters of ``cam`` in ``model`` (SIMPLE_* use the mean focal length)."""
        f = 0.5 * (cam.fx + cam.fy)
        k1, k2, p1, p2 = cam.dist
        params: tuple[float, ...]
        if model == "SIMPLE_PINHOLE":
            params = (f, cam.cx, cam.cy)
        elif model == "PINHOLE":
            params = (cam.fx, cam.fy, cam.cx, cam.cy)
        elif model == "SIMPLE_RADIAL":
            params = (f, cam.cx, cam.cy, k1)
        elif model == "OPENCV":
            params = (cam.fx, cam.fy, cam.cx, cam.cy, k1, k2, p1, p2)
        else:
            raise ValueError(f"unsupported camera model {model!r}")
        return CameraSpec(model, int(cam.width), int(cam.height), tuple(float(p) for p in params), True)

    @staticmethod
    def unknown(width: int, height: int) -> CameraSpec:
        """A guess for an uncalibrated camera: SIMPLE_RADIAL, f = 1.2 * max(w, h), refined by BA."""
        f = 1.2 * max(width, height)
        return CameraSpec("SIMPLE_RADIAL", int(width), int(height), (f, width / 2.0, height / 2.0, 0.0), False)

    def key(self) -> tuple[Any, ...]:
        return (self.model, self.width, self.height, self.params, self.known)


@dataclass(frozen=True)
class FeatureSettings:
    """What a worker needs to preprocess, check and describe one image."""

    preprocess: dict[str, Any]
    max_image_size_px: int
    max_num_features: int
    first_octave: int
    peak_threshold: float
    min_features: int
    blank_std_max: float
    black_mean_max: float
    backend: str = "opencv"
    """SIFT implementation: ``opencv`` (cv2.SIFT) or ``colmap`` (pycolmap's CPU SIFT)."""
    contrast_threshold: float = 0.02
    """OpenCV SIFT contrast threshold (the ``opencv`` backend)."""
    roi_outside_fraction: float = 0.3
    """With a ROI: share of the budget reserved for features outside it."""
    roi_contrast_threshold: float = 0.01
    """With a ROI: OpenCV SIFT contrast threshold inside it."""


@dataclass(frozen=True)
class ExtractJob:
    key: str
    """Image name in the model (path relative to the image root, POSIX)."""
    image_path: str
    feature_path: str
    settings: FeatureSettings
    roi_px: tuple[int, int, int, int] | None = None
    """The object's ROI in this image (:mod:`~n3dr.nearrt.roi`), or None when unknown."""


@dataclass(frozen=True)
class FeatureResult:
    key: str
    feature_path: str | None
    """``None`` when the image was skipped (see ``skip_reason``)."""
    n_features: int
    width: int
    height: int
    digest: str
    """Hash of the decoded pixels (duplicate detection); empty when unreadable."""
    skip_reason: str | None
    elapsed_s: float
    n_in_roi: int = -1
    """Features kept inside the ROI (-1: no ROI)."""


@dataclass(frozen=True)
class MatchSettings:
    max_error_px: float
    min_inliers: int
    prior_max_epipolar_px: float = 0.0
    """A verified pair whose inliers lie a median of more than this from the epipolar lines of
    the two images' pose priors is rejected (0: no check; only priors accurate enough are sent)."""
    min_ransac_trials: int = 100
    """Floor of each two-view RANSAC's trials (COLMAP's default 100; the confidence sets the rest)."""


@dataclass(frozen=True)
class MatchJob:
    key: str
    feature_path: str
    camera: CameraSpec
    others: tuple[tuple[str, str, CameraSpec], ...]
    """(key, feature_path, camera) of each image to match the new one against."""
    out_path: str
    settings: MatchSettings
    prior_T: tuple[float, ...] | None = None
    """The new image's camera pose prior ``T_world_cam`` (16 floats, row-major) when accurate enough to check pairs."""
    other_prior_T: tuple[tuple[float, ...] | None, ...] = ()
    """The same for each of ``others`` (empty: none)."""


@dataclass(frozen=True)
class MatchResult:
    key: str
    out_path: str
    n_pairs: int
    n_verified: int
    elapsed_s: float
    n_prior_rejected: int = 0
    """Verified pairs rejected by the pose-prior check."""


@dataclass(frozen=True)
class ImageItem:
    """One image handed to the owner: its features file, camera, UAV and optional prior."""

    key: str
    uav: int
    feature_path: str
    camera: CameraSpec
    prior_m: tuple[float, float, float] | None
    prior_source: str | None = None
    """Where the prior came from (``optitrack``, ``loco``, …), or None."""


@dataclass(frozen=True)
class RegisterReport:
    attempted: tuple[str, ...]
    registered: tuple[str, ...]
    given_up: tuple[str, ...]
    """Images that failed ``max_reg_trials`` times (reported unregistered)."""
    bootstrapped: bool
    num_reg: int
    elapsed_s: float


@dataclass(frozen=True)
class MergeReport:
    iteration: int
    out_dir: str
    num_images: int
    """Images ingested into the database so far."""
    num_reg: int
    num_points: int
    mean_reproj_error_px: float
    aligned: str
    """"priors" (Sim3 to the UAV positions), or "none"."""
    prior_error_median_m: float | None
    resolved_from_scratch: bool
    reason: str
    elapsed_s: float
    registered: tuple[str, ...] = field(default_factory=tuple)
    points_in_object: int = -1
    """Model points inside the object's box (-1: no box given)."""
    object_points: int = -1
    """Points in ``points.ply`` (the object's tracks when the images had ROIs; -1: no model)."""
    resolve_requested: bool = False
    """The model counts as broken (``reason``) and no re-solve is running: the pipeline starts
    one in the refiner process (:mod:`~n3dr.nearrt.resolve`); this merge did not wait for it."""


@dataclass(frozen=True)
class RefineJob:
    """Bundle-adjust the snapshot model in ``in_dir`` into ``out_dir`` (the refiner process; intrinsics fixed)."""

    in_dir: str
    out_dir: str
    max_iterations: int
    max_time_s: float


@dataclass(frozen=True)
class RefineResult:
    out_dir: str
    num_reg: int
    mean_reproj_error_before_px: float
    mean_reproj_error_after_px: float
    elapsed_s: float


@dataclass(frozen=True)
class ResolveJob:
    """Solve the database copy ``db_path`` from scratch into ``out_dir`` (the refiner process)."""

    db_path: str
    image_root: str
    out_dir: str
    cfg_json: dict[str, Any]
    refine_intrinsics: bool
    use_priors: bool


@dataclass(frozen=True)
class ResolveResult:
    model_dir: str | None
    """The largest model (COLMAP binary), None when nothing could be solved."""
    num_reg: int
    elapsed_s: float
