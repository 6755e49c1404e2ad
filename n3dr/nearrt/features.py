"""Worker jobs of the near-RT SfM: feature extraction and pairwise matching.

Run in the pool's processes (``num_threads=1`` everywhere). :func:`extract_features`
decodes, rejects bad images, applies the preprocessing chain and runs SIFT (OpenCV's,
converted to COLMAP's conventions, or pycolmap's) into a ``.npz``; :func:`match_image`
matches a new image against chosen earlier ones (numpy matcher of
:mod:`~n3dr.nearrt.matching`) and verifies each pair with pycolmap's two-view geometry.
Neither raises on bad input: problems come back in the result.
"""

from __future__ import annotations

import hashlib
import os
import pickle
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pycolmap

from n3dr.errors import InputError
from n3dr.nearrt.colmap import camera_from_spec
from n3dr.nearrt.config import PreprocessConfig
from n3dr.nearrt.jobs import ExtractJob, FeatureResult, MatchJob, MatchResult
from n3dr.nearrt.matching import match_descriptors
from n3dr.nearrt.preprocess import apply_chain, foreground_mask, image_quality_problem, to_gray
from n3dr.nearrt.roi import in_mask, roi_mask, select_features

_EXTRACTORS: dict[tuple[Any, ...], Any] = {}


def _extractor(max_image_size_px: int, max_num_features: int, first_octave: int, peak_threshold: float) -> Any:
    key = (max_image_size_px, max_num_features, first_octave, peak_threshold)
    ex = _EXTRACTORS.get(key)
    if ex is None:
        opts = pycolmap.FeatureExtractionOptions()
        opts.num_threads = 1
        opts.use_gpu = False
        opts.max_image_size = int(max_image_size_px)
        opts.sift.max_num_features = int(max_num_features)
        opts.sift.first_octave = int(first_octave)
        opts.sift.peak_threshold = float(peak_threshold)
        ex = pycolmap.FeatureExtractor.create(opts, pycolmap.Device.cpu)
        _EXTRACTORS[key] = ex
    return ex


_CV_SIFT: dict[tuple[int, float], Any] = {}


