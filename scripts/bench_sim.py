#!/usr/bin/env python3
"""Benchmark of the virtual lab: renderer frames/s on one core, and the lab's real-time factor.

    .venv/bin/python scripts/bench_sim.py [--json PATH] [--frames 60] [--lab-seconds 6]

1. Renderer, 324x244, one thread (``OMP_NUM_THREADS=1``, open3d ``nthreads=1``), on orbit views
   of each built-in scene. Named baseline in the same run: ``flat_gather`` — the first version
   of ``camera.Renderer``, which packed every part into flat per-triangle arrays; the product
   renderer shades part by part with small per-part gathers. The
   issue's target is >= 30 frames/s per core (reported per CPU-second: the machine is shared).
2. Lab with 2 UAVs hovering, both AI-decks streaming to a TCP client at 5 fps and cflib
   logging the state estimate at 100 Hz on both links: the achieved real-time factor
   (simulated seconds computed per wall second) and the delivered frame rate, at
   ``real_time_factor`` 1, 4 and the maximum 20. Baseline: the requested factor and 5 fps.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import socket  # noqa: E402
import struct  # noqa: E402
import tempfile  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402


class FlatGatherRenderer:
    """Baseline: every part packed into flat per-triangle arrays (global triangle id → UVs,
    texture offset/size, shade) so one gather per quantity shades the image, no per-part masks.
    Same image as ``Renderer.render``; it reuses that renderer's ray-casting scene and rays."""

    def __init__(self, renderer) -> None:
        sc = renderer.scene
        self.r = renderer
        counts = [len(p.triangles) for p in sc.parts]
        self.tri_off = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        part = np.repeat(np.arange(len(counts)), counts)
        self.uv = np.concatenate([pd[1] for pd in renderer._part_data])
        self.shade = np.concatenate([pd[2] for pd in renderer._part_data])
        sizes = [p.texture.shape[0] * p.texture.shape[1] for p in sc.parts]
        self.texels = np.concatenate([p.texture.reshape(-1, 3) for p in sc.parts])
        self.tex_off = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)[part]
        self.tex_w = np.array([p.texture.shape[1] for p in sc.parts], np.float32)[part]
        self.tex_h = np.array([p.texture.shape[0] for p in sc.parts], np.float32)[part]

    def render(self, T_world_cam: np.ndarray) -> np.ndarray:
        import open3d as o3d

        r = self.r
        n = r._dirs_cam.shape[0]
        rays = np.empty((n, 6), np.float32)
        rays[:, :3] = T_world_cam[:3, 3]
        rays[:, 3:] = r._dirs_cam @ np.asarray(T_world_cam[:3, :3], np.float32).T
        ans = r._rc.cast_rays(o3d.core.Tensor(rays), nthreads=1)
        gid = ans["geometry_ids"].numpy()
        hit = np.nonzero(gid < len(r.scene.parts))[0]
        tri = self.tri_off[gid[hit]] + ans["primitive_ids"].numpy()[hit]
        bary = ans["primitive_uvs"].numpy()[hit]
        b1, b2 = bary[:, 0:1], bary[:, 1:2]
        uvp = self.uv[tri]
        uv = uvp[:, 0] + b1 * (uvp[:, 1] - uvp[:, 0]) + b2 * (uvp[:, 2] - uvp[:, 0])
        w, h = self.tex_w[tri], self.tex_h[tri]
        x = np.mod(np.floor(uv[:, 0] * w), w).astype(np.int64)
        y = np.mod(np.floor((1.0 - uv[:, 1]) * h), h).astype(np.int64)
        rgb = np.zeros((n, 3), np.float32)
        rgb[hit] = self.texels[self.tex_off[tri] + y * w.astype(np.int64) + x] * self.shade[tri, None]
        return rgb


def bench_renderer(frames: int) -> dict:
    from n3dr.geometry import look_at_T_world_cam
    from n3dr.sim.camera import Renderer
    from n3dr.sim.dataset import default_intrinsics
    from n3dr.sim.scenes import load_scene

    K = default_intrinsics()
    out = {}
    for name in ("printed", "spot", "tall"):
        sc = load_scene(name)
        r = Renderer(sc, K, nthreads=1)
        poses = [look_at_T_world_cam([math.cos(a), math.sin(a), 1.0 + 0.2 * math.sin(3 * a)], sc.center_m)
                 for a in np.linspace(0, 2 * math.pi, frames, endpoint=False)]
        flat = FlatGatherRenderer(r)
        assert np.allclose(flat.render(poses[0]).reshape(r.render(poses[0]).rgb.shape), r.render(poses[0]).rgb)
        res = {}
        for label, fn in (("product", r.render), ("flat_gather", flat.render)):
            t0 = time.process_time()
            w0 = time.perf_counter()
            for T in poses:
                fn(T)
            cpu = time.process_time() - t0
            wall = time.perf_counter() - w0
            res[label] = {"fps_wall": frames / wall, "fps_per_cpu_second": frames / cpu}
        res["speedup_vs_flat_gather"] = res["product"]["fps_per_cpu_second"] / res["flat_gather"]["fps_per_cpu_second"]
        out[name] = res
    return out


