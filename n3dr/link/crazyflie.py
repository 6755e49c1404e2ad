"""cflib → asyncio bridge for one Crazyflie (radio:// in the lab, udp:// in the virtual lab).

cflib runs its own threads and fires callbacks on them; this module only ever hands data
to the event loop with ``loop.call_soon_threadsafe`` and runs cflib's blocking calls on a
per-drone single-thread executor (which keeps command order). Every command has a timeout
and raises :class:`UavCommandError` on failure instead of returning a flag.

Telemetry (``stateEstimate.*`` position/attitude, battery, supervisor) arrives through two
log blocks and lands in :attr:`UavLink.latest` and in a bounded drop-oldest queue. Each sample is
stamped with the host time of its *firmware* timestamp (:class:`FirmwareClock`: the log's ms clock
plus the smallest recent arrival offset), so radio latency jitter and packets arriving in a burst
do not shift where a pose lies in time.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

from n3dr.errors import N3drError

T = TypeVar("T")

_drivers_ready = False


def init_drivers() -> None:
    """``cflib.crtp.init_drivers()`` once per process (it registers the udp:// driver too)."""
    global _drivers_ready
    if not _drivers_ready:
        import cflib.crtp

        cflib.crtp.init_drivers()
        _drivers_ready = True


class UavCommandError(N3drError):
    """A drone command failed or timed out."""

    def __init__(self, uri: str, command: str, reason: str) -> None:
        super().__init__(f"{uri}: {command} failed: {reason}")
        self.uri = uri
        self.command = command
        self.reason = reason


class FirmwareClock:
    """Firmware log timestamps (24-bit ms, wrapping) → host monotonic seconds.

    A log packet reaches the host some transport delay after its timestamp: ``arrival − ts`` is the
    clock offset plus that delay. The smallest value over the last ``window_s`` (a sliding minimum)
    is the offset plus the *least* delay, so ``ts + min`` stamps every sample as if it had come
    through an idle link: a late or bunched packet keeps its true place in time. The window follows
    clock drift (crystals: tens of ppm → < 1 ms over 5 s); a jump of the firmware clock (reboot)
    restarts it.
    """

    WRAP_MS = 1 << 24

    def __init__(self, window_s: float = 5.0, jump_s: float = 1.0) -> None:
        self.window_s = window_s
        self.jump_s = jump_s
        self._mins: deque[tuple[float, float]] = deque()  # (arrival, offset), offsets increasing
        self._last_ms: int | None = None
        self._base_ms = 0

    def host_time(self, t_arrival: float, ts_ms: int) -> float:
        if self._last_ms is not None and ts_ms < self._last_ms - self.WRAP_MS // 2:
            self._base_ms += self.WRAP_MS  # the 24-bit clock wrapped
        self._last_ms = ts_ms
        t_fw = (self._base_ms + ts_ms) / 1000.0
        off = t_arrival - t_fw
        if self._mins and (off < self._mins[0][1] - self.jump_s or off > self._mins[0][1] + self.jump_s):
            self._mins.clear()  # the firmware clock jumped (reboot, or a link silent for a long time)
            self._base_ms, self._last_ms = 0, ts_ms
            t_fw = ts_ms / 1000.0
            off = t_arrival - t_fw
        while self._mins and self._mins[-1][1] >= off:
            self._mins.pop()
        self._mins.append((t_arrival, off))
        while self._mins[0][0] < t_arrival - self.window_s:
            self._mins.popleft()
        return t_fw + self._mins[0][1]


@dataclass(frozen=True)
class Telemetry:
    """One state-estimate sample (world frame, metres, radians)."""

    t_mono: float
    """Host monotonic time of the sample (its firmware timestamp mapped by :class:`FirmwareClock`)."""
    t_cf_ms: int
    position_m: tuple[float, float, float]
    yaw_rad: float
    vbat_v: float | None = None
    battery_level_pct: int | None = None
    pm_state: int | None = None
    supervisor_info: int | None = None
    roll_rad: float = 0.0
    pitch_rad: float = 0.0
    """Body attitude (the firmware logs pitch with the legacy sign; converted here)."""
    var_max_m2: float | None = None
    """Largest of the estimator's position variances ``kalman.varPX/PY/PZ`` (convergence)."""

    @property
    def is_finite(self) -> bool:
        return all(math.isfinite(v) for v in (*self.position_m, self.yaw_rad))


# supervisor.info bits (crazyflie-firmware supervisor.h)
SUPERVISOR_CAN_BE_ARMED = 1 << 0
SUPERVISOR_IS_ARMED = 1 << 1
SUPERVISOR_AUTO_ARM = 1 << 2
SUPERVISOR_CAN_FLY = 1 << 3
SUPERVISOR_IS_FLYING = 1 << 4
SUPERVISOR_IS_TUMBLED = 1 << 5
SUPERVISOR_IS_LOCKED = 1 << 6
SUPERVISOR_IS_CRASHED = 1 << 7


class UavLink:
    """One drone over cflib, driven from asyncio.

    Usage::

        async with UavLink("udp://127.0.0.1:19850", cache_dir=Path("cache")) as uav:
            await uav.start_telemetry(period_ms=20)
            await uav.arm()
            await uav.takeoff(0.5, 2.0)
    """

    def __init__(
        self,
        uri: str,
        *,
        cache_dir: Path | None = None,
        command_timeout_s: float = 5.0,
        connect_timeout_s: float = 15.0,
        telemetry_queue_size: int = 256,
    ) -> None:
        self.uri = uri
        self.cache_dir = cache_dir
        self.command_timeout_s = command_timeout_s
        self.connect_timeout_s = connect_timeout_s
        self.latest: Telemetry | None = None
        self.telemetry: asyncio.Queue[Telemetry] = asyncio.Queue(maxsize=telemetry_queue_size)
        self.link_lost = asyncio.Event()
        self.link_lost_reason: str | None = None
        self._cf: Any = None
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix=f"cf-{uri}")
        self._loop: asyncio.AbstractEventLoop | None = None
        self._battery: dict[str, Any] = {}
        self._log_configs: list[Any] = []

    # -- plumbing
    async def _call(self, command: str, fn: Callable[[], T], timeout_s: float | None = None) -> T:
        loop = asyncio.get_running_loop()
        fut = loop.run_in_executor(self._executor, fn)
        try:
            return await asyncio.wait_for(fut, timeout_s or self.command_timeout_s)
        except asyncio.TimeoutError:
            raise UavCommandError(self.uri, command, f"no completion within {timeout_s or self.command_timeout_s:.1f} s") from None
        except UavCommandError:
            raise
        except Exception as e:
            raise UavCommandError(self.uri, command, f"{type(e).__name__}: {e}") from None

    def _post(self, fn: Callable[..., None], *args: Any) -> None:
        loop = self._loop
        if loop is not None and not loop.is_closed():
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(fn, *args)

    # -- lifecycle
    async def connect(self) -> None:
        """Open the link and wait until all parameters are downloaded (``fully_connected``)."""
        from cflib.crazyflie import Crazyflie

        init_drivers()
        self._loop = asyncio.get_running_loop()
        cache = str(self.cache_dir) if self.cache_dir is not None else None
        if self.cache_dir is not None:
            self.cache_dir.mkdir(parents=True, exist_ok=True)
        self._cf = cf = Crazyflie(rw_cache=cache)
        done: asyncio.Future[None] = self._loop.create_future()

        def ok(_uri: str) -> None:
            self._post(lambda: done.done() or done.set_result(None))

        def failed(_uri: str, msg: str) -> None:
            self._post(lambda: done.done() or done.set_exception(UavCommandError(self.uri, "connect", msg)))

        def lost(_uri: str, msg: str) -> None:
            def mark() -> None:
                self.link_lost_reason = msg
                self.link_lost.set()

            self._post(mark)

        cf.fully_connected.add_callback(ok)
        cf.connection_failed.add_callback(failed)
        cf.connection_lost.add_callback(lost)
        cf.open_link(self.uri)
        try:
            await asyncio.wait_for(done, self.connect_timeout_s)
        except asyncio.TimeoutError:
            await self.close()
            raise UavCommandError(self.uri, "connect", f"not connected within {self.connect_timeout_s:.0f} s") from None
        except UavCommandError:
            await self.close()
            raise

    async def close(self) -> None:
        cf = self._cf
        if cf is not None:
            self._cf = None
            with contextlib.suppress(Exception):
                await asyncio.wait_for(asyncio.get_running_loop().run_in_executor(self._executor, cf.close_link), 5.0)
        self._executor.shutdown(wait=False, cancel_futures=True)

    async def __aenter__(self) -> UavLink:
        await self.connect()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    @property
    def cf(self) -> Any:
        if self._cf is None:
            raise UavCommandError(self.uri, "use", "link is not open")
        return self._cf

    # -- telemetry
    async def start_telemetry(self, period_ms: int = 20, battery_period_ms: int = 500) -> None:
        """Start the state-estimate (``period_ms``) and battery/supervisor log blocks."""
        from cflib.crazyflie.log import LogConfig

        state = LogConfig(name="n3dr_state", period_in_ms=period_ms)
        for v in ("stateEstimate.x", "stateEstimate.y", "stateEstimate.z", "stateEstimate.yaw"):
            state.add_variable(v, "float")
        # attitude as half floats: 20 of the 26 bytes a log block may carry
        state.add_variable("stateEstimate.roll", "FP16")
        state.add_variable("stateEstimate.pitch", "FP16")
        power = LogConfig(name="n3dr_power", period_in_ms=battery_period_ms)
        power.add_variable("pm.vbat", "float")
        power.add_variable("pm.batteryLevel", "uint8_t")
        power.add_variable("pm.state", "int8_t")
        power.add_variable("supervisor.info", "uint16_t")
        for v in ("kalman.varPX", "kalman.varPY", "kalman.varPZ"):
            power.add_variable(v, "float")

        clock = FirmwareClock()

        def on_state(ts: int, data: dict[str, float], _lc: Any) -> None:
            b = self._battery
            sample = Telemetry(
                clock.host_time(time.monotonic(), ts), ts,
                (data["stateEstimate.x"], data["stateEstimate.y"], data["stateEstimate.z"]),
                math.radians(data["stateEstimate.yaw"]),  # the log is in degrees
                b.get("pm.vbat"), b.get("pm.batteryLevel"), b.get("pm.state"), b.get("supervisor.info"),
                math.radians(data.get("stateEstimate.roll", 0.0)),
                -math.radians(data.get("stateEstimate.pitch", 0.0)),  # legacy sign in the log
                max((b[k] for k in ("kalman.varPX", "kalman.varPY", "kalman.varPZ") if k in b), default=None),
            )
            self._post(self._push, sample)

        def on_power(_ts: int, data: dict[str, Any], _lc: Any) -> None:
            self._battery = dict(data)

        def setup() -> None:
            for lc, cb in ((state, on_state), (power, on_power)):
                self.cf.log.add_config(lc)
                lc.data_received_cb.add_callback(cb)
                lc.start()
                self._log_configs.append(lc)

        await self._call("start_telemetry", setup)

    def _push(self, sample: Telemetry) -> None:
        self.latest = sample
        if self.telemetry.full():  # drop-oldest: telemetry is a stream, the newest matters
            with contextlib.suppress(asyncio.QueueEmpty):
                self.telemetry.get_nowait()
        self.telemetry.put_nowait(sample)

    async def wait_telemetry(self, timeout_s: float = 5.0) -> Telemetry:
        """The next state sample after now."""
        start = time.monotonic()
        while True:
            if self.latest is not None and self.latest.t_mono >= start:
                return self.latest
            if time.monotonic() - start > timeout_s:
                raise UavCommandError(self.uri, "telemetry", f"no state estimate within {timeout_s:.1f} s")
            await asyncio.sleep(0.01)

    # -- params and estimator
    async def set_param(self, name: str, value: Any) -> None:
        await self._call(f"set_param {name}", lambda: self.cf.param.set_value(name, value))

    async def get_param(self, name: str) -> str:
        return await self._call(f"get_param {name}", lambda: self.cf.param.get_value(name, timeout=self.command_timeout_s))

    async def reset_estimator(self, timeout_s: float = 20.0) -> None:
        from cflib.utils.reset_estimator import reset_estimator

        await self._call("reset_estimator", lambda: reset_estimator(self.cf), timeout_s)

    # -- commands (high-level commander, supervisor)
    async def arm(self, armed: bool = True) -> None:
        await self._call("arm", lambda: self.cf.supervisor.send_arming_request(armed))

    async def takeoff(self, height_m: float, duration_s: float, *, wait: bool = True) -> None:
        await self._call("takeoff", lambda: self.cf.high_level_commander.takeoff(height_m, duration_s, yaw=None))
        if wait:
            await asyncio.sleep(duration_s)

    async def go_to(self, x_m: float, y_m: float, z_m: float, yaw_rad: float, duration_s: float, *, relative: bool = False, wait: bool = True) -> None:
        vals = (x_m, y_m, z_m, yaw_rad, duration_s)
        if not all(math.isfinite(v) for v in vals) or duration_s <= 0:
            raise UavCommandError(self.uri, "go_to", f"invalid target {vals}")
        await self._call("go_to", lambda: self.cf.high_level_commander.go_to(x_m, y_m, z_m, yaw_rad, duration_s, relative=relative))
        if wait:
            await asyncio.sleep(duration_s)

    async def land(self, duration_s: float = 2.5, *, height_m: float = 0.0, wait: bool = True) -> None:
        await self._call("land", lambda: self.cf.high_level_commander.land(height_m, duration_s, yaw=None))
        if wait:
            await asyncio.sleep(duration_s)

    async def stop_motors(self) -> None:
        await self._call("stop", lambda: self.cf.high_level_commander.stop())

    async def emergency_stop(self) -> None:
        await self._call("emergency_stop", lambda: self.cf.supervisor.send_emergency_stop())

    async def send_extpose(self, position_m: tuple[float, float, float], quat_xyzw: tuple[float, float, float, float]) -> None:
        await self._call("send_extpose", lambda: self.cf.extpos.send_extpose(*position_m, *quat_xyzw))