def opencv_sift(gray: np.ndarray, max_image_size_px: int, max_num_features: int, contrast_threshold: float) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV SIFT on a uint8 (H, W) image → COLMAP-style keypoints (N, 4) and descriptors (N, 128) uint8.

    Keypoints are ``x, y, scale, orientation_rad`` with COLMAP's pixel convention (the
    centre of the top-left pixel is (0.5, 0.5)); descriptors are RootSIFT (L1, square
    root) quantised like COLMAP's (x512, clipped to 255), the strongest
    ``max_num_features`` by DoG response. ~6x faster than pycolmap's CPU SIFT on 324x244
    frames (35 vs 200 ms) for the same 1024 features.
    """
    key = (int(max_num_features), float(contrast_threshold))
    sift = _CV_SIFT.get(key)
    if sift is None:
        cv2.setNumThreads(1)
        sift = cv2.SIFT_create(nfeatures=int(max_num_features), contrastThreshold=float(contrast_threshold))
        _CV_SIFT[key] = sift
    h, w = gray.shape[:2]
    scale = 1.0
    if max(h, w) > max_image_size_px:
        scale = max(h, w) / float(max_image_size_px)
        gray = cv2.resize(gray, (round(w / scale), round(h / scale)), interpolation=cv2.INTER_AREA)
    kps, desc = sift.detectAndCompute(gray, None)
    if not kps or desc is None:
        return np.zeros((0, 4), np.float32), np.zeros((0, 128), np.uint8)
    kps, desc = kps[:max_num_features], desc[:max_num_features]
    kpm = np.array([(k.pt[0], k.pt[1], k.size / 2.0, np.deg2rad(k.angle)) for k in kps], dtype=np.float32)
    kpm[:, :3] *= scale
    kpm[:, :2] += 0.5 * scale
    return np.ascontiguousarray(kpm), _rootsift_u8(desc)


def _cv_sift(nfeatures: int, contrast_threshold: float) -> Any:
    key = (int(nfeatures), float(contrast_threshold))
    sift = _CV_SIFT.get(key)
    if sift is None:
        cv2.setNumThreads(1)
        sift = cv2.SIFT_create(nfeatures=int(nfeatures), contrastThreshold=float(contrast_threshold))
        _CV_SIFT[key] = sift
    return sift


def opencv_sift_focused(gray: np.ndarray, focus: np.ndarray, max_image_size_px: int, max_num_features: int,
                        contrast_threshold: float, focus_contrast_threshold: float,
                        outside_fraction: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`opencv_sift` with the budget spent on the ``focus`` (H, W) bool mask first.

    Every DoG extremum is detected (``focus_contrast_threshold`` inside the mask,
    ``contrast_threshold`` outside); :func:`~n3dr.nearrt.roi.select_features` keeps
    ``max_num_features`` by response, the mask first with ``outside_fraction`` of the budget
    reserved outside; only those get descriptors. Returns keypoints (N, 4), descriptors
    (N, 128) and ``inside`` (N,) bool.
    """
    h, w = gray.shape[:2]
    scale = 1.0
    g = gray
    if max(h, w) > max_image_size_px:
        scale = max(h, w) / float(max_image_size_px)
        g = cv2.resize(gray, (round(w / scale), round(h / scale)), interpolation=cv2.INTER_AREA)
    sift = _cv_sift(0, min(contrast_threshold, focus_contrast_threshold))
    kps = sift.detect(g, None)
    empty = np.zeros((0, 4), np.float32), np.zeros((0, 128), np.uint8), np.zeros(0, bool)
    if not kps:
        return empty
    pts = np.array([k.pt for k in kps], np.float64)
    resp = np.array([k.response for k in kps], np.float64)
    inside = in_mask((pts + 0.5) * scale - 0.5, focus)
    # OpenCV keeps an extremum when 3 * response >= its contrast threshold (3 layers per octave)
    cand = np.flatnonzero(inside | (3.0 * resp >= contrast_threshold))
    sel = cand[select_features(resp[cand], inside[cand], max_num_features, outside_fraction)]
    kps_sel, desc = sift.compute(g, [kps[i] for i in sel])
    if not kps_sel or desc is None:
        return empty
    kpm = np.array([(k.pt[0], k.pt[1], k.size / 2.0, np.deg2rad(k.angle)) for k in kps_sel], dtype=np.float32)
    kpm[:, :3] *= scale
    kpm[:, :2] += 0.5 * scale
    inside_sel = in_mask(kpm[:, :2].astype(np.float64) - 0.5, focus)
    return np.ascontiguousarray(kpm), _rootsift_u8(desc), inside_sel


def _rootsift_u8(desc: np.ndarray) -> np.ndarray:
    d = desc.astype(np.float32)
    d /= np.maximum(d.sum(axis=1, keepdims=True), 1e-12)
    return np.ascontiguousarray(np.minimum(np.rint(512.0 * np.sqrt(d)), 255.0).astype(np.uint8))


def read_image_file(path: str | os.PathLike[str]) -> np.ndarray:
    """Decode an image file to uint8 (H, W) or (H, W, 3) BGR; :class:`InputError` if unreadable."""
    p = Path(path)
    try:
        data = np.fromfile(p, dtype=np.uint8)
    except OSError as e:
        raise InputError(f"cannot read {p}: {e.strerror or e}") from None
    img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if img is None:
        raise InputError(f"{p.name} is not a readable image")
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    if img.ndim == 3 and img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2BGR)
    if img.dtype != np.uint8 or img.ndim not in (2, 3):
        raise InputError(f"{p.name}: unsupported pixel format {img.dtype} {img.shape}")
    return img


