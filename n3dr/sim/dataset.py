"""Offline datasets rendered from the virtual lab's scenes (no sockets, no flight).

* :func:`render_orbit_capture` — a simulated ``n3dr fly`` capture as a session folder.
* :func:`render_nerf_dataset` — a nerfstudio-style dataset with held-out test views and masks.

From the shell::

    python -m n3dr.sim.dataset capture OUT_DIR [--scene printed] [--n-images 250] ...
    python -m n3dr.sim.dataset nerf OUT_DIR [--n-train 100] [--n-test 10] ...
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

from n3dr.geometry import (
    CameraIntrinsics,
    body_to_camera_mount,
    look_at_T_world_cam,
    opencv_to_opengl,
    pose_from_position_yaw,
)
from n3dr.sim.camera import Renderer, apply_sensor
from n3dr.sim.estimator import Estimator, EstimatorParams
from n3dr.sim.scenes import SimError, load_scene

T0_EPOCH_S = 1_800_000_000.0
"""Synthetic capture clock of offline datasets (deterministic)."""


def default_intrinsics(width_px: int = 324, height_px: int = 244) -> CameraIntrinsics:
    """The AI-deck HM01B0 model (fx = fy = 183 px at 324 px width), scaled to ``width_px``."""
    f = 183.0 * width_px / 324.0
    return CameraIntrinsics(int(width_px), int(height_px), f, f, width_px / 2.0, height_px / 2.0)


def _to_bgr_or_grey(img: np.ndarray) -> np.ndarray:
    return img[..., ::-1].copy() if img.ndim == 3 else img


def _section_of(position_m: np.ndarray, center_m: np.ndarray, sections: int) -> int:
    ang = math.atan2(position_m[1] - center_m[1], position_m[0] - center_m[0]) % (2 * math.pi)
    return int(ang // (2 * math.pi / sections)) % sections


def _nerfstudio_header(K: CameraIntrinsics) -> dict:
    return {
        "camera_model": "OPENCV",
        "fl_x": K.fx, "fl_y": K.fy, "cx": K.cx, "cy": K.cy, "w": K.width, "h": K.height,
        "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0,
    }


def write_object_truth(truth_dir: Path, scene_name: str, *, seed: int = 0, n_points: int = 200_000) -> None:
    """Write ``object.ply`` (dense coloured surface points), ``object_mesh.ply`` and ``scene.json``."""
    import open3d as o3d

    from n3dr.session import atomic_write_json

    sc = load_scene(scene_name, seed)
    truth_dir.mkdir(parents=True, exist_ok=True)
    pts, cols = sc.sample_object_points(n_points, seed=seed)
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    pc.colors = o3d.utility.Vector3dVector(cols)
    o3d.io.write_point_cloud(str(truth_dir / "object.ply"), pc)
    o3d.io.write_triangle_mesh(str(truth_dir / "object_mesh.ply"), sc.object_mesh())
    atomic_write_json(truth_dir / "scene.json", {
        "scene": scene_name,
        "seed": seed,
        "object_center_m": sc.center_m.tolist(),
        "object_bbox_m": sc.object_bbox_m.tolist(),
        "frame": "world, z up, metres; camera poses OpenCV (x right, y down, z forward)",
    })


def measured_object(scene: str, seed: int = 0) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """``(centre, size)`` of a scene's object box, metres: what an operator measures in the lab."""
    sc = load_scene(scene, seed)
    size = sc.object_bbox_m[1] - sc.object_bbox_m[0]
    return tuple(float(v) for v in sc.center_m), tuple(float(v) for v in size)  # type: ignore[return-value]


