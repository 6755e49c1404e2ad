"""The experiment's exhaustive capture pool (the paper's Section V-A protocol).

One dense capture per object, rendered offline in the virtual lab
(:func:`n3dr.sim.dataset.render_orbit_capture`: the planned orbit's rings, two UAVs at their
Δz-separated altitudes, the chosen positioning noise and camera mode), then described once:

* SIFT features of every image (:func:`n3dr.nearrt.features.extract_features`, the near-RT
  workers' job) and verified matches of every image against the pool images nearest a set of
  azimuth offsets on its own ring (4° … 35°, both sides) and on the other rings and UAV, the
  baselines any subsample needs (:func:`n3dr.nearrt.features.match_image`);
* an index ``pool.json``: per image its key, UAV, ring, azimuth about the object, the estimated
  (positioning) pose and the camera pose it implies, the true camera pose, and its features file.

Every strategy then *subsamples* this pool, so all cells see the same images, features and
matches and differ only in which viewpoints they pick. Building is deterministic (seeded) and
idempotent: a complete pool (``pool.json`` written last) is reused as it is.
"""

from __future__ import annotations

import hashlib
import json
import math
import pickle
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from n3dr.errors import InputError

__all__ = ["Pool", "PoolImage", "PoolSpec", "ensure_pool", "load_pool"]


@dataclass(frozen=True)
class PoolSpec:
    """What the pool is rendered from (everything that changes its images)."""

    scene: str = "printed"
    images_per_uav: int = 96
    positioning: str = "loco"
    camera_mode: str = "bw"
    width_px: int = 324
    height_px: int = 244
    seed: int = 0
    match_offsets_deg: tuple[float, ...] = (4.0, 8.0, 12.0, 18.0, 25.0, 35.0)
    """``offsets``: each image is matched against the image nearest each of these azimuth offsets
    (both sides) on its own ring, and nearest 0 and ± the first two on every other ring and UAV.
    ``window``: against every image within the largest offset on its own ring and within the
    second one on the other rings and UAV (each grown by half the pool's azimuth step). Either
    gives the baselines a sparse subsample needs (a pool matched only to its nearest neighbours
    would leave an evenly spaced subsample with no matched pair)."""
    match_rule: str = "window"
    """``window`` (every pair up to the offsets) or ``offsets`` (the nearest image at each offset;
    the first reduced runs: an evenly spaced subsample whose spacing fell between two offsets lost
    most of its pairs)."""
    top_ring: str = "off"
    """``mission.top_ring`` of the pool's orbit: ``off`` (the paper's level circles, and every pool
    before the product's orbit gained its top ring) or ``auto`` / ``on`` (the product's orbit)."""

    def key(self) -> str:
        d = dict(self.__dict__)
        if d["top_ring"] == "off":  # pools rendered before the field existed keep their keys
            del d["top_ring"]
        blob = json.dumps(d, sort_keys=True).encode()
        return f"{self.scene}-{hashlib.sha1(blob).hexdigest()[:10]}"


@dataclass(frozen=True)
class PoolImage:
    key: str
    """Image name, relative to the session's images/ folder (POSIX)."""
    uav: int
    ring: int
    order: int
    """Capture order within its UAV (0, 1, …)."""
    azimuth_rad: float
    """Azimuth of the camera about the object centre, [0, 2π)."""
    position_m: tuple[float, float, float]
    """Estimated (positioning) UAV position: the pose prior."""
    yaw_rad: float
    T_world_cam_uav: np.ndarray
    """(4, 4) camera pose from the estimated UAV pose and the camera mount (OpenCV)."""
    T_world_cam_true: np.ndarray
    features: str
    """Path of the features .npz (absolute)."""


@dataclass
class Pool:
    spec: PoolSpec
    root: Path
    session: Path
    images: list[PoolImage]
    camera: Any
    """:class:`~n3dr.geometry.CameraIntrinsics` of every image."""
    orbit: Any
    """:class:`~n3dr.planning.orbit.OrbitPlan` the pool was flown on."""
    object_box_m: tuple[np.ndarray, np.ndarray]
    """(min (3,), max (3,)) of the true object box."""

    @property
    def truth_points_path(self) -> Path:
        return self.session / "truth" / "object.ply"

    @property
    def matches_path(self) -> Path:
        return self.root / "matches.pkl"

    def load_matches(self) -> dict[tuple[str, str], tuple[np.ndarray, Any]]:
        """``{(key_a, key_b): (inlier matches (M, 2) uint32 into a's and b's keypoints, TwoViewGeometry)}``."""
        with open(self.matches_path, "rb") as f:
            return pickle.load(f)


