"""What one mission achieved, from its session folder (simulated sessions: against ``truth/``).

* **geometric coverage** — fraction of the true object surface (points sampled on
  ``truth/object_mesh.ply`` with their normals) that at least ``min_cameras`` registered cameras
  of the last near-RT merge see front-facing (inside the image, facing the camera, not occluded
  by the object itself: open3d ray casting) with a spread of at least ``min_spread_deg`` between
  their viewing rays (triangulable);
* **completeness** — fraction of ``truth/object.ply`` within 1 cm of the last merge's
  ``points.ply`` in the world frame, no alignment (:func:`n3dr.evaluate.cloud.cloud_scores`);
* flight figures from the journal: images stored, flight time, images when the planner
  terminated, loop latency p50/p95, images dropped.
"""

from __future__ import annotations

import json
import math
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from n3dr.session import read_jsonl


def last_merge_dir(session: Path) -> Path | None:
    p = Path(session) / "sfm" / "latest.json"
    if not p.exists():
        return None
    d = json.loads(p.read_text())
    out = Path(session) / "sfm" / d["dir"]
    return out if out.is_dir() else None


def surface_samples(mesh_path: Path, n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, Any]:
    """``(points (n, 3), normals (n, 3), raycasting scene)`` of a triangle mesh (world frame)."""
    import open3d as o3d

    mesh = o3d.io.read_triangle_mesh(str(mesh_path))
    mesh.compute_triangle_normals()
    o3d.utility.random.seed(seed)
    pc = mesh.sample_points_uniformly(number_of_points=n, use_triangle_normal=True)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    return np.asarray(pc.points), np.asarray(pc.normals), scene


def visible_mask(points: np.ndarray, normals: np.ndarray, T_world_cam: np.ndarray, K: tuple[float, float, float, float],
                 size: tuple[int, int], scene: Any, *, max_range_m: float = 5.0) -> np.ndarray:
    """(N,) bool: the camera sees each surface point (in the image, front-facing, unoccluded)."""
    import open3d as o3d

    fx, fy, cx, cy = K
    w, h = size
    R, c = T_world_cam[:3, :3], T_world_cam[:3, 3]
    pc = (points - c) @ R  # camera frame (OpenCV)
    z = pc[:, 2]
    ok = z > 0.05
    u = fx * pc[:, 0] / np.where(ok, z, 1) + cx
    v = fy * pc[:, 1] / np.where(ok, z, 1) + cy
    ok &= (u >= 0) & (u < w) & (v >= 0) & (v < h)
    ray = points - c
    dist = np.linalg.norm(ray, axis=1)
    ok &= (dist < max_range_m) & (np.einsum("ij,ij->i", normals, -ray) > 0)
    idx = np.flatnonzero(ok)
    if idx.size:
        d = ray[idx] / dist[idx, None]
        rays = np.concatenate([np.repeat(c[None], idx.size, 0), d], axis=1).astype(np.float32)
        t_hit = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
        ok[idx] = t_hit >= dist[idx] - 0.005
    return ok


def geometric_coverage(session: Path, *, n_points: int = 20000, min_cameras: int = 3, min_spread_deg: float = 5.0) -> dict[str, Any]:
    """See the module docstring; ``{"coverage": fraction or None, "cameras": registered, ...}``."""
    session = Path(session)
    mesh = session / "truth" / "object_mesh.ply"
    mdir = last_merge_dir(session)
    if not mesh.exists() or mdir is None or not (mdir / "cameras.json").exists():
        return {"coverage": None, "cameras": 0, "reason": "no truth mesh or no near-RT merge"}
    cams = json.loads((mdir / "cameras.json").read_text())["cameras"]
    pts, nrm, scene = surface_samples(mesh, n_points)
    seen = np.zeros(len(pts), int)
    dirs: list[np.ndarray] = []
    masks: list[np.ndarray] = []
    for cam in cams:
        T = np.asarray(cam["T_world_cam"], float)
        fx, fy, cx, cy = cam["camera"]["params"][:4]
        m = visible_mask(pts, nrm, T, (fx, fy, cx, cy), (cam["camera"]["width"], cam["camera"]["height"]), scene)
        masks.append(m)
        d = pts - T[:3, 3]
        dirs.append(d / np.linalg.norm(d, axis=1, keepdims=True))
        seen += m
    enough = seen >= min_cameras
    spread = np.zeros(len(pts), bool)
    if masks:
        # spread of a point's viewing rays: the ray farthest from their mean, then the largest angle
        # from it to another ray (a lower bound of the largest pairwise angle; exact for rays in a plane)
        M = np.stack(masks)
        D = np.stack(dirs)
        mean = (D * M[..., None]).sum(0)
        mean /= np.maximum(np.linalg.norm(mean, axis=1, keepdims=True), 1e-9)
        dev = np.where(M, np.einsum("kij,ij->ki", D, mean), 2.0)
        far = D[np.argmin(dev, axis=0), np.arange(len(pts))]
        cos = np.where(M, np.einsum("kij,ij->ki", D, far), 1.0)
        spread = np.degrees(np.arccos(np.clip(cos.min(0), -1, 1))) >= min_spread_deg
    cov = float(np.mean(enough & spread))
    return {"coverage": cov, "cameras": len(cams), "surface_points": len(pts), "min_cameras": min_cameras,
            "min_spread_deg": min_spread_deg, "merge": mdir.name}