def render_orbit_capture(out_dir: Path, *, scene: str = "printed", n_images: int = 250,
                         n_uavs: int = 2, radius_m: float | None = None, altitude_m: float | None = None,
                         delta_z_m: float = 0.10, width_px: int = 324, height_px: int = 244, camera_mode: str = "bw",
                         positioning: str = "loco", seed: int = 0, sections: int = 4,
                         camera_rate_hz: float = 5.0, noise_std: float = 2.0, mount_pitch_down_rad: float = 0.0,
                         revolutions: float = 1.0, config=None, measure_object: bool = True,
                         antialias: bool | None = None, optical_blur_sigma_px: float | None = None) -> Path:
    """Render a simulated capture (the static orbit) as an n3dr session folder at ``out_dir``.

    The orbit is :func:`n3dr.planning.orbit.plan_orbit` of the mission — the geometry ``n3dr fly``
    and ``n3dr plan`` use: ``config`` (an :class:`~n3dr.config.N3drConfig`; default: the default
    configuration) with the capture's UAVs, positioning, camera and ``sections`` (= regions);
    ``radius_m`` / ``altitude_m`` fix the radius / first-ring altitude (None: the mission's, auto
    by default). With ``measure_object`` the virtual operator measures the object
    (``mission.object_size_m`` and ``object_centroid_m`` from the scene's box, unless the config
    has them), as in the lab; without it nothing is known and the fallback orbit is flown.
    ``SESSION/orbit.json`` is written before the first image.

    UAV k starts at azimuth ``pi * k`` (the two UAVs opposite each other) and flies
    ``revolutions`` counter-clockwise turns on every ring (lowest first; the shared top ring of
    ``mission.top_ring``: 1/n_uavs of a turn each), yaw locked on the object centre
    (:func:`n3dr.planning.orbit.static_orbit_views`); frames are interleaved in capture order
    (UAV k captures at ``T0 + j/rate + k/(rate*n_uavs)``).

    ``frames.jsonl``: ``pose`` is the *estimated* body pose (positioning noise, source =
    ``positioning``, ``quat_xyzw`` of the level body at the estimated yaw); ``section`` is the UAV's
    angular section in ``[0, sections)`` counter-clockwise from world +x about the object centre;
    ``ring`` its ring. ``truth/frames.jsonl`` has the true ``T_world_cam`` (OpenCV) per frame,
    ``truth/transforms.json`` the true poses in nerfstudio/OpenGL convention (``file_path``
    relative to ``truth/``). The camera is ``T_world_body @ body_to_camera_mount(mount_pitch_down_rad)``
    and forms images like the live lab's (``sim.camera_antialias``, ``sim.optical_blur_sigma_px``,
    or ``antialias`` / ``optical_blur_sigma_px`` here).
    """
    from rich.progress import Progress

    from n3dr.config import load_config
    from n3dr.geometry import R_to_quat_xyzw, rpy_to_R
    from n3dr.planning.orbit import plan_orbit, static_orbit_views, write_orbit_plan
    from n3dr.session import FramePose, JsonlWriter, Session, atomic_write_json

    if n_uavs not in (1, 2):
        raise SimError(f"n_uavs must be 1 or 2, not {n_uavs}")
    if n_images < 1 or sections < 1:
        raise SimError("n_images and sections must be at least 1")
    if camera_mode not in ("bw", "rgb"):
        raise SimError(f"camera_mode must be bw or rgb, not {camera_mode!r}")
    if positioning not in ("loco", "optitrack", "sim"):
        raise SimError(f"positioning must be loco, optitrack or sim, not {positioning!r}")
    out_dir = Path(out_dir)
    sc = load_scene(scene, seed)
    center = sc.center_m
    K = default_intrinsics(width_px, height_px)
    cfg = config if config is not None else load_config()
    m = cfg.mission
    update: dict = {
        "n_uavs": n_uavs, "positioning": positioning, "delta_z_m": delta_z_m, "regions": sections,
        "orbit_center_m": (float(center[0]), float(center[1]), 0.0), "image_budget": max(2, n_images),
        "camera": m.camera.model_copy(update={
            "mode": camera_mode, "width_px": K.width, "height_px": K.height, "fx_px": K.fx, "fy_px": K.fy,
            "cx_px": K.cx, "cy_px": K.cy, "mount_pitch_down_rad": mount_pitch_down_rad}),
    }
    if radius_m is not None:
        update["orbit_radius_m"] = float(radius_m)
    if altitude_m is not None:
        update["altitude_m"] = float(altitude_m)
    if measure_object and m.object_size_m is None:
        c_m, size_m = measured_object(scene, seed)
        update["object_size_m"] = size_m
        if m.object_centroid_m == "auto":
            update["object_centroid_m"] = c_m
    m = m.model_copy(update=update)
    m = type(m).model_validate(m.model_dump())  # re-validate the combination
    sim = cfg.sim.model_copy(update={"scene": scene, "seed": seed})
    aa = sim.camera_antialias if antialias is None else bool(antialias)
    blur = sim.optical_blur_sigma_px if optical_blur_sigma_px is None else float(optical_blur_sigma_px)
    sim = sim.model_copy(update={"camera_antialias": aa, "optical_blur_sigma_px": blur})
    cfg = cfg.model_copy(update={"mission": m, "sim": sim})
    plan = plan_orbit(m)
    views = static_orbit_views(plan, n_uavs, n_images, revolutions=revolutions)

    renderer = Renderer(sc, K, nthreads=0, antialias=aa)
    rng = np.random.default_rng(seed)
    est = [Estimator(EstimatorParams(positioning=positioning), np.random.default_rng([seed, 7, k])) for k in range(n_uavs)]
    T_body_cam = body_to_camera_mount(mount_pitch_down_rad)

    session = Session.create(out_dir.parent, out_dir.name)
    session.write_config(cfg)
    write_orbit_plan(plan, session.path / "orbit.json")
    truth = session.truth_dir
    write_object_truth(truth, scene, seed=seed)
    session.journal_event("sim_capture", scene=scene, n_images=n_images, n_uavs=n_uavs, positioning=positioning,
                          orbit=plan.to_dict())

    dt = 1.0 / camera_rate_hz
    tf = {**_nerfstudio_header(K), "frames": []}
    with JsonlWriter(truth / "frames.jsonl") as truth_frames, Progress(transient=True) as prog:
        task = prog.add_task(f"rendering {n_images} frames", total=n_images)
        last_t = [0.0] * n_uavs
        for v in views:
            k, j = v.uav, v.index
            pos = np.asarray(v.position_m)
            yaw = v.yaw_rad
            T_world_cam = pose_from_position_yaw(pos, yaw) @ T_body_cam
            t_cap = T0_EPOCH_S + j * dt + k * dt / n_uavs
            # run the estimator between captures at 100 Hz so its noise has the right dynamics
            steps = max(1, int(round((t_cap - last_t[k]) * 100))) if last_t[k] else 200
            for _ in range(min(steps, 500)):
                est_pos, est_yaw = est[k].update(0.01, pos, yaw)
            last_t[k] = t_cap
            res = renderer.render(T_world_cam)
            img = apply_sensor(res.rgb, mode=camera_mode, rng=rng, noise_std=noise_std, optical_blur_sigma_px=blur)
            quat = tuple(float(q) for q in R_to_quat_xyzw(rpy_to_R(0.0, 0.0, float(est_yaw))))
            rec = session.add_frame(
                uav=k, image=_to_bgr_or_grey(img), t_capture=t_cap, camera=K,
                pose=FramePose(tuple(float(x) for x in est_pos), float(est_yaw), positioning, quat),
                section=_section_of(pos, center, sections), ring=v.ring,
            )
            truth_frames.append({"uav": k, "index": rec.index, "file": rec.file, "t": t_cap, "ring": v.ring,
                                 "position_m": pos.tolist(), "yaw_rad": yaw, "T_world_cam": T_world_cam.tolist()})
            tf["frames"].append({"file_path": "../" + rec.file, "transform_matrix": opencv_to_opengl(T_world_cam).tolist(),
                                 "uav": k})
            prog.advance(task)
    atomic_write_json(truth / "transforms.json", tf)
    session.journal_event("sim_capture_done", n_frames=n_images)
    session.close()
    return session.path