def _cpx_consumer(port: int, stop: threading.Event, counts: list[int], idx: int) -> None:
    s = socket.create_connection(("127.0.0.1", port), timeout=5.0)
    s.settimeout(0.5)
    buf = b""
    while not stop.is_set():
        try:
            chunk = s.recv(65536)
        except TimeoutError:
            continue
        if not chunk:
            break
        buf += chunk
        while len(buf) >= 4:
            length = struct.unpack("<H", buf[:2])[0]
            if len(buf) < 2 + length:
                break
            payload = buf[4:2 + length]
            if len(payload) == 11 and payload[0] == 0xBC:
                counts[idx] += 1
            buf = buf[2 + length:]
    s.close()


def bench_lab(rtf: float, seconds: float) -> dict:
    import cflib.crtp
    from cflib.crazyflie import Crazyflie
    from cflib.crazyflie.log import LogConfig
    from cflib.crazyflie.syncCrazyflie import SyncCrazyflie

    from n3dr.sim.config import SimConfig
    from n3dr.sim.lab import VirtualLab

    cflib.crtp.init_drivers()
    lab = VirtualLab(SimConfig(real_time_factor=rtf), n_uavs=2, crtp_ports=[0, 0], cpx_ports=[0, 0])
    with lab:
        lab.teleport(0, (-1.0, 0.0, 1.0), 0.0)
        lab.teleport(1, (1.0, 0.0, 1.1), math.pi)
        cache = tempfile.mkdtemp()
        scfs, logs = [], [0, 0]
        for i, uri in enumerate(lab.uris):
            scf = SyncCrazyflie(uri, cf=Crazyflie(rw_cache=cache))
            scf.open_link()
            lc = LogConfig(f"pose{i}", 10)
            for v in ("stateEstimate.x", "stateEstimate.y", "stateEstimate.z", "stateEstimate.yaw"):
                lc.add_variable(v)
            lc.data_received_cb.add_callback(lambda ts, d, _, i=i: logs.__setitem__(i, logs[i] + 1))
            scf.cf.log.add_config(lc)
            lc.start()
            scfs.append(scf)
        stop = threading.Event()
        counts = [0, 0]
        threads = [threading.Thread(target=_cpx_consumer, args=(p, stop, counts, i), daemon=True)
                   for i, p in enumerate(lab.cpx_ports)]
        for t in threads:
            t.start()
        time.sleep(1.0)  # warm up
        s0, c0, l0, w0 = lab.physics_steps, list(counts), list(logs), time.monotonic()
        time.sleep(seconds)
        wall = time.monotonic() - w0
        achieved = lab.achieved_rtf(wall, s0)
        fps = [(counts[i] - c0[i]) / wall for i in range(2)]
        log_hz = [(logs[i] - l0[i]) / wall for i in range(2)]
        stop.set()
        for scf in scfs:
            scf.close_link()
    return {"requested_rtf": rtf, "achieved_rtf": achieved, "frames_per_wall_s": fps,
            "frames_per_sim_s": [f / achieved for f in fps], "requested_fps_sim": 5.0,
            "log_packets_per_wall_s": log_hz, "dropped_sim_s": lab.physics_dropped_s}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", help="write the figures to this JSON file")
    ap.add_argument("--frames", type=int, default=60, help="frames per scene for the renderer benchmark")
    ap.add_argument("--lab-seconds", type=float, default=6.0, help="measured wall seconds per lab run")
    args = ap.parse_args()
    results = {"renderer_324x244_one_thread": bench_renderer(args.frames)}
    for name, r in results["renderer_324x244_one_thread"].items():
        p, n = r["product"], r["flat_gather"]
        print(f"renderer {name:8s}: {p['fps_per_cpu_second']:6.1f} fps per CPU-second ({p['fps_wall']:5.1f} wall)"
              f"  | baseline flat_gather {n['fps_per_cpu_second']:6.1f} (x{r['speedup_vs_flat_gather']:.2f}); target >= 30")
    results["lab_2uavs_streaming"] = [bench_lab(r, args.lab_seconds) for r in (1.0, 4.0, 20.0)]
    for r in results["lab_2uavs_streaming"]:
        print(f"lab rtf requested {r['requested_rtf']:4.1f}: achieved {r['achieved_rtf']:5.2f}, camera "
              f"{r['frames_per_sim_s'][0]:.2f}/{r['frames_per_sim_s'][1]:.2f} frames per sim-s (5 requested), "
              f"log {r['log_packets_per_wall_s'][0]:.0f}/{r['log_packets_per_wall_s'][1]:.0f} packets/wall-s, "
              f"dropped {r['dropped_sim_s']:.2f} sim-s")
    results["host"] = {"cpus": os.cpu_count(), "load_avg_1m": os.getloadavg()[0]}
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
