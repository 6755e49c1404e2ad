"""OptiTrack positioning through the ``motioncapture`` package: poses → ``send_extpose`` per UAV.

One ``motioncapture.connect("optitrack", …)`` client (IMRCLab/libmotioncapture's NatNet backend)
serves every rigid body; it runs on its own thread (``waitForNextFrame`` releases the GIL) and
hands each frame to the loop with ``call_soon_threadsafe``. Per UAV a forwarder task sends the
newest pose of its rigid body (``mocap_name``, else its name) with ``UavLink.send_extpose``
(newest wins: a pose that arrives while the previous one is being sent replaces any older
waiting one). The forwarded rate is measured over 1 s windows (shown on the dashboard and checked
before take-off); no pose for ``mission.flight.mocap_stale_s`` is a stale stream — a fault.

``motioncapture``'s connect blocks, holding the GIL, until Motive answers; so the command port is
probed first with a plain ``NAT_CONNECT`` under a timeout, and a silent server is an error
instead of a frozen daemon.
"""

from __future__ import annotations

import asyncio
import contextlib
import socket
import struct
import threading
import time
from dataclasses import dataclass, field
from typing import Any

from n3dr.errors import N3drError
from n3dr.geometry import quat_xyzw_to_rpy
from n3dr.link.crazyflie import Telemetry
from n3dr.link.hub import PoseHistory


class MocapError(N3drError):
    """The OptiTrack stream cannot be used (no answer, motioncapture failed)."""


@dataclass
class BodyFeed:
    name: str
    latest: tuple[tuple[float, float, float], tuple[float, float, float, float], float] | None = None
    """(position_m, quat_xyzw, t_mono) of the newest pose received."""
    new: asyncio.Event = field(default_factory=asyncio.Event)
    history: PoseHistory = field(default_factory=PoseHistory)
    """Every pose received (host time of its arrival): where the recorder looks an image's pose up."""
    forwarded: int = 0
    rate_hz: float = 0.0
    _window: list[float] = field(default_factory=list)

    def count(self, t: float) -> None:
        self.forwarded += 1
        self._window.append(t)
        while self._window and t - self._window[0] > 1.0:
            self._window.pop(0)
        self.rate_hz = float(len(self._window))

    def age_s(self, now: float) -> float:
        return float("inf") if self.latest is None else now - self.latest[2]


def probe_natnet(host: str, port: int, timeout_s: float) -> None:
    """Raise :class:`MocapError` unless a NatNet server answers ``NAT_CONNECT`` on ``host:port``."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.settimeout(timeout_s)
        try:
            s.sendto(struct.pack("<HH", 0, 0), (host, port))
            data, _ = s.recvfrom(4096)
        except OSError as e:
            raise MocapError(f"OptiTrack: no NatNet answer from {host}:{port} within {timeout_s:.1f} s ({type(e).__name__})",
                             hint="is Motive streaming (Edit > Settings > Streaming), is mission.mocap_host right?") from None
    if len(data) < 4 or struct.unpack("<H", data[:2])[0] != 1:
        raise MocapError(f"OptiTrack: {host}:{port} answered, but not with NatNet server info")


class MocapFeed:
    """See the module docstring. ``names[i]`` is UAV i's rigid body."""

    def __init__(self, host: str, names: list[str], *, command_port: int = 1510, interface_ip: str = "0.0.0.0",
                 connect_timeout_s: float = 3.0) -> None:
        self.host, self.command_port, self.interface_ip = host, command_port, interface_ip
        self.connect_timeout_s = connect_timeout_s
        self.bodies = [BodyFeed(n) for n in names]
        self._by_name = {b.name: b for b in self.bodies}
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self.frames = 0
        self.error: str | None = None
        self.version: str | None = None

    async def start(self) -> None:
        await asyncio.to_thread(probe_natnet, self.host, self.command_port, self.connect_timeout_s)
        loop = asyncio.get_running_loop()
        ready: asyncio.Future[None] = loop.create_future()

        def post(fn: Any, *a: Any) -> None:
            with contextlib.suppress(RuntimeError):  # the loop closed
                loop.call_soon_threadsafe(fn, *a)

        def run() -> None:
            try:
                import motioncapture

                mc = motioncapture.connect("optitrack", {"hostname": self.host, "interface_ip": self.interface_ip,
                                                         "port_command": str(self.command_port)})
            except Exception as e:  # noqa: BLE001 - handed to the loop
                err = MocapError(f"OptiTrack: motioncapture failed: {e}")
                post(lambda: ready.done() or ready.set_exception(err))
                return
            post(lambda: ready.done() or ready.set_result(None))
            while not self._stop.is_set():
                try:
                    mc.waitForNextFrame()
                    poses = [(n, tuple(float(v) for v in rb.position),
                              (float(rb.rotation.x), float(rb.rotation.y), float(rb.rotation.z), float(rb.rotation.w)))
                             for n, rb in mc.rigidBodies.items()]
                except Exception as e:  # noqa: BLE001
                    post(setattr, self, "error", f"{type(e).__name__}: {e}")
                    return
                post(self._on_frame, poses, time.monotonic())

        self._thread = threading.Thread(target=run, name="n3dr-mocap", daemon=True)
        self._thread.start()
        await asyncio.wait_for(ready, self.connect_timeout_s + 5.0)

    def _on_frame(self, poses: list[tuple[str, tuple, tuple]], t: float) -> None:
        self.frames += 1
        for name, p, q in poses:
            b = self._by_name.get(name)
            if b is not None:
                b.latest = (p, q, t)  # type: ignore[assignment]
                b.new.set()
                roll, pitch, yaw = quat_xyzw_to_rpy(q)
                b.history.add(Telemetry(t, 0, p, yaw, roll_rad=roll, pitch_rad=pitch))

    async def forward(self, i: int, link: Any) -> None:
        """Send UAV ``i``'s newest pose to its drone for ever (newest wins)."""
        from n3dr.mission.recorder import cancel_requested

        b = self.bodies[i]
        while not cancel_requested():  # send_extpose's wait_for may swallow a cancellation (3.11)
            await b.new.wait()
            b.new.clear()
            if b.latest is None:
                continue
            p, q, _ = b.latest
            try:
                await link.send_extpose(p, q)
            except N3drError:  # the link is down: the pose feed marks the UAV lost; keep trying
                await asyncio.sleep(0.1)
                continue
            b.count(time.monotonic())

    def stop(self) -> None:
        self._stop.set()  # the thread ends after its next frame (a daemon thread: never waited for)