def _nerf_views(n: int, radius_m: float, alt_range: tuple[float, float], center: np.ndarray, *, offset: float,
                rng: np.random.Generator, rings: int) -> list[np.ndarray]:
    out = []
    lo, hi = alt_range
    for i in range(n):
        ring = i % rings
        frac = (ring + 0.5 + offset * 0.5) / (rings + offset * 0.5) if rings > 1 else 0.5
        z = lo + (hi - lo) * min(1.0, frac)
        az = 2 * math.pi * (i + offset) / n + rng.uniform(-0.01, 0.01)
        r = radius_m * (1 + rng.uniform(-0.03, 0.03))
        eye = np.array([center[0] + r * math.cos(az), center[1] + r * math.sin(az), z])
        out.append(look_at_T_world_cam(eye, center))
    return out


def sky_rgb(dirs_world: np.ndarray) -> np.ndarray:
    """A smooth direction-dependent environment (N, 3) unit world directions → (N, 3) RGB 0..255.

    Brighter and bluer towards the zenith, warmer towards +x, a little green towards +y: low
    frequency only (a degree-2 polynomial of the direction), like a studio backdrop.
    """
    d = np.asarray(dirs_world, np.float32)
    x, y, z = d[:, 0:1], d[:, 1:2], d[:, 2:3]
    rgb = (0.55 + z * np.array([0.10, 0.16, 0.26], np.float32) + x * np.array([0.12, 0.05, -0.06], np.float32)
           + y * np.array([-0.04, 0.08, 0.02], np.float32) + (x * y) * np.array([0.05, -0.04, 0.03], np.float32))
    return np.clip(rgb, 0.0, 1.0) * 255.0