def match_partners(images: list[PoolImage], i: int, spec: PoolSpec) -> list[int]:
    """Indices of the pool images that image ``i`` is matched against (see ``match_offsets_deg``, ``match_rule``)."""
    im = images[i]
    groups: dict[tuple[int, int], list[int]] = {}
    for j, o in enumerate(images):
        if j != i:
            groups.setdefault((o.uav, o.ring), []).append(j)
    out: list[int] = []
    if spec.match_rule == "window":
        half_step = math.pi / max(len(groups.get((im.uav, im.ring), [])) + 1, 1)
        for g, idx in groups.items():
            own = g == (im.uav, im.ring)
            limit = math.radians(max(spec.match_offsets_deg) if own else max(spec.match_offsets_deg[:2])) + half_step
            for j in idx:
                if abs((images[j].azimuth_rad - im.azimuth_rad + math.pi) % (2 * math.pi) - math.pi) <= limit:
                    out.append(j)
        return out
    if spec.match_rule != "offsets":
        raise InputError(f"pool.match_rule must be window or offsets, not {spec.match_rule!r}")
    for g, idx in groups.items():
        own = g == (im.uav, im.ring)
        offs = spec.match_offsets_deg if own else (0.0, *spec.match_offsets_deg[:2])
        az = np.array([images[j].azimuth_rad for j in idx])
        for off in offs:
            for sign in ((1, -1) if off > 0 else (1,)):
                target = im.azimuth_rad + sign * math.radians(off)
                d = np.abs((az - target + math.pi) % (2 * math.pi) - math.pi)
                j = idx[int(np.argmin(d))]
                if j not in out:
                    out.append(j)
    return out


def _azimuth(p: np.ndarray, c: np.ndarray) -> float:
    return float(math.atan2(p[1] - c[1], p[0] - c[0]) % (2 * math.pi))


def build_pool(root: Path, spec: PoolSpec, *, progress=None) -> Pool:
    """Render, describe and match the pool into ``root`` (see the module doc)."""
    from n3dr.config import load_config
    from n3dr.geometry import body_to_camera_mount, pose_from_position_yaw
    from n3dr.nearrt.features import extract_features, match_image
    from n3dr.nearrt.jobs import CameraSpec, ExtractJob, FeatureSettings, MatchJob, MatchSettings
    from n3dr.session import Session, atomic_write_json
    from n3dr.sim.dataset import render_orbit_capture

    root.mkdir(parents=True, exist_ok=True)
    cfg = load_config("sim")
    cfg = cfg.model_copy(update={"mission": cfg.mission.model_copy(update={"top_ring": spec.top_ring})})
    session_dir = root / "session"
    if session_dir.exists():
        import shutil

        shutil.rmtree(session_dir)  # an unfinished render: start it over
    if progress:
        progress(f"pool {spec.scene}: rendering {2 * spec.images_per_uav} images")
    render_orbit_capture(session_dir, scene=spec.scene, n_images=2 * spec.images_per_uav, n_uavs=2,
                         width_px=spec.width_px, height_px=spec.height_px, camera_mode=spec.camera_mode,
                         positioning=spec.positioning, seed=spec.seed, config=cfg)
    sess = Session.open(session_dir)
    recs, _ = sess.read_frames()
    truth = {}
    with open(session_dir / "truth" / "frames.jsonl") as f:
        for line in f:
            d = json.loads(line)
            truth[d["file"]] = d
    orbit = json.loads((session_dir / "orbit.json").read_text())
    scene = json.loads((session_dir / "truth" / "scene.json").read_text())
    center = np.asarray(scene["object_center_m"], float)
    mount = body_to_camera_mount(float(cfg.mission.camera.mount_pitch_down_rad))
    sfm = cfg.sfm
    fs = FeatureSettings(preprocess=sfm.preprocess.model_dump(mode="json"), max_image_size_px=sfm.max_image_size_px,
                         max_num_features=sfm.max_num_features, first_octave=sfm.sift_first_octave,
                         peak_threshold=sfm.sift_peak_threshold, min_features=sfm.min_features,
                         blank_std_max=sfm.blank_std_max, black_mean_max=sfm.black_mean_max,
                         backend=sfm.sift_backend, contrast_threshold=sfm.sift_contrast_threshold)
    feat_dir = root / "features"
    feat_dir.mkdir(exist_ok=True)
    if progress:
        progress(f"pool {spec.scene}: SIFT on {len(recs)} images")
    images: list[PoolImage] = []
    order = {0: 0, 1: 0}
    for r in sorted(recs, key=lambda r: (r.t_capture, r.uav, r.index)):
        key = sess.resolve(r.file).relative_to(sess.images_dir.resolve()).as_posix()
        fp = feat_dir / (key.replace("/", "_") + ".npz")
        res = extract_features(ExtractJob(key, str(sess.resolve(r.file)), str(fp), fs))
        if res.feature_path is None:
            continue
        pos = np.asarray(r.pose.position_m, float)
        T_uav = pose_from_position_yaw(pos, float(r.pose.yaw_rad)) @ mount
        t = truth[r.file]
        images.append(PoolImage(key, r.uav, int(t.get("ring", 0)), order[r.uav], _azimuth(np.asarray(t["position_m"]), center),
                                tuple(float(v) for v in pos), float(r.pose.yaw_rad), T_uav, np.asarray(t["T_world_cam"], float),
                                str(fp)))
        order[r.uav] += 1
    K = recs[0].camera
    spec_cam = CameraSpec.from_intrinsics(K)
    if progress:
        progress(f"pool {spec.scene}: matching {len(images)} images ({spec.match_rule}, offsets {spec.match_offsets_deg}°)")
    matches: dict[tuple[str, str], tuple[np.ndarray, Any]] = {}
    ms = MatchSettings(sfm.verify_max_error_px, sfm.verify_min_inliers)
    for i, im in enumerate(images):
        others = tuple((images[j].key, images[j].features, spec_cam) for j in match_partners(images, i, spec)
                       if (images[j].key, im.key) not in matches and (im.key, images[j].key) not in matches)
        if not others:
            continue
        out = root / "match_tmp.pkl"
        match_image(MatchJob(im.key, im.features, spec_cam, others, str(out), ms))
        with open(out, "rb") as f:
            for k_other, k_new, m, tvg in pickle.load(f):
                matches[(k_other, k_new)] = (np.asarray(m, np.uint32), tvg)
        out.unlink()
    with open(root / "matches.pkl.tmp", "wb") as f:
        pickle.dump(matches, f, protocol=pickle.HIGHEST_PROTOCOL)
    (root / "matches.pkl.tmp").replace(root / "matches.pkl")
    atomic_write_json(root / "pool.json", {
        "spec": spec.__dict__, "camera": K.to_dict(), "orbit": orbit, "object_bbox_m": scene["object_bbox_m"],
        "object_center_m": scene["object_center_m"], "n_matched_pairs": len(matches),
        "images": [{"key": im.key, "uav": im.uav, "ring": im.ring, "order": im.order, "azimuth_rad": im.azimuth_rad,
                    "position_m": list(im.position_m), "yaw_rad": im.yaw_rad, "T_world_cam_uav": im.T_world_cam_uav.tolist(),
                    "T_world_cam_true": im.T_world_cam_true.tolist(), "features": Path(im.features).name} for im in images],
    })
    return load_pool(root)