def completeness(session: Path, threshold_m: float = 0.01) -> float | None:
    """Fraction of ``truth/object.ply`` within ``threshold_m`` of the last merge's cloud (world frame, no alignment)."""
    import open3d as o3d

    from n3dr.evaluate.cloud import cloud_scores

    session = Path(session)
    mdir = last_merge_dir(session)
    ref = session / "truth" / "object.ply"
    if mdir is None or not (mdir / "points.ply").exists() or not ref.exists():
        return None
    rec = np.asarray(o3d.io.read_point_cloud(str(mdir / "points.ply")).points)
    refp = np.asarray(o3d.io.read_point_cloud(str(ref)).points)
    if len(rec) == 0:
        return 0.0
    return float(cloud_scores(rec, refp, (threshold_m,)).completeness[0])


def flight_figures(session: Path) -> dict[str, Any]:
    """Images, flight time, images when the planner terminated, loop latency, drops (from the journal)."""
    ev = read_jsonl(Path(session) / "journal.jsonl").records
    summ = next((e for e in reversed(ev) if e["event"] == "summary"), {})
    takeoffs = [e["t"] for e in ev if e["event"] == "takeoff"]
    lands = [e["t"] for e in ev if e["event"] == "state" and e.get("to") in ("landed", "aborted", "lost", "crashed")]
    decisions = [e for e in ev if e["event"] == "coverage_decision"]
    term = next((e for e in decisions if e["terminate"]), None)
    frames_at = None
    if term is not None:
        frames = read_jsonl(Path(session) / "frames.jsonl").records
        t_term = term["t"]
        frames_at = sum(1 for f in frames if f["t_capture"] <= t_term)
    lat = sorted(e["loop_latency_s"] for e in decisions if e.get("loop_latency_s") is not None)

    def pct(q: float) -> float | None:
        return lat[min(len(lat) - 1, int(math.ceil(q * len(lat))) - 1)] if lat else None

    images = summ.get("images", [])
    return {
        "outcome": summ.get("outcome"),
        "images": summ.get("images_stored"),
        "flight_s": round(max(lands) - min(takeoffs), 2) if takeoffs and lands else None,
        "images_at_termination": frames_at,
        "loop_latency_p50_s": pct(0.5),
        "loop_latency_p95_s": pct(0.95),
        "dropped": sum(sum(c.get("dropped", {}).values()) for c in images),
        "registered": summ.get("registered"),
        "decisions": len(decisions),
    }


LOOP_PARTS = ("trigger_delay_s", "sfm_s", "queue_s", "images_s", "merge_s", "handoff_s", "decide_s", "setpoint_s")


def loop_parts(session: Path) -> dict[str, Any]:
    """The live loop latency of each coverage decision split into its parts (from the journal).

    For the merge a decision was made on (same iteration): ``trigger_delay_s`` — last image of the
    merge in → merge triggered; ``sfm_s`` — trigger → the merge's images extracted, matched and
    registered, split (journals from #10's session 19 on) into ``queue_s`` — an earlier merge still
    running — and ``images_s`` — this merge's images still in extraction/matching/registration;
    ``merge_s`` — the owner's merge;
    ``handoff_s`` — cloud out → the planner starts (reading the cloud, a planner still busy);
    ``decide_s`` — the planner; ``setpoint_s`` — decision → the pilot's new waypoint (dynamic
    policies; ``None`` when no plan was flown). Returns ``{"decisions": [...], "p95": {part: s},
    "worst": the decision with the largest loop latency}``.
    """
    ev = read_jsonl(Path(session) / "journal.jsonl").records
    merges = {e["iteration"]: e for e in ev if e["event"] == "sfm_update"}
    rows = []
    for k, e in enumerate(ev):
        if e["event"] != "coverage_decision" or e.get("loop_latency_s") is None or e["iteration"] not in merges:
            continue
        m = {k: round(v, 3) if isinstance(v, float) else v for k, v in merges[e["iteration"]].items()}
        trig = float(m.get("trigger_delay_s") or 0.0)
        t_start = e["t"] - e["planning_s"]
        wp = next((w for w in ev[k + 1:] if w["event"] == "waypoint" and w["t"] - e["t"] < 1.0), None)
        rows.append({"iteration": e["iteration"], "trigger": m["trigger"], "loop_latency_s": e["loop_latency_s"],
                     "trigger_delay_s": round(trig, 3), "sfm_s": round(m["latency_s"] - trig - m["merge_s"], 3),
                     "queue_s": m.get("queue_s"), "images_s": m.get("images_s"), "refining": m.get("refining"),
                     "merge_s": round(m["merge_s"], 3), "handoff_s": round(t_start - m["t"], 3),
                     "decide_s": e["planning_s"], "setpoint_s": round(wp["t"] - e["t"], 3) if wp and e["plans"] else None})

    def p95(v: list[float]) -> float | None:
        v = sorted(v)
        return round(v[min(len(v) - 1, int(math.ceil(0.95 * len(v))) - 1)], 3) if v else None

    return {"decisions": rows, "p95": {p: p95([r[p] for r in rows if r[p] is not None]) for p in LOOP_PARTS},
            "worst": max(rows, key=lambda r: r["loop_latency_s"]) if rows else None}