def _render_view(renderer: Renderer, T: np.ndarray, K: CameraIntrinsics, supersample: int,
                 sky: bool) -> tuple[np.ndarray, np.ndarray]:
    """Render ``T`` through ``renderer`` (built for K scaled by ``supersample``) and box-filter it back to K.

    Returns linear RGB (H, W, 3) float32 0..255 and the object coverage (H, W) float32 in [0, 1].
    Pixels that hit nothing get :func:`sky_rgb` when ``sky`` is set (else black).
    """
    res = renderer.render(T)
    rgb = res.rgb
    if sky:
        miss = ~np.isfinite(res.depth_m)
        if miss.any():
            Ks = renderer.intrinsics
            vv, uu = np.nonzero(miss)
            d_cam = np.stack([(uu + 0.5 - Ks.cx) / Ks.fx, (vv + 0.5 - Ks.cy) / Ks.fy, np.ones(uu.shape)], axis=-1)
            d_w = d_cam @ np.asarray(T[:3, :3]).T
            d_w /= np.linalg.norm(d_w, axis=1, keepdims=True)
            rgb = rgb.copy()
            rgb[vv, uu] = sky_rgb(d_w)
    cover = res.object_mask.astype(np.float32)
    s = int(supersample)
    if s > 1:
        H, W = K.height, K.width
        rgb = rgb.reshape(H, s, W, s, 3).mean(axis=(1, 3))
        cover = cover.reshape(H, s, W, s).mean(axis=(1, 3))
    return rgb.astype(np.float32), cover


def nerf_dataset_meta(sc, pose_source: str = "exact") -> dict:
    """The transforms.json ``"n3dr"`` block (architecture interface 6) of a scene's object.

    World frame, metres; ``object_radius_m`` is the bounding sphere of the object's box.
    """
    lo, hi = np.asarray(sc.object_bbox_m[0], float), np.asarray(sc.object_bbox_m[1], float)
    return {"frame": "world", "units": "m", "pose_source": pose_source,
            "object_center_m": [float(v) for v in sc.center_m],
            "object_radius_m": float(0.5 * np.linalg.norm(hi - lo)),
            "object_bbox_m": [lo.tolist(), hi.tolist()]}