def extract_features(job: ExtractJob) -> FeatureResult:
    """Worker job: decode, reject bad images, preprocess, SIFT; features go to ``job.feature_path``.

    Never raises on bad input: the reason comes back in ``FeatureResult.skip_reason``.
    """
    t0 = time.perf_counter()
    s = job.settings

    def skipped(reason: str, w: int = 0, h: int = 0, digest: str = "") -> FeatureResult:
        return FeatureResult(job.key, None, 0, w, h, digest, reason, time.perf_counter() - t0)

    try:
        img = read_image_file(job.image_path)
    except InputError as e:
        return skipped(f"unreadable: {e.message}")
    h, w = img.shape[:2]
    digest = hashlib.blake2b(img.tobytes(), digest_size=16).hexdigest() + f"-{w}x{h}"
    if min(h, w) < 16:
        return skipped(f"image too small ({w}x{h})", w, h, digest)
    problem = image_quality_problem(to_gray(img), blank_std_max=s.blank_std_max, black_mean_max=s.black_mean_max)
    if problem:
        return skipped(problem, w, h, digest)
    pcfg = PreprocessConfig(**s.preprocess)
    focus = None
    if job.roi_px is not None:
        # The object's ROI known: the background removal (when in the chain) marks the
        # foreground inside it, which ranks the features instead of blanking pixels (blanked
        # areas make edges SIFT would detect, and registration needs some background).
        if "background" in pcfg.steps:
            focus = foreground_mask(img, pcfg.background_threshold, job.roi_px)
        else:
            focus = roi_mask(job.roi_px, w, h)
    pre = apply_chain(img, pcfg, skip=("background",) if focus is not None else ())
    gray = np.ascontiguousarray(to_gray(pre))
    inside = None
    if s.backend == "opencv" and focus is not None:
        kpm, d, inside = opencv_sift_focused(
            gray, focus, s.max_image_size_px, s.max_num_features, s.contrast_threshold,
            s.roi_contrast_threshold, s.roi_outside_fraction,
        )
    elif s.backend == "opencv":
        kpm, d = opencv_sift(gray, s.max_image_size_px, s.max_num_features, s.contrast_threshold)
    else:
        ex = _extractor(s.max_image_size_px, s.max_num_features, s.first_octave, s.peak_threshold)
        kp, desc = ex.extract_from_uint8_array(gray)
        kpm = np.ascontiguousarray(pycolmap.keypoints_to_matrix(kp), dtype=np.float32)
        d = np.ascontiguousarray(desc.data, dtype=np.uint8)
    if focus is not None and inside is None:
        inside = in_mask(kpm[:, :2].astype(np.float64) - 0.5, focus)
        if len(kpm) > s.max_num_features:  # the ROI first, by scale (as COLMAP ranks)
            keep = select_features(kpm[:, 2], inside, s.max_num_features, s.roi_outside_fraction)
            kpm, d, inside = np.ascontiguousarray(kpm[keep]), np.ascontiguousarray(d[keep]), inside[keep]
    if len(kpm) > s.max_num_features:
        # SIFT's own limit is not applied on this path (2393 features seen on 324x244
        # frames with a 1024 limit): keep the largest-scale ones, as COLMAP does.
        keep = np.sort(np.argsort(-kpm[:, 2], kind="stable")[: s.max_num_features])
        kpm, d = np.ascontiguousarray(kpm[keep]), np.ascontiguousarray(d[keep])
    if len(kpm) < s.min_features:
        return skipped(f"featureless: {len(kpm)} SIFT features < {s.min_features}", w, h, digest)
    out = Path(job.feature_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp.npz")
    extra = {} if inside is None else {"in_roi": inside}
    np.savez(tmp, keypoints=kpm, descriptors=d, size=np.array([w, h]), **extra)
    os.replace(tmp, out)
    n_in = -1 if inside is None else int(inside.sum())
    return FeatureResult(job.key, str(out), len(kpm), w, h, digest, None, time.perf_counter() - t0, n_in)


def load_features(path: str) -> tuple[np.ndarray, np.ndarray]:
    with np.load(path) as z:
        return np.ascontiguousarray(z["keypoints"]), np.ascontiguousarray(z["descriptors"])


def load_in_roi(path: str) -> np.ndarray | None:
    """The per-keypoint "inside the object's ROI" flags (N,) of a features file, or None (no ROI)."""
    with np.load(path) as z:
        return np.asarray(z["in_roi"], bool) if "in_roi" in z.files else None



def prior_epipolar_error_px(T_world_cam1: np.ndarray, T_world_cam2: np.ndarray, cam1: Any, cam2: Any,
                            xy1: np.ndarray, xy2: np.ndarray, matches: np.ndarray) -> float:
    """Median distance, pixels, of matched keypoints to the epipolar lines of two camera pose priors.

    ``T_world_cam*`` (4, 4) OpenCV camera → world; ``cam*`` pycolmap cameras (pinhole part
    used); ``xy*`` (N*, 2) keypoints in COLMAP's convention (pixel centres at +0.5);
    ``matches`` (M, 2) indices. A correct pair sits within the priors' error (OptiTrack: ~1 cm
    → ~2–3 px at 0.7 m); a false one (a look-alike view) tens of pixels off.
    """
    if len(matches) == 0:
        return float("inf")
    T21 = np.linalg.inv(T_world_cam2) @ T_world_cam1  # cam1 → cam2
    R, t = T21[:3, :3], T21[:3, 3]
    if np.linalg.norm(t) < 1e-6:
        return 0.0  # no baseline: any correspondence is consistent
    tx = np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])
    K1, K2 = np.asarray(cam1.calibration_matrix()), np.asarray(cam2.calibration_matrix())
    F = np.linalg.inv(K2).T @ tx @ R @ np.linalg.inv(K1)
    m = np.asarray(matches, np.int64)
    x1 = np.column_stack([xy1[m[:, 0]] - 0.5, np.ones(len(m))])
    x2 = np.column_stack([xy2[m[:, 1]] - 0.5, np.ones(len(m))])
    lines = x1 @ F.T
    d = np.abs(np.sum(lines * x2, axis=1)) / np.maximum(np.hypot(lines[:, 0], lines[:, 1]), 1e-12)
    return float(np.median(d))