def mission_report(session: Path) -> dict[str, Any]:
    """Everything above for one session."""
    out = flight_figures(session)
    parts = loop_parts(session)
    out["loop_parts_p95_s"] = parts["p95"]
    out["loop_worst"] = parts["worst"]
    journal = read_jsonl(Path(session) / "journal.jsonl").records
    out["merge_triggers"] = dict(Counter(e["trigger"] for e in journal if e["event"] == "sfm_update"))
    out["given_up"] = [{k: e[k] for k in ("region", "ring", "decisions", "flown_s", "iteration", "ratio", "seen", "arc") if k in e}
                       for e in journal if e["event"] == "cell_given_up"]  # the stall rule (n3dr/planning/stall.py)
    g = geometric_coverage(session)
    out["geometric_coverage"] = g["coverage"]
    out["completeness_1cm"] = completeness(session)
    return out


def stamp_errors(session: Path) -> dict[str, Any]:
    """How far each stored image's stamp is from its true exposure (simulated sessions).

    Per stored frame, matched to the lab's frame of the same UAV exposed closest to its stamp:
    ``stamp_error_s`` = host stamp (``t_capture``: header arrival minus the camera's fixed latency)
    minus the true exposure; ``read_late_s`` = the host's header arrival minus the lab's send time
    (what the host's own reading adds); ``position_error_m`` = recorded position vs the true one at the
    exposure, beside the true speed there. Returns p50 / p95 / max of their absolute values and the
    raw lists.
    """
    from n3dr.session import Session

    frames, _ = Session.open(session).read_frames()
    truth = read_jsonl(Path(session) / "truth" / "frames.jsonl").records
    by_uav: dict[int, list[dict[str, Any]]] = {}
    for r in truth:
        by_uav.setdefault(int(r["uav"]), []).append(r)
    err, late, pos_err, speed = [], [], [], []
    for f in frames:
        cands = by_uav.get(f.uav, [])
        if not cands:
            continue
        t = min(cands, key=lambda r: abs(r["t_capture"] - f.t_capture))
        err.append(f.t_capture - t["t_capture"])
        late.append(f.t_capture + float(f.extra.get("capture_latency_s", 0.0)) - t["t"])
        if f.pose is not None:
            pos_err.append(float(np.linalg.norm(np.subtract(f.pose.position_m, t["position_m"]))))
            j = cands.index(t)
            nb = cands[j + 1] if j + 1 < len(cands) else cands[j - 1] if j > 0 else t
            dts = abs(nb["t_capture"] - t["t_capture"])
            speed.append(float(np.linalg.norm(np.subtract(nb["position_m"], t["position_m"]))) / dts if dts > 0 else 0.0)

    def stats(v: list[float]) -> dict[str, float | None]:
        a = np.abs(np.asarray(v, float))
        if not a.size:
            return {"p50": None, "p95": None, "max": None}
        return {"p50": round(float(np.percentile(a, 50)), 4), "p95": round(float(np.percentile(a, 95)), 4),
                "max": round(float(a.max()), 4)}

    return {"n": len(err), "stamp_error_s": stats(err), "read_late_s": stats(late),
            "position_error_m": stats(pos_err),
            "stamp_errors_s": [round(x, 4) for x in err], "read_late_list_s": [round(x, 4) for x in late],
            "position_errors_m": [round(x, 4) for x in pos_err], "true_speeds_mps": [round(x, 3) for x in speed]}