def render_nerf_dataset(out_dir: Path, *, scene: str = "printed", n_train: int = 100,
                        n_test: int = 10, width_px: int = 324, height_px: int = 244, camera_mode: str = "rgb",
                        seed: int = 0, radius_m: float = 1.0, altitude_range_m: tuple[float, float] = (0.7, 1.4),
                        noise_std: float = 0.0, environment: str = "room", supersample: int = 1) -> Path:
    """A nerfstudio-style dataset at ``out_dir``.

    ``images/train_XXXX.png`` / ``images/test_XXXX.png``, ``masks/<same>.png`` (255 = object),
    ``transforms.json`` (train) and ``transforms_test.json`` (held out: azimuths half-way
    between training views, altitudes between the training rings), OpenGL convention, each
    frame with ``file_path``, ``mask_path``, ``transform_matrix`` and ``pose_source`` ("exact");
    extra keys ``object_center_m`` and ``object_bbox_m``, and the ``"n3dr"`` block
    (:func:`nerf_dataset_meta`: world frame, metres, ``pose_source`` "exact", the object's centre,
    radius and box). Plus ``object.ply`` and ``object_mesh.ply``.
    Cameras look at the object centre (full look-at, not yaw-only).

    ``environment``: ``"room"`` (the lab: floor, walls, pedestal) or ``"sky"`` (the object alone
    in front of the smooth :func:`sky_rgb` backdrop — the NeRF benchmark's studio setting).
    ``supersample``: render s×s rays per pixel and average them (a pixel integrates its area, as
    a real sensor does; 1 = one ray through each pixel centre, aliased on fine texture).
    """
    from rich.progress import Progress

    from n3dr.session import atomic_write_image, atomic_write_json
    from n3dr.sim.scenes import Scene

    if camera_mode not in ("bw", "rgb"):
        raise SimError(f"camera_mode must be bw or rgb, not {camera_mode!r}")
    if n_train < 1 or n_test < 0:
        raise SimError("n_train must be >= 1 and n_test >= 0")
    if environment not in ("room", "sky"):
        raise SimError(f"environment must be room or sky, not {environment!r}")
    if not 1 <= int(supersample) <= 8:
        raise SimError(f"supersample must be 1..8, not {supersample}")
    out_dir = Path(out_dir)
    (out_dir / "images").mkdir(parents=True, exist_ok=True)
    (out_dir / "masks").mkdir(parents=True, exist_ok=True)
    sc = load_scene(scene, seed)
    if environment == "sky":
        sc = Scene(name=sc.name, parts=list(sc.object_parts), center_m=sc.center_m, object_bbox_m=sc.object_bbox_m)
    K = default_intrinsics(width_px, height_px)
    s = int(supersample)
    Ks = CameraIntrinsics(K.width * s, K.height * s, K.fx * s, K.fy * s, K.cx * s, K.cy * s)
    renderer = Renderer(sc, Ks, nthreads=0)
    rng = np.random.default_rng(seed)
    rings = max(1, min(4, n_train // 8))
    train = _nerf_views(n_train, radius_m, altitude_range_m, sc.center_m, offset=0.0, rng=rng, rings=rings)
    test = _nerf_views(n_test, radius_m, altitude_range_m, sc.center_m, offset=0.5, rng=rng, rings=max(1, rings - 1)) if n_test else []
    write_object_truth(out_dir, scene, seed=seed)
    extra = {"object_center_m": sc.center_m.tolist(), "object_bbox_m": sc.object_bbox_m.tolist(), "scene": scene,
             "environment": environment, "supersample": s, "n3dr": nerf_dataset_meta(sc)}
    with Progress(transient=True) as prog:
        task = prog.add_task("rendering NeRF views", total=len(train) + len(test))
        for split, poses in (("train", train), ("test", test)):
            frames = []
            for i, T in enumerate(poses):
                rgb, cover = _render_view(renderer, T, K, s, environment == "sky")
                img = apply_sensor(rgb, mode=camera_mode, rng=rng, noise_std=noise_std)
                name = f"{split}_{i:04d}.png"
                atomic_write_image(out_dir / "images" / name, _to_bgr_or_grey(img))
                atomic_write_image(out_dir / "masks" / name, ((cover >= 0.5) * 255).astype(np.uint8))
                frames.append({"file_path": f"images/{name}", "mask_path": f"masks/{name}",
                               "transform_matrix": opencv_to_opengl(T).tolist(), "pose_source": "exact"})
                prog.advance(task)
            fn = "transforms.json" if split == "train" else "transforms_test.json"
            atomic_write_json(out_dir / fn, {**_nerfstudio_header(K), **extra, "frames": frames})
    return out_dir


# ----------------------------------------------------------------------------- CLI


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m n3dr.sim.dataset", description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="kind", required=True)
    c = sub.add_parser("capture", help="render a simulated capture session folder")
    c.add_argument("out_dir", type=Path)
    c.add_argument("--n-images", type=int, default=250)
    c.add_argument("--n-uavs", type=int, default=2)
    c.add_argument("--radius-m", type=float, default=None, help="orbit radius (default: auto, from the object and the camera)")
    c.add_argument("--altitude-m", type=float, default=None, help="first ring's altitude (default: auto)")
    c.add_argument("--delta-z-m", type=float, default=0.10)
    c.add_argument("--positioning", default="loco", choices=["loco", "optitrack", "sim"])
    c.add_argument("--sections", type=int, default=4)
    c.add_argument("--camera", dest="camera_mode", default="bw", choices=["bw", "rgb"])
    n = sub.add_parser("nerf", help="render a nerfstudio-style dataset")
    n.add_argument("out_dir", type=Path)
    n.add_argument("--n-train", type=int, default=100)
    n.add_argument("--n-test", type=int, default=10)
    n.add_argument("--radius-m", type=float, default=1.0)
    n.add_argument("--camera", dest="camera_mode", default="rgb", choices=["bw", "rgb"])
    n.add_argument("--environment", default="room", choices=["room", "sky"])
    n.add_argument("--supersample", type=int, default=1)
    for p in (c, n):
        p.add_argument("--scene", default="printed")
        p.add_argument("--width", dest="width_px", type=int, default=324)
        p.add_argument("--height", dest="height_px", type=int, default=244)
        p.add_argument("--seed", type=int, default=0)
    args = vars(ap.parse_args(argv))
    kind = args.pop("kind")
    out = args.pop("out_dir")
    from n3dr.errors import N3drError

    try:
        path = render_orbit_capture(out, **args) if kind == "capture" else render_nerf_dataset(out, **args)
    except N3drError as e:  # one line for the user, never a traceback
        print(f"error: {e.one_line()}", file=sys.stderr)
        return 2
    print(json.dumps({"out_dir": str(path)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