def match_image(job: MatchJob) -> MatchResult:
    """Worker job: match the new image against ``job.others`` and verify each pair.

    Writes ``[(other_key, new_key, matches (M, 2) uint32, TwoViewGeometry), ...]`` to
    ``job.out_path`` (pickle); only pairs with at least ``min_inliers`` verified matches.
    """
    t0 = time.perf_counter()
    kp_new, d_new = load_features(job.feature_path)
    cam_new = camera_from_spec(job.camera)
    tvo = pycolmap.TwoViewGeometryOptions()
    tvo.min_num_inliers = int(job.settings.min_inliers)
    tvo.ransac.max_error = float(job.settings.max_error_px)
    tvo.ransac.min_num_trials = int(job.settings.min_ransac_trials)
    pairs: list[tuple[str, str, np.ndarray, Any]] = []
    rejected = 0
    check = job.settings.prior_max_epipolar_px > 0 and job.prior_T is not None
    for n_other, (other_key, other_path, other_cam) in enumerate(job.others):
        try:
            kp_o, d_o = load_features(other_path)
        except (OSError, ValueError, KeyError):
            continue
        matches = match_descriptors(d_o, d_new)
        if len(matches) < job.settings.min_inliers:
            continue
        cam_o = camera_from_spec(other_cam)
        tvg = pycolmap.estimate_two_view_geometry(
            cam_o, kp_o[:, :2].astype(np.float64), cam_new, kp_new[:, :2].astype(np.float64),
            np.ascontiguousarray(matches, dtype=np.uint32), tvo,
        )
        if len(tvg.inlier_matches) < job.settings.min_inliers:
            continue
        other_T = job.other_prior_T[n_other] if check and n_other < len(job.other_prior_T) else None
        if other_T is not None:
            err = prior_epipolar_error_px(
                np.asarray(other_T, float).reshape(4, 4), np.asarray(job.prior_T, float).reshape(4, 4),
                cam_o, cam_new, kp_o[:, :2], kp_new[:, :2], np.asarray(tvg.inlier_matches),
            )
            if err > job.settings.prior_max_epipolar_px:
                rejected += 1
                continue
        pairs.append((other_key, job.key, np.asarray(matches, dtype=np.uint32), tvg))
    out = Path(job.out_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    with open(tmp, "wb") as f:
        pickle.dump(pairs, f, protocol=pickle.HIGHEST_PROTOCOL)
    os.replace(tmp, out)
    return MatchResult(job.key, str(out), len(job.others), len(pairs), time.perf_counter() - t0, rejected)
