"""Near-RT preprocessing and SfM configuration (owned by ``n3dr.nearrt``).

Import-light on purpose (pydantic only): ``n3dr --help`` and every config load import it.
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from n3dr.configbase import Section

PreprocessStep = Literal["unsharp", "highpass", "equalize", "clahe", "gamma", "background"]


class PreprocessConfig(Section):
    """The image preprocessing chain applied before feature extraction (the paper's by default)."""

    steps: list[PreprocessStep] = Field(
        default_factory=lambda: ["unsharp", "highpass", "equalize", "gamma"],
        description="Ordered preprocessing steps (empty list: none).",
    )
    color_mode: Literal["bw", "rgb"] = Field(
        "bw", description="Work on greyscale (bw) or colour (rgb) images; SIFT always sees grey."
    )
    unsharp_sigma_px: float = Field(1.5, gt=0.0, description="Gaussian sigma of unsharp masking, pixels.")
    unsharp_amount: float = Field(1.0, ge=0.0, description="Strength of unsharp masking.")
    highpass_strength: float = Field(0.3, ge=0.0, description="Weight of the 3x3 Laplacian high-pass sharpening.")
    clahe_clip_limit: float = Field(2.0, gt=0.0, description="CLAHE contrast clip limit.")
    clahe_tile_px: int = Field(8, ge=2, description="CLAHE tile grid size (tiles per side).")
    gamma: float = Field(1.0, gt=0.0, description="Gamma correction exponent (1 = none; <1 brightens).")
    background_threshold: float = Field(
        12.0, ge=0.0, le=255.0,
        description="Background removal: grey-level distance to the border median below which a pixel is background.",
    )


ROI_MARGIN_AUTO_M: dict[str, float] = {"optitrack": 0.015}
"""``sfm.roi_margin_m = "auto"``: the ROI's box margin per position source, metres. Motion capture
is good to millimetres (1.5 cm covers it and the camera mount's calibration); Loco/UWB priors
(biased by up to ~10 cm, partly absorbed by the slack of the ROI's bounding rectangle) and
unknown sources get :data:`ROI_MARGIN_DEFAULT_M`. Measured (bench_scan, printed, OptiTrack, 20
images): a 5 cm margin spends 361 of an image's 717 ROI features on the object, 1.5 cm 441 of the
~470 DoG extrema the object offers (docs/scan.md)."""
ROI_MARGIN_DEFAULT_M = 0.05

PRIOR_STD_AUTO_M: dict[str, float] = {"optitrack": 0.01}
"""``sfm.prior_std_m = "auto"``: the standard deviation of an image's position prior per source,
metres — the weight bundle adjustment gives it (``PosePrior.position_covariance``; the Sim3
alignment's threshold stays generic, :meth:`SfmConfig.alignment_std_m`). Motion capture is good
to millimetres; 1 cm covers the capture-time interpolation at 0.3 m/s and the camera mount. At
Loco's 0.1 m, OptiTrack priors could not hold a live model whose early images registered in one
burst: 4–8 cm off its priors in a static printed mission, kept there by bundle adjustment, where
1 cm brings the same replay back to 1.5 mm within one merge (docs/sfm.md). Loco and unknown
sources get :data:`PRIOR_STD_DEFAULT_M`."""
PRIOR_STD_DEFAULT_M = 0.1

BREAK_PRIOR_ERROR_AUTO_M: dict[str, float] = {"optitrack": 0.05}
"""``sfm.break_max_prior_error_m = "auto"``: per position source, the median camera-to-prior
distance beyond which the live model counts as broken. A sound model sits within ~1 mm of
OptiTrack priors, so 5 cm is broken (bench_scan, tall, two rings: a model whose upper ring
registered 11–14 cm off was kept under the generic 0.5 m); Loco priors are biased and noisy by
~0.1 m, so :data:`BREAK_PRIOR_ERROR_DEFAULT_M` for them and unknown sources."""
BREAK_PRIOR_ERROR_DEFAULT_M = 0.5

PRIOR_CHECK_SOURCES = frozenset({"optitrack"})
"""Position sources accurate enough (~1 cm) to check verified image pairs against the epipolar
geometry of their pose priors (``sfm.pair_prior_max_epipolar_px``); Loco's ~0.1 m is not at
the few-centimetre baselines of neighbouring images."""


class SfmConfig(Section):
    """Streaming incremental SfM on a process pool (pycolmap)."""

    workers: int = Field(
        4, ge=1, le=64,
        description="Feature-extraction/matching worker processes, at most one per CPU core (more only starve the owner process every frame goes through: on 2 cores, 4 workers gave the static orbit's live loop a p95 of 5.3 s, 2 workers 2.5 s).",
    )
    sift_backend: Literal["opencv", "colmap"] = Field(
        "opencv",
        description="SIFT implementation: opencv (cv2.SIFT, ~35 ms per 324x244 frame) or colmap (pycolmap CPU SIFT, ~200 ms).",
    )
    sift_contrast_threshold: float = Field(
        0.02, gt=0.0, description="OpenCV SIFT contrast threshold (opencv backend; OpenCV default 0.04)."
    )
    max_image_size_px: int = Field(640, ge=64, description="Longest image side fed to SIFT.")
    max_num_features: int = Field(1024, ge=64, description="SIFT features kept per image.")
    sift_first_octave: int = Field(
        -1, ge=-1, le=2, description="colmap backend: SIFT first octave (-1 upsamples 2x: more features on ~320 px images; OpenCV always upsamples)."
    )
    sift_peak_threshold: float = Field(
        0.004, gt=0.0, description="colmap backend: SIFT DoG peak threshold (COLMAP default 0.0067; lower finds more on low texture)."
    )
    min_features: int = Field(40, ge=8, description="Images with fewer SIFT features are skipped as featureless.")
    blank_std_max: float = Field(
        2.0, ge=0.0, description="Images whose grey-level standard deviation is below this are skipped as blank."
    )
    black_mean_max: float = Field(6.0, ge=0.0, description="Images whose mean grey level is below this are skipped as black.")
    match_neighbors: int = Field(6, ge=1, description="Nearest images by UAV position matched against each new image (its own UAV's recent ones count among them).")
    match_recent: int = Field(
        3, ge=0, description="The new image's own UAV's most recent images, also matched (with noisy priors the nearest by position may miss them)."
    )
    match_wide: int = Field(
        2, ge=0, description="With priors: images also matched whose distance is closest to match_wide_distance_m (wide baselines)."
    )
    match_wide_distance_m: float = Field(
        0.35, gt=0.0, description="Target distance of the wide-baseline match candidates, metres (0.35 m = 20 deg on a 1 m orbit)."
    )
    match_recent_no_prior: int = Field(
        10, ge=1, description="Without a position prior: the new image's own UAV's most recent images matched against it."
    )
    match_loop_stride: int = Field(
        3, ge=1, description="Without a position prior: every n-th older image is also matched (loop closure)."
    )
    match_loop_max: int = Field(12, ge=0, description="Without a position prior: at most this many loop-closure candidates.")
    verify_max_error_px: float = Field(4.0, gt=0.0, description="RANSAC threshold of two-view verification, pixels.")
    verify_min_inliers: int = Field(15, ge=5, description="Minimum verified matches for an image pair to count.")
    verify_min_ransac_trials: int = Field(
        20, ge=1,
        description="Floor of the trials of each two-view RANSAC (F, E and H; COLMAP's default is 100). The trial count a 0.999 confidence needs for the pair's inlier ratio still applies above it: neighbouring frames' pairs are ~99 % inliers, so 100 trials were a fixed 9 ms per pair; 20 take 3.3 ms with the same inliers (docs/sfm.md).",
    )
    pair_prior_max_epipolar_px: float = Field(
        8.0, ge=0.0,
        description="A verified pair of two images with accurate pose priors (position source in PRIOR_CHECK_SOURCES: optitrack) is rejected when its inliers lie a median of more than this from the priors' epipolar lines, pixels (0: off). Catches look-alike views that verify (tall, two rings: one 170-inlier pair across the rings, 20+ px off, deformed the model).",
    )
    init_min_num_inliers: int = Field(50, ge=10, description="Bootstrap: minimum inliers of the initial image pair.")
    init_min_tri_angle_deg: float = Field(
        4.0, gt=0.0, description="Bootstrap from the two UAVs' front images: minimum triangulation angle (10 cm apart at 1 m is ~6 deg)."
    )
    init_auto_min_tri_angle_deg: float = Field(
        12.0, gt=0.0, description="Bootstrap from any pair (no two-UAV front pair): minimum triangulation angle (COLMAP: 16)."
    )
    init_max_attempts: int = Field(
        8, ge=1, description="Bootstrap: two-view estimates tried per registration call while there is no model."
    )
    abs_pose_min_num_inliers: int = Field(20, ge=6, description="Registration: minimum PnP inliers.")
    max_reg_trials: int = Field(4, ge=1, description="Registration attempts of one image before it is reported unregistered.")
    requeue_after_new_images: int = Field(
        10, ge=1, description="Images given up on are tried again once this many more images are registered."
    )
    local_ba_max_refinements: int = Field(
        2, ge=1, le=10,
        description="Live model: rounds of local BA + retriangulation after each registered image (COLMAP: 2).",
    )
    global_ba_max_refinements: int = Field(2, ge=1, description="Live model: rounds of retriangulation + global BA per refinement (COLMAP: 5).")
    global_ba_max_iterations: int = Field(50, ge=5, description="Live model: solver iterations of each global BA.")
    global_ba_max_time_s: float = Field(
        3.0, gt=0.0, description="Live model: solver time cap of each global BA round during capture, seconds."
    )
    final_ba_max_time_s: float = Field(
        30.0, gt=0.0, description="End of capture: solver time cap of each round of the final global BA, seconds."
    )
    register_budget_s: float = Field(
        0.5, gt=0.0,
        description="Owner: time per registration call for images tried before (new images are always tried), seconds.",
    )
    global_refine_growth: float = Field(
        1.5, gt=1.0, description="Small models: global BA during registration each time the model has grown by this factor."
    )
    inline_global_max_images: int = Field(
        40, ge=0, description="Up to this model size the owner runs global BA itself as the model grows; beyond, a refiner process on a snapshot."
    )
    refine_growth_fraction: float = Field(
        0.05, gt=0.0,
        description="Beyond inline_global_max_images: a global BA of a snapshot (refiner process) each time the model grew by this fraction.",
    )
    global_refine_min_new_images: int = Field(
        5, ge=1, description="A snapshot global BA waits until at least this many images were registered since the last one."
    )
    idle_merge_s: float = Field(5.0, gt=0.0, description="Merge when no image has arrived for this long.")
    min_merge_images: int = Field(
        8, ge=1, description="A section change with fewer new images than this waits for the next trigger (two UAVs change section together)."
    )
    merge_every_images: int = Field(
        45, ge=2, description="Replays without sections (image folders): a section every this many images (paper: ~45)."
    )
    merge_timeout_s: float = Field(300.0, gt=0.0, description="A merge waiting longer than this for its images fails with an error.")
    max_pending_frames: int = Field(512, ge=8, description="Bound of frames in flight in the pipeline (submit waits when full).")
    job_retries: int = Field(2, ge=0, description="Times a job is resubmitted after its worker process died.")
    use_pose_priors: bool = Field(True, description="Use UAV positions as pose priors (metric, world-frame model).")
    prior_std_m: float | Literal["auto"] = Field(
        "auto",
        description="Standard deviation of the position priors, metres (bundle adjustment's weight; 3x it is the alignment's inlier threshold); auto: the weight per position source, 0.01 m for optitrack, 0.1 m for loco and unknown sources, and 0.1 m for the alignment.",
    )
    break_min_registered_ratio: float = Field(
        0.34, ge=0.0, le=1.0,
        description="The model counts as broken when fewer of the ingested images are registered (two UAVs starting apart register ~half early on).",
    )
    resolve_stall_images: int = Field(
        4, ge=0,
        description="The model also counts as broken when this many images were added since it last registered one (and since the last re-solve) and none of them registered: a live model that cannot extend (e.g. built from the other UAV's side) is re-solved at once; 0: off.",
    )
    break_max_prior_error_m: float | Literal["auto"] = Field(
        "auto",
        description="The model counts as broken when the median camera-to-prior distance exceeds this, metres; auto: by the position sources of the images (optitrack 0.05, any other 0.5; n3dr.nearrt.config.BREAK_PRIOR_ERROR_AUTO_M).",
    )
    resolve_min_fraction_off_priors: float = Field(
        0.5, gt=0.0, le=1.0,
        description="A re-solve that fits the priors replaces a live model that is off them (median camera-to-prior distance above break_max_prior_error_m at the last merge) when it registered at least this fraction of the live model's images (otherwise: at least as many); the rest register into it again. Session 26: broken static models 0.12-0.26 m off their OptiTrack priors were kept for the whole mission because each re-solve registered 1-6 images fewer.",
    )
    camera_model: Literal["SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "OPENCV"] = Field(
        "PINHOLE", description="COLMAP camera model for cameras with known intrinsics."
    )
    refine_known_intrinsics: bool = Field(False, description="Let bundle adjustment refine known (calibrated) intrinsics.")
    preprocess: PreprocessConfig = Field(default_factory=PreprocessConfig, description="Image preprocessing chain.")
    object_roi: bool = Field(
        True,
        description="With an object volume and camera pose priors: rank features by the object's projected box (ROI) and export the object's tracks.",
    )
    roi_margin_m: float | Literal["auto"] = Field(
        "auto",
        description="The object box is grown by this before projection (pose-prior uncertainty), metres; auto: by the frame's position source (optitrack 0.015, any other 0.05; n3dr.nearrt.config.ROI_MARGIN_AUTO_M).",
    )
    roi_margin_px: float = Field(6.0, ge=0.0, description="The projected ROI is grown by this many pixels.")
    roi_outside_fraction: float = Field(
        0.3, ge=0.0, le=1.0,
        description="Share of max_num_features reserved for features outside the ROI: the background ties the rings and the two UAVs' tracks together (bench_scan, tall, 2 rings: the model broke at 0.1, 98.8 % of the cloud within 1 cm at 0.3; printed: 4483 points within 1 cm at 0.3, 5113 at 0.1).",
    )
    roi_contrast_threshold: float = Field(
        0.01, gt=0.0, description="OpenCV SIFT contrast threshold inside the ROI (outside: sift_contrast_threshold)."
    )
    object_track_min_inside: int = Field(
        2, ge=1, description="A 3D point is the object's when at least this many of its observations lie inside their ROIs..."
    )
    object_track_min_inside_fraction: float = Field(
        0.5, ge=0.0, le=1.0, description="...and at least this share of them (points.ply of a merge holds only those)."
    )
    object_crop_margin_m: float = Field(
        0.10, ge=0.0,
        description="With object_roi and an object volume: points.ply keeps the points inside the volume grown by this, metres (Loco priors are biased by up to ~0.1 m).",
    )

    def roi_margin_for(self, source: str | None) -> float:
        """The ROI's box margin, metres, for a frame whose position prior came from ``source``."""
        if self.roi_margin_m != "auto":
            return float(self.roi_margin_m)
        return ROI_MARGIN_AUTO_M.get(source or "", ROI_MARGIN_DEFAULT_M)

    def prior_std_for(self, source: str | None) -> float:
        """The standard deviation, metres, of a position prior that came from ``source``."""
        if self.prior_std_m != "auto":
            return float(self.prior_std_m)
        return PRIOR_STD_AUTO_M.get(source or "", PRIOR_STD_DEFAULT_M)

    def alignment_std_m(self) -> float:
        """The prior standard deviation, metres, that sets the Sim3 alignment's inlier threshold (3 σ).

        The generic :data:`PRIOR_STD_DEFAULT_M` under ``auto`` whatever the sources: with
        OptiTrack's 1 cm (a 3 cm threshold) the live model of bench_scan's two-ring ``tall``
        capture came out 0.15 m off its priors when the rings' tracks closed (174 → 199
        images) and was re-solved from scratch (8.5 minutes), where 0.3 m kept it within 1 mm.
        """
        return float(self.prior_std_m) if self.prior_std_m != "auto" else PRIOR_STD_DEFAULT_M

    def break_prior_error_for(self, sources: set[str | None]) -> float:
        """The broken-model threshold, metres, for a model whose priors came from ``sources`` (the loosest wins)."""
        if self.break_max_prior_error_m != "auto":
            return float(self.break_max_prior_error_m)
        if not sources:
            return BREAK_PRIOR_ERROR_DEFAULT_M
        return max(BREAK_PRIOR_ERROR_AUTO_M.get(s or "", BREAK_PRIOR_ERROR_DEFAULT_M) for s in sources)
