"""The virtual lab: N simulated Crazyflies (CRTP over UDP) and AI-decks (CPX over TCP).

One asyncio loop runs everything: a physics task steps every UAV's firmware at
``sim.physics_rate_hz`` of *simulation* time (``real_time_factor`` x the wall clock), one UDP
endpoint per UAV answers cflib (one CRTP packet per datagram, replies to the sender of the
last datagram), one TCP server per UAV streams camera frames to one client at a time.
Rendering runs on one worker thread per camera so the radio keeps answering.

Use it in-process::

    with VirtualLab(SimConfig(), n_uavs=2, crtp_ports=[0, 0], cpx_ports=[0, 0]) as lab:
        print(lab.uris, lab.cpx_ports)        # port 0 → a free port chosen by the OS

or ``async with VirtualLab(...)`` inside a running loop, or as a child process with
``python -m n3dr sim --uavs 2`` (prints one ``ready`` line, runs until SIGINT/SIGTERM).
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import json
import math
import threading
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from n3dr.config import CameraConfig
from n3dr.sim.config import SimConfig
from n3dr.sim.crtp_firmware import SimFirmware
from n3dr.sim.dynamics import Battery, BatteryParams, Obstacle, Vehicle, VehicleParams
from n3dr.sim.estimator import Estimator, EstimatorParams
from n3dr.sim.faults import FaultSchedule
from n3dr.sim.scenes import ROOM_HALF_M, SimError, load_scene

# how late past its exposure + latency a rendered frame may still leave (event-loop wake-up jitter)
CAMERA_LATENCY_SLACK_S = 0.03
COVERED_LENS_LEVEL = 6.0
"""Grey level (0-255) a covered lens still lets through (``lens_covered`` fault)."""


def default_start_positions(n_uavs: int) -> list[tuple[float, float, float]]:
    """UAV 0 at (-1, 0), UAV 1 at (1, 0) (as configs/sim.toml); more on a 1.5 m circle."""
    if n_uavs <= 2:
        return [(-1.0, 0.0, 0.0), (1.0, 0.0, 0.0)][:n_uavs]
    return [(1.5 * math.cos(math.pi + 2 * math.pi * i / n_uavs), 1.5 * math.sin(math.pi + 2 * math.pi * i / n_uavs), 0.0)
            for i in range(n_uavs)]


class _CrtpProtocol(asyncio.DatagramProtocol):
    def __init__(self, lab: VirtualLab, i: int) -> None:
        self.lab, self.i = lab, i
        self.transport: asyncio.DatagramTransport | None = None
        self.peer: tuple[str, int] | None = None
        self.rx = self.tx = 0

    def connection_made(self, transport) -> None:  # type: ignore[override]
        self.transport = transport

    def datagram_received(self, data: bytes, addr) -> None:  # type: ignore[override]
        lab, i = self.lab, self.i
        t = lab.sim_time_s()
        if lab.faults.link_down(i, t) or lab.faults.drop_packet(i, lab.fault_rng[i]):
            return
        self.peer = addr
        self.rx += 1
        for out in lab.firmware[i].handle(data, t):
            self.send(out)

    def send(self, pkt: bytes) -> None:
        lab, i = self.lab, self.i
        if self.transport is None or self.peer is None:
            return
        t = lab.sim_time_s()
        if lab.faults.link_down(i, t) or lab.faults.drop_packet(i, lab.fault_rng[i]):
            return
        self.tx += 1
        self.transport.sendto(pkt, self.peer)


@dataclass
class CameraStats:
    frames_sent: int = 0
    frames_corrupted: int = 0
    frames_truncated: int = 0
    frames_busy: int = 0  # captures skipped: the renderer was still busy with the previous frame
    frames_overrun: int = 0  # rendered too late for the fixed exposure-to-header latency: not sent
    frames_late: int = 0  # rendered in time, but the sender woke too late for the fixed latency: not sent
    clients: int = 0
    rejected_clients: int = 0


class _Camera:
    """One AI-deck: TCP server, frame scheduler, renderer thread."""

    def __init__(self, lab: VirtualLab, i: int) -> None:
        self.lab, self.i = lab, i
        self.server: asyncio.base_events.Server | None = None
        self.writer: asyncio.StreamWriter | None = None
        self.stats = CameraStats()
        self.pool = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix=f"n3dr-sim-cam{i}")
        self._local = threading.local()
        self.rng = np.random.default_rng([lab.sim.seed, 11, i])
        self.frame_index = 0
        self.disconnected_by_fault = False
        self.task: asyncio.Task | None = None
        self._rendering: asyncio.Future | None = None

    async def on_client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        if self.writer is not None or (self.disconnected_by_fault and self.lab.faults.cfg.camera_disconnect_at_s is not None
                                       and self.lab.faults.applies_to(self.i)):
            self.stats.rejected_clients += 1
            writer.close()
            return
        self.writer = writer
        self.stats.clients += 1
        self.lab.event("camera_client", uav=self.i)
        try:
            while not reader.at_eof():  # the host may send CPX packets; we read and ignore them
                if not await reader.read(4096):
                    break
        except (ConnectionError, OSError):
            pass
        finally:
            if self.writer is writer:
                self.writer = None
            writer.close()

    def warm_up(self) -> None:
        """Build this thread's renderer now (on the camera thread)."""
        from n3dr.sim.camera import Renderer

        if getattr(self._local, "renderer", None) is None:
            self._local.renderer = Renderer(self.lab.scene, self.lab.intrinsics, nthreads=1, antialias=self.lab.sim.camera_antialias)

    def _render(self, T_world_cam: np.ndarray, vel: np.ndarray, yaw_rate: float, covered: bool = False) -> np.ndarray:
        from n3dr.sim.camera import Renderer, apply_sensor, image_motion_px

        r = getattr(self._local, "renderer", None)
        if r is None:
            r = Renderer(self.lab.scene, self.lab.intrinsics, nthreads=1, antialias=self.lab.sim.camera_antialias)
            self._local.renderer = r
        res = r.render(T_world_cam)
        if covered:  # a covered lens: only the dim light leaking round the cover reaches the sensor
            return apply_sensor(np.full_like(res.rgb, COVERED_LENS_LEVEL), mode=self.lab.camera.mode, rng=self.rng,
                                noise_std=self.lab.sim.sensor_noise_std, exposure_gain=self.lab.sim.camera_exposure_gain)
        blur = None
        if self.lab.sim.motion_blur:
            finite = res.depth_m[np.isfinite(res.depth_m)]
            depth = float(np.median(finite)) if finite.size else 3.0
            blur = image_motion_px(self.lab.intrinsics, T_world_cam, vel, yaw_rate, depth, self.lab.sim.camera_exposure_s)
        return apply_sensor(res.rgb, mode=self.lab.camera.mode, rng=self.rng, noise_std=self.lab.sim.sensor_noise_std,
                            exposure_gain=self.lab.sim.camera_exposure_gain, blur_shift_px=blur,
                            optical_blur_sigma_px=self.lab.sim.optical_blur_sigma_px)

    async def run(self) -> None:
        """Capture at ``camera_rate_hz``; each frame's header leaves ``camera_latency_s`` after its exposure.

        The real streamer's exposure-to-header delay is fixed by the hardware (sensor readout, GAP8 →
        ESP32 hand-off), so the host can subtract it (``camera.capture_latency_s``). Rendering here
        takes a variable time instead, so the lab holds each frame until its exposure time plus the
        latency: a render that overruns that moment is not sent (``frames_overrun``), and a capture
        that finds the renderer still busy is skipped (``frames_busy``), like a streamer falling
        behind — the lab never lets its own CPU load show up as a pose error of the host's.
        """
        lab = self.lab
        period_s = 1.0 / lab.sim.camera_rate_hz
        outbox: asyncio.Queue = asyncio.Queue(maxsize=8)
        sender = asyncio.create_task(self._send_loop(outbox))
        try:
            next_t = lab.sim_time_s()
            while True:
                await lab.sleep_until_sim(next_t)
                next_t += period_s
                t = lab.sim_time_s()
                if t > next_t:  # fell behind (slow event loop): no burst of catch-up frames
                    next_t = t + period_s
                frame = self._capture(t)
                if frame is None:
                    continue
                try:
                    outbox.put_nowait(frame)
                except asyncio.QueueFull:
                    self.stats.frames_busy += 1
                    frame[0].cancel()
        finally:
            sender.cancel()

    def _capture(self, t: float) -> tuple | None:
        """Expose now: snapshot the true pose and start rendering it; None when no frame is taken."""
        lab, i = self.lab, self.i
        if lab.faults.camera_disconnect_due(i, t) and not self.disconnected_by_fault:
            self.disconnected_by_fault = True
            lab.event("camera_disconnect", uav=i)
            if self.writer is not None:
                self.writer.close()
                self.writer = None
        if self.writer is None or lab.faults.camera_stalled(i, t):
            return None
        if self._rendering is not None and not self._rendering.done():
            self.stats.frames_busy += 1
            return None
        fw = lab.firmware[i]
        T_world_cam = lab.true_T_world_cam(i)
        pos = fw.veh.pos_m.copy()
        vel, yaw_rate = fw.veh.vel_mps.copy(), fw.veh.yaw_rate_rps
        fut = asyncio.get_running_loop().run_in_executor(self.pool, self._render, T_world_cam, vel, yaw_rate,
                                                         lab.faults.lens_covered(i, t))
        self._rendering = fut
        # the exposure is the instant of the state it renders: the physics clock's last step (up to one
        # step behind now, more when the physics loop lags under load), the same clock the firmware's
        # log timestamps use
        t_state = lab.physics_time_s()
        t_wall = time.time() - max(0.0, lab.sim_time_s() - t_state) / lab.sim.real_time_factor
        return fut, t_state, t_wall, pos, T_world_cam

    async def _send_loop(self, outbox: asyncio.Queue) -> None:
        from n3dr.sim.aideck import corrupt_bytes, encode_image, frame_packets

        lab, i = self.lab, self.i
        while True:
            fut, t_exposure, t_capture_wall, pos, T_world_cam = await outbox.get()
            try:
                img = await fut
            except asyncio.CancelledError:
                if fut.cancelled():
                    continue
                raise
            data, code = encode_image(img, mode=lab.camera.mode, fmt=lab.sim.camera_format, jpeg_quality=lab.sim.jpeg_quality)
            t_header = t_exposure + lab.sim.camera_latency_s
            if lab.sim_time_s() > t_header + CAMERA_LATENCY_SLACK_S:
                self.stats.frames_overrun += 1
                continue
            await lab.sleep_until_sim(t_header)
            if lab.sim_time_s() > t_header + CAMERA_LATENCY_SLACK_S:
                # woke too late (the lab's loop was starved: CPU or the renderers holding the GIL): a real
                # deck's exposure-to-header delay is fixed, so the frame is not sent rather than sent late
                self.stats.frames_late += 1
                continue
            w = self.writer
            if w is None:
                continue
            truncate = None
            fault = None
            if lab.faults.truncate_frame(i, self.rng):
                truncate = int(self.rng.integers(1, max(2, len(data) // 2)))
                fault = "truncated"
                self.stats.frames_truncated += 1
            elif lab.faults.corrupt_frame(i, self.rng):
                data = corrupt_bytes(data, self.rng)
                fault = "corrupted"
                self.stats.frames_corrupted += 1
            pkts = frame_packets(data, img.shape[1], img.shape[0], code, truncate_to=truncate)
            t_send = time.time()
            try:
                w.write(b"".join(pkts))
                await asyncio.wait_for(w.drain(), timeout=2.0)
            except (ConnectionError, OSError, asyncio.TimeoutError):
                if self.writer is w:
                    self.writer = None
                w.close()
                continue
            self.stats.frames_sent += 1
            lab.record_truth_frame(i, self.frame_index, t_send, t_capture_wall, t_exposure, pos, T_world_cam, fault, img)
            self.frame_index += 1


class VirtualLab:
    """N simulated UAVs on loopback. Ports: ``None`` → ``sim.crtp_base_port + i`` /
    ``sim.cpx_base_port + i``; an entry 0 → a free port chosen by the OS."""

    def __init__(self, sim: SimConfig | None = None, *, n_uavs: int = 2, positioning: str = "loco",
                 camera: CameraConfig | None = None, crtp_ports: list[int] | None = None,
                 cpx_ports: list[int] | None = None, truth_dir: str | Path | None = None,
                 start_positions_m: list[tuple[float, float, float]] | None = None, cameras: bool = True,
                 natnet_port: int | None = None, rigid_body_names: list[str] | None = None) -> None:
        if n_uavs < 1 or n_uavs > 10:
            raise SimError(f"the virtual lab runs 1 to 10 UAVs, not {n_uavs}")
        if positioning not in ("loco", "optitrack", "sim"):
            raise SimError(f"positioning must be loco, optitrack or sim, not {positioning!r}")
        self.sim = sim or SimConfig()
        self.n = n_uavs
        self.positioning = positioning
        self.camera = camera or CameraConfig()
        self.with_cameras = cameras
        self.req_crtp_ports = list(crtp_ports) if crtp_ports is not None else [self.sim.crtp_base_port + i for i in range(n_uavs)]
        self.req_cpx_ports = list(cpx_ports) if cpx_ports is not None else [self.sim.cpx_base_port + i for i in range(n_uavs)]
        if len(self.req_crtp_ports) != n_uavs or len(self.req_cpx_ports) != n_uavs:
            raise SimError(f"give one CRTP and one CPX port per UAV ({n_uavs})")
        td = truth_dir if truth_dir is not None else self.sim.truth_dir
        self.truth_dir = Path(td) if td is not None else None
        starts = start_positions_m or default_start_positions(n_uavs)
        if len(starts) != n_uavs:
            raise SimError(f"give one start position per UAV ({n_uavs})")
        self.start_positions_m = [tuple(float(c) for c in s) for s in starts]
        self.scene = load_scene(self.sim.scene, self.sim.seed)
        self.intrinsics = self.camera.intrinsics()
        self.faults = FaultSchedule(self.sim.faults)
        self.fault_rng = [np.random.default_rng([self.sim.seed, 5, i]) for i in range(n_uavs)]
        self.events: list[dict[str, Any]] = []
        self._events_lock = threading.Lock()
        bb = self.scene.object_bbox_m
        obstacles = [Obstacle(bb[0], bb[1], "object")]
        for p in self.scene.parts:
            if p.name == "pedestal":
                obstacles.append(Obstacle(p.vertices.min(0), p.vertices.max(0), "pedestal"))
        self.firmware: list[SimFirmware] = []
        for i in range(n_uavs):
            rng = np.random.default_rng([self.sim.seed, 3, i])
            start = np.array(starts[i], float)
            start[2] = max(start[2], self.sim.body_rest_height_m)
            veh = Vehicle(VehicleParams(hover_drift_std_m=self.sim.hover_drift_std_m, gust_std_mps=self.sim.gust_std_mps,
                                        rest_height_m=self.sim.body_rest_height_m),
                          rng, start, obstacles=obstacles, room_half_m=ROOM_HALF_M)
            c = self.scene.center_m
            off = math.hypot(c[0] - start[0], c[1] - start[1]) > 1e-6
            veh.yaw_rad = math.atan2(c[1] - start[1], c[0] - start[0]) if self.sim.start_facing_object and off else 0.0
            est = Estimator(EstimatorParams(positioning=positioning), np.random.default_rng([self.sim.seed, 7, i]))
            bat = Battery(BatteryParams(full_v=self.sim.battery_full_v))
            self.firmware.append(SimFirmware(veh, est, bat, positioning=positioning, require_arming=self.sim.require_arming,
                                             on_event=lambda e, f, i=i: self.event(e, uav=i, **f)))
        from n3dr.geometry import body_to_camera_mount

        self.T_body_cam = body_to_camera_mount(self.sim.camera_pitch_down_rad, np.array(self.sim.camera_offset_m))
        self._protocols: list[_CrtpProtocol] = []
        self._cameras: list[_Camera] = []
        self._tasks: list[asyncio.Task] = []
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._wall0 = 0.0
        self._sim_t = 0.0
        self._truth_writer = None
        self.physics_steps = 0
        self.physics_dropped_s = 0.0
        """Simulation time skipped because the host could not keep up (see :meth:`achieved_rtf`)."""
        self.crtp_ports: list[int] = []
        self.cpx_ports: list[int] = []
        self.started = False
        self.req_natnet_port = natnet_port if positioning == "optitrack" else None
        """NatNet command port (0: a free one) of the OptiTrack peer; only with optitrack positioning."""
        self.rigid_body_names = list(rigid_body_names or [f"cf{i}" for i in range(n_uavs)])[:n_uavs]
        self.natnet = None
        self.mocap_rng = np.random.default_rng([self.sim.seed, 13])

    # ------------------------------------------------------------------ clock
    def physics_time_s(self) -> float:
        """Simulation time of the last physics step: the instant the drones' state describes."""
        return self._sim_t

    def sim_time_s(self) -> float:
        """Simulation seconds since start (wall time x real_time_factor)."""
        if not self.started:
            return 0.0
        return (time.monotonic() - self._wall0) * self.sim.real_time_factor

    async def sleep_until_sim(self, t_s: float) -> None:
        dt = (t_s - self.sim_time_s()) / self.sim.real_time_factor
        await asyncio.sleep(max(0.0, dt))

    # ------------------------------------------------------------------ truth / events
    def event(self, name: str, **fields: Any) -> None:
        rec = {"t": time.time(), "event": name, **fields}
        with self._events_lock:
            self.events.append(rec)
            if len(self.events) > 10000:
                del self.events[:1000]
        if self.truth_dir is not None and self._truth_writer is not None:
            self._events_writer.append(rec)

    def events_named(self, name: str) -> list[dict[str, Any]]:
        with self._events_lock:
            return [e for e in self.events if e["event"] == name]

    def true_T_world_cam(self, i: int) -> np.ndarray:
        """(4, 4) true OpenCV camera-to-world pose of UAV ``i`` now (body attitude x mount)."""
        from n3dr.geometry import make_T, rpy_to_R

        v = self.firmware[i].veh
        return make_T(rpy_to_R(v.roll_rad, v.pitch_rad, v.yaw_rad), v.pos_m) @ self.T_body_cam

    def record_truth_frame(self, i: int, index: int, t_send: float, t_capture: float, t_sim: float, pos: np.ndarray,
                           T_world_cam: np.ndarray, fault: str | None, img: np.ndarray) -> None:
        if self._truth_writer is None:
            return
        rec = {"uav": i, "index": index, "t": t_send, "t_capture": t_capture, "t_sim_s": round(t_sim, 4),
               "position_m": [float(x) for x in pos], "T_world_cam": np.asarray(T_world_cam).tolist()}
        if fault:
            rec["fault"] = fault
        if self.sim.write_truth_images and self.truth_dir is not None:
            from n3dr.session import atomic_write_image

            rel = f"images/uav{i}/{index:05d}.png"
            atomic_write_image(self.truth_dir / rel, img if img.ndim == 2 else img[..., ::-1])
            rec["file"] = rel
        self._truth_writer.append(rec)

    # ------------------------------------------------------------------ async lifecycle
    async def astart(self) -> None:
        """Bind every socket and start the tasks in the running loop; returns once all listen."""
        from n3dr.session import JsonlWriter

        loop = asyncio.get_running_loop()
        self._loop = loop
        if self.truth_dir is not None:
            from n3dr.sim.dataset import write_object_truth

            self.truth_dir.mkdir(parents=True, exist_ok=True)
            await loop.run_in_executor(None, lambda: write_object_truth(self.truth_dir, self.sim.scene, seed=self.sim.seed))
            self._truth_writer = JsonlWriter(self.truth_dir / "frames.jsonl", fsync=False)
            self._events_writer = JsonlWriter(self.truth_dir / "events.jsonl", fsync=False)
        host = self.sim.host
        what = ""
        try:
            for i in range(self.n):
                what = f"UDP port {self.req_crtp_ports[i]} (UAV {i} radio)"
                tr, proto = await loop.create_datagram_endpoint(lambda i=i: _CrtpProtocol(self, i),
                                                                local_addr=(host, self.req_crtp_ports[i]))
                self._protocols.append(proto)
                self.crtp_ports.append(tr.get_extra_info("sockname")[1])
                if self.with_cameras:
                    what = f"TCP port {self.req_cpx_ports[i]} (UAV {i} camera)"
                    cam = _Camera(self, i)
                    cam.server = await asyncio.start_server(cam.on_client, host, self.req_cpx_ports[i], backlog=1)
                    self.cpx_ports.append(cam.server.sockets[0].getsockname()[1])
                    self._cameras.append(cam)
        except OSError as e:
            await self.astop()
            raise SimError(f"virtual lab cannot bind {host} {what}: {e.strerror or e}",
                           hint="choose other ports (--crtp-base-port/--cpx-base-port, 0 = free ports) "
                                "or stop the other lab") from None
        if self.req_natnet_port is not None:
            from n3dr.sim.natnet import NatNetPeer

            self.natnet = NatNetPeer(self.rigid_body_names, self.mocap_pose, host=host, command_port=self.req_natnet_port,
                                     data_port=0 if self.req_natnet_port == 0 else self.req_natnet_port + 1)
            try:
                await self.natnet.start()
            except OSError as e:
                await self.astop()
                raise SimError(f"virtual lab cannot bind {host} UDP port {self.req_natnet_port} (NatNet): {e.strerror or e}",
                               hint="--natnet-port 0 picks a free port") from None
        # build each camera's renderer (ray-casting BVH) before reporting ready
        await asyncio.gather(*(loop.run_in_executor(c.pool, c.warm_up) for c in self._cameras))
        self._wall0 = time.monotonic()
        self.started = True
        self._tasks.append(asyncio.create_task(self._physics()))
        for cam in self._cameras:
            cam.task = asyncio.create_task(cam.run())
            self._tasks.append(cam.task)
        if self.natnet is not None:
            self._tasks.append(asyncio.create_task(self._mocap_stream()))
        self.event("lab_ready", uris=self.uris, cpx_ports=self.cpx_ports)

    async def astop(self) -> None:
        for t in self._tasks:
            t.cancel()
        for t in self._tasks:
            with contextlib.suppress(asyncio.CancelledError, Exception):  # shutting down
                await t
        self._tasks.clear()
        for p in self._protocols:
            if p.transport is not None:
                p.transport.close()
        if self.natnet is not None:
            self.natnet.close()
            self.natnet = None
        for cam in self._cameras:
            if cam.writer is not None:
                cam.writer.close()
            if cam.server is not None:
                cam.server.close()
            cam.pool.shutdown(wait=False, cancel_futures=True)
        for i, cam in enumerate(self._cameras):  # what each AI-deck sent, skipped (busy) and held back (overrun)
            self.event("camera_stats", uav=i, **asdict(cam.stats))
        for w in (self._truth_writer, getattr(self, "_events_writer", None)):
            if w is not None:
                w.close()
        self._truth_writer = None
        self.started = False

    async def __aenter__(self) -> VirtualLab:
        await self.astart()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.astop()

    async def _physics(self) -> None:
        dt = 1.0 / self.sim.physics_rate_hz
        t = 0.0
        while True:
            now = self.sim_time_s()
            steps = 0
            while t + dt <= now and steps < 50:
                t += dt
                steps += 1
                self._sim_t = t
                for i, fw in enumerate(self.firmware):
                    fw.mocap_ok = not self.faults.mocap_down(i, t)
                    fw.uwb_ok = not self.faults.uwb_down(i, t)
                    fw.est.extra_outlier_rate_hz = self.faults.uwb_outlier_rate_hz(i)
                    fw.bat.extra_sag_v = self.faults.battery_sag_v(i)
                    if not fw.veh.motor_failed and self.faults.motor_failed(i, t):
                        fw.veh.fail_motor()
                        self.event("motor_failure", uav=i, t_sim_s=round(t, 3), position_m=[round(float(x), 3) for x in fw.veh.pos_m],
                                   flying=fw.veh.flying)
                    try:
                        pkts = fw.tick(t, dt)
                    except Exception as e:  # noqa: BLE001 - a firmware bug must not stop the other UAVs
                        self.event("firmware_error", uav=i, error=repr(e))
                        if len(self.events_named("firmware_error")) > 100:
                            raise
                        continue
                    for pkt in pkts:
                        self._protocols[i].send(pkt)
            self.physics_steps += steps
            if steps == 50 and now - t > dt:  # far behind (CPU starved): drop the backlog rather than spiral
                self.physics_dropped_s += now - t
                t = now
            await self.sleep_until_sim(t + dt)

    def mocap_pose(self, i: int) -> tuple[np.ndarray, np.ndarray, bool]:
        """What OptiTrack reports for UAV ``i`` now: the true body pose with sub-millimetre noise; not
        tracked (occluded) during a scripted mocap dropout."""
        from n3dr.geometry import R_to_quat_xyzw, rpy_to_R

        v = self.firmware[i].veh
        std = self.firmware[i].est.p.mocap_std_m
        p = v.pos_m + self.mocap_rng.normal(0.0, std, 3)
        q = R_to_quat_xyzw(rpy_to_R(v.roll_rad, v.pitch_rad, v.yaw_rad))
        return p, q, not self.faults.mocap_down(i, self._sim_t)

    async def _mocap_stream(self) -> None:
        period = 1.0 / self.sim.mocap_rate_hz
        t = self.sim_time_s()
        while True:
            t += period
            await self.sleep_until_sim(t)
            self.natnet.send_frame(self.sim_time_s())

    # ------------------------------------------------------------------ thread lifecycle
    def start(self, timeout_s: float = 30.0) -> VirtualLab:
        """Run the lab on a background thread with its own loop; returns when it listens."""
        if self._thread is not None:
            raise SimError("virtual lab already started")
        ready = concurrent.futures.Future()

        def main() -> None:
            loop = asyncio.new_event_loop()
            self._loop = loop
            asyncio.set_event_loop(loop)

            async def boot() -> None:
                try:
                    await self.astart()
                    ready.set_result(True)
                except BaseException as e:  # noqa: BLE001 - handed to the caller
                    ready.set_exception(e)

            loop.run_until_complete(boot())
            if ready.exception() is None:
                loop.run_forever()
                loop.run_until_complete(self.astop())
            loop.close()

        self._thread = threading.Thread(target=main, name="n3dr-virtual-lab", daemon=True)
        self._thread.start()
        try:
            ready.result(timeout=timeout_s)
        except BaseException:
            self._thread.join(timeout=5)
            self._thread = None
            raise
        return self

    def stop(self) -> None:
        """Stop a lab started with :meth:`start` (sockets closed, truth flushed)."""
        if self._thread is None or self._loop is None:
            return
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(timeout=10)
        self._thread = None

    def __enter__(self) -> VirtualLab:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ------------------------------------------------------------------ test / tooling hooks
    def call(self, fn, *args, timeout_s: float = 5.0):
        """Run ``fn(*args)`` on the lab's loop thread (so it does not race the physics) and return its result."""
        if self._loop is None or self._thread is None:
            return fn(*args)

        async def run():
            return fn(*args)

        return asyncio.run_coroutine_threadsafe(run(), self._loop).result(timeout_s)

    def teleport(self, i: int, position_m, yaw_rad: float = 0.0, *, hover: bool = True) -> None:
        """Put UAV ``i`` at ``position_m`` (hovering there when ``hover``) — a debugging/test aid,
        not something a drone can do; the estimator follows at once."""
        def do() -> None:
            v = self.firmware[i].veh
            v.pos_m = np.array(position_m, float)
            v.vel_mps = np.zeros(3)
            v.yaw_rad = float(yaw_rad)
            v.segment = None
            v.crashed = v.tumbled = False
            v.motors_on = v.flying = bool(hover)
            v.ref = (np.array([*v.pos_m, v.yaw_rad]), np.zeros(4), np.zeros(4)) if hover else None
            self.firmware[i].est_pos = v.pos_m.copy()

        self.call(do)

    # ------------------------------------------------------------------ info
    @property
    def uris(self) -> list[str]:
        return [f"udp://{self.sim.host}:{p}" for p in self.crtp_ports]

    def ready_info(self) -> dict[str, Any]:
        return {"status": "ready", "uavs": self.n, "uris": self.uris, "cpx_host": self.sim.host,
                "cpx_ports": self.cpx_ports, "scene": self.sim.scene, "positioning": self.positioning,
                "truth_dir": str(self.truth_dir) if self.truth_dir else None,
                "start_positions_m": [[round(float(c), 4) for c in s] for s in self.start_positions_m],
                "real_time_factor": self.sim.real_time_factor,
                "natnet_port": self.natnet.command_port if self.natnet is not None else None,
                "rigid_bodies": self.rigid_body_names}

    def ready_line(self) -> str:
        """The single line ``n3dr sim`` prints once everything listens (``ready`` + JSON)."""
        return "ready " + json.dumps(self.ready_info(), separators=(",", ":"))

    def achieved_rtf(self, wall_s: float, steps_before: int = 0) -> float:
        """Simulated seconds actually computed per wall second over the last ``wall_s``."""
        return (self.physics_steps - steps_before) / self.sim.physics_rate_hz / max(wall_s, 1e-9)

    def link_stats(self) -> list[dict[str, int]]:
        return [{"rx": p.rx, "tx": p.tx} for p in self._protocols]

    def camera_stats(self) -> list[CameraStats]:
        return [c.stats for c in self._cameras]


def _detach_from_parent() -> None:  # pragma: no cover - runs in the child before exec
    """Own process group (a terminal's Ctrl-C reaches the daemon, which lands the drones first) and
    SIGTERM when the parent dies (a daemon killed with SIGKILL leaves no lab behind; Linux only)."""
    import ctypes
    import os
    import signal

    os.setsid()
    with contextlib.suppress(Exception):
        ctypes.CDLL(None).prctl(1, int(signal.SIGTERM))  # PR_SET_PDEATHSIG


def spawn_lab(args: list[str] | tuple[str, ...] = (), *, timeout_s: float = 60.0, detach: bool = False):
    """Start ``python -m n3dr sim ARGS`` as a child process and wait for its ``ready`` line.

    Returns ``(subprocess.Popen, ready info dict)``. Stop it with ``proc.send_signal(SIGTERM)``
    then ``proc.wait()``. Pass ``--crtp-base-port 0 --cpx-base-port 0`` for free ports.
    ``detach``: the lab gets its own process group (Ctrl-C in the terminal does not stop it under
    the drones) and is terminated when its parent dies.
    Raises :class:`SimError` with the child's last stderr line if it exits or stays silent.
    """
    import os
    import selectors
    import subprocess
    import sys

    proc = subprocess.Popen([sys.executable, "-m", "n3dr", "sim", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"},
                            preexec_fn=_detach_from_parent if detach else None)
    sel = selectors.DefaultSelector()
    sel.register(proc.stdout, selectors.EVENT_READ)
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if not sel.select(max(0.0, t_end - time.monotonic())):
            break
        line = proc.stdout.readline()
        if not line:
            break
        if line.startswith("ready "):
            return proc, json.loads(line[len("ready "):])
    if proc.poll() is None:
        proc.kill()
    err = (proc.stderr.read() if proc.stderr else "").strip().splitlines()
    raise SimError("the virtual lab process did not become ready" + (f": {err[-1]}" if err else ""))