def load_pool(root: Path) -> Pool:
    """Read a complete pool (``pool.json``) from ``root``."""
    from n3dr.geometry import CameraIntrinsics
    from n3dr.planning.orbit import OrbitPlan

    p = root / "pool.json"
    if not p.exists():
        raise InputError(f"{root} holds no complete capture pool (pool.json missing)")
    d = json.loads(p.read_text())
    images = [PoolImage(e["key"], int(e["uav"]), int(e["ring"]), int(e["order"]), float(e["azimuth_rad"]),
                        tuple(e["position_m"]), float(e["yaw_rad"]), np.asarray(e["T_world_cam_uav"]),
                        np.asarray(e["T_world_cam_true"]), str(root / "features" / e["features"])) for e in d["images"]]
    bbox = np.asarray(d["object_bbox_m"], float)
    spec = PoolSpec(**{"match_rule": "offsets", **d["spec"], "match_offsets_deg": tuple(d["spec"]["match_offsets_deg"])})
    return Pool(spec, root, root / "session", images, CameraIntrinsics.from_dict(d["camera"]),
                OrbitPlan.from_dict(d["orbit"]), (bbox[0], bbox[1]))


def ensure_pool(pools_dir: Path, spec: PoolSpec, *, progress=None) -> Pool:
    """The pool for ``spec`` under ``pools_dir/<spec.key()>``, built when missing (a file lock keeps
    concurrent workers from building it twice)."""
    import fcntl

    root = Path(pools_dir) / spec.key()
    if (root / "pool.json").exists():
        return load_pool(root)
    root.mkdir(parents=True, exist_ok=True)
    with open(root / ".lock", "w") as lk:
        fcntl.flock(lk, fcntl.LOCK_EX)
        if (root / "pool.json").exists():
            return load_pool(root)
        return build_pool(root, spec, progress=progress)
