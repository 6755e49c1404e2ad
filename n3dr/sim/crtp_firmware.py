"""Simulated Crazyflie firmware: CRTP packets in, CRTP packets out (transport-free).

:class:`SimFirmware` answers exactly what real, unmodified cflib (>= 0.1.32) asks during
``open_link`` and flight: link source and protocol version 12, log and param TOC v2 with
CRC32s (so cflib's TOC cache works), param read/write/misc, memory count (zero memories),
echo pings, log blocks (create/append/start/stop/delete/reset, 10-2540 ms, 16 blocks of
<= 26 bytes, 24-bit ms timestamps), the high-level commander (takeoff/land/go_to v2/stop),
external position/pose (port 6), supervisor (arm, recover, emergency stop and its 1000 ms
watchdog, state bitfield) and the low-level setpoint stop cflib sends on close.

The transport (one CRTP packet per UDP datagram) lives in :mod:`n3dr.sim.lab`.
A packet is ``bytes``: header ``(port << 4) | 0x0C | channel`` followed by <= 30 bytes.
"""

from __future__ import annotations

import math
import struct
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from n3dr.sim.dynamics import Battery, Vehicle
from n3dr.sim.estimator import Estimator

PROTOCOL_VERSION = 12
LOG_MAX_BLOCKS = 16
LOG_MAX_OPS = 128
LOG_MAX_LEN = 26
ESTOP_WATCHDOG_S = 1.0

# errno values the firmware uses in log replies
ENOENT, E2BIG, ENOMEM, EEXIST, EINVAL = 2, 7, 12, 17, 22

# log TOC types: id -> struct format
_LOG_FMT = {1: "<B", 2: "<H", 3: "<I", 4: "<b", 5: "<h", 6: "<i", 7: "<f", 8: "<e"}
# param TOC types: id -> struct format
_PARAM_FMT = {0x08: "<B", 0x09: "<H", 0x0A: "<I", 0x0B: "<Q", 0x00: "<b", 0x01: "<h", 0x02: "<i", 0x03: "<q",
              0x05: "<e", 0x06: "<f", 0x07: "<d"}
PARAM_RO = 0x40

# supervisor bits (cflib/crazyflie/supervisor.py)
BIT_CAN_BE_ARMED, BIT_IS_ARMED, BIT_IS_AUTO_ARMED, BIT_CAN_FLY, BIT_IS_FLYING = 0, 1, 2, 3, 4
BIT_IS_TUMBLED, BIT_IS_LOCKED, BIT_IS_CRASHED = 5, 6, 7
BIT_HL_CONTROL_ACTIVE, BIT_HL_TRAJ_FINISHED, BIT_HL_CONTROL_DISABLED = 8, 9, 10


def header(port: int, channel: int) -> int:
    return ((port & 0x0F) << 4) | 0x0C | (channel & 0x03)


def parse_header(h: int) -> tuple[int, int]:
    return (h >> 4) & 0x0F, h & 0x03


@dataclass
class LogBlock:
    block_id: int
    ops: list[tuple[int, int]] = field(default_factory=list)  # (var id, fetch type)
    period_s: float = 0.1
    running: bool = False
    next_s: float = 0.0

    def size(self) -> int:
        return sum(struct.calcsize(_LOG_FMT[t]) for _, t in self.ops)


def _toc_crc(items: list[tuple[int, str, str]]) -> int:
    blob = b"".join(bytes([t]) + f"{g}.{n}".encode() + b"\0" for t, g, n in items)
    return zlib.crc32(blob) & 0xFFFFFFFF


class SimFirmware:
    """One simulated Crazyflie's firmware state machine.

    ``handle(packet, t_s)`` returns the reply packets; ``tick(t_s, dt_s)`` advances physics,
    estimator, battery and watchdogs and returns due log-data packets. ``t_s`` is simulation
    time since the lab started. Not thread-safe: the lab calls both from one thread.
    """

    def __init__(self, vehicle: Vehicle, estimator: Estimator, battery: Battery, *, positioning: str,
                 require_arming: bool = False, on_event: Callable[[str, dict], None] | None = None) -> None:
        self.veh = vehicle
        self.est = estimator
        self.bat = battery
        self.positioning = positioning
        self.require_arming = require_arming
        self.armed = not require_arming
        self.locked = False
        self.on_event = on_event or (lambda event, fields: None)
        self.t_s = 0.0
        self.est_pos = vehicle.pos_m.copy()
        self.est_yaw = vehicle.yaw_rad
        self.est_vel = np.zeros(3)
        self.ext_pos: np.ndarray | None = None
        self.ext_quat: np.ndarray | None = None
        self.ext_t_s = -1e9
        self.mocap_ok = True
        self.uwb_ok = True
        self.estop_watchdog_last_s: float | None = None
        self.low_level_override = False
        self.log_blocks: dict[int, LogBlock] = {}
        self.bad_packets = 0
        self.toc_item_requests = 0
        """How many TOC items were fetched (tests check that cflib's TOC cache avoids them)."""
        self._build_tocs()

    # ------------------------------------------------------------------ TOCs
    def _build_tocs(self) -> None:
        f, u8, u16, i8 = 7, 1, 2, 4
        log = [(f, "stateEstimate", n) for n in ("x", "y", "z", "roll", "pitch", "yaw", "qx", "qy", "qz", "qw",
                                                 "vx", "vy", "vz")]
        log += [(f, "pm", "vbat"), (u16, "pm", "vbatMV"), (u8, "pm", "batteryLevel"), (i8, "pm", "state"),
                (u16, "supervisor", "info"), (f, "kalman", "varPX"), (f, "kalman", "varPY"), (f, "kalman", "varPZ"),
                (f, "stabilizer", "roll"), (f, "stabilizer", "pitch"), (f, "stabilizer", "yaw"),
                (f, "stabilizer", "thrust"), (f, "locSrv", "x"), (f, "locSrv", "y"), (f, "locSrv", "z")]
        self.log_toc = log
        self.log_crc = _toc_crc(log)
        ro = PARAM_RO
        params: list[tuple[int, str, str, float]] = [
            (0x08, "stabilizer", "estimator", 2), (0x08, "stabilizer", "controller", 1),
            (0x08, "kalman", "resetEstimation", 0), (0x08, "loco", "mode", 3 if self.positioning == "loco" else 0),
            (0x06, "locSrv", "extPosStdDev", 0.01), (0x06, "locSrv", "extQuatStdDev", 4.5e-3),
            (0x08, "commander", "enHighLevel", 1), (0x06, "pm", "lowVoltage", 3.2),
            (0x06, "pm", "criticalLowVoltage", 3.0), (0x06, "hlCommander", "vtoff", 0.5),
            (0x06, "hlCommander", "vland", 0.2), (0x08 | ro, "deck", "bcAI", 1),
            (0x08 | ro, "deck", "bcLoco", 1 if self.positioning == "loco" else 0),
            (0x0A | ro, "firmware", "revision0", 0x5133D12), (0x09 | ro, "system", "protocolVersion", PROTOCOL_VERSION),
        ]
        self.param_toc = [(t, g, n) for t, g, n, _ in params]
        self.param_crc = _toc_crc(self.param_toc)
        self.param_values: list[float] = [v for _, _, _, v in params]
        self.param_index = {f"{g}.{n}": i for i, (_, g, n) in enumerate(self.param_toc)}
        self.log_index = {f"{g}.{n}": i for i, (_, g, n) in enumerate(self.log_toc)}

    def param(self, name: str) -> float:
        return self.param_values[self.param_index[name]]

    # ------------------------------------------------------------------ state
    def supervisor_bits(self) -> int:
        v = self.veh
        bits = 0
        if not self.locked and not v.crashed:
            bits |= 1 << BIT_CAN_BE_ARMED
        if self.armed:
            bits |= 1 << BIT_IS_ARMED
        if not self.require_arming:
            bits |= 1 << BIT_IS_AUTO_ARMED
        if self.armed and not self.locked and not v.crashed and not v.tumbled:
            bits |= 1 << BIT_CAN_FLY
        if v.flying and v.motors_on:
            bits |= 1 << BIT_IS_FLYING
        if v.tumbled:
            bits |= 1 << BIT_IS_TUMBLED
        if self.locked:
            bits |= 1 << BIT_IS_LOCKED
        if v.crashed:
            bits |= 1 << BIT_IS_CRASHED
        if v.segment is not None or (v.motors_on and v.ref is not None):
            bits |= 1 << BIT_HL_CONTROL_ACTIVE
        if v.segment is None:
            bits |= 1 << BIT_HL_TRAJ_FINISHED
        if self.low_level_override:
            bits |= 1 << BIT_HL_CONTROL_DISABLED
        return bits

    def _log_value(self, var_id: int) -> float:
        _, g, n = self.log_toc[var_id]
        v = self.veh
        if g == "stateEstimate":
            if n in ("x", "y", "z"):
                return float(self.est_pos["xyz".index(n)])
            if n in ("vx", "vy", "vz"):
                return float(self.est_vel["xyz".index(n[1])])
            if n == "roll":
                return math.degrees(v.roll_rad)
            if n == "pitch":
                return -math.degrees(v.pitch_rad)  # the firmware logs pitch with the legacy sign
            if n == "yaw":
                return math.degrees(self.est_yaw)
            from n3dr.geometry import R_to_quat_xyzw, rpy_to_R

            q = R_to_quat_xyzw(rpy_to_R(v.roll_rad, v.pitch_rad, self.est_yaw))
            return float(q["xyzw".index(n[1])])
        if g == "pm":
            on = v.motors_on
            if n == "vbat":
                return self.bat.vbat(on)
            if n == "vbatMV":
                return int(self.bat.vbat(on) * 1000)
            if n == "batteryLevel":
                return self.bat.level_pct(on)
            return self.bat.state
        if g == "supervisor":
            return self.supervisor_bits()
        if g == "kalman":
            return float(self.est.var_p)
        if g == "stabilizer":
            if n == "thrust":
                return 36000.0 if v.motors_on else 0.0
            return {"roll": math.degrees(v.roll_rad), "pitch": -math.degrees(v.pitch_rad),
                    "yaw": math.degrees(self.est_yaw)}[n]
        if g == "locSrv":
            src = self.ext_pos if self.ext_pos is not None else np.zeros(3)
            return float(src["xyz".index(n)])
        return 0.0

    def _event(self, name: str, **fields) -> None:
        self.on_event(name, {"t_sim_s": round(self.t_s, 3), **fields})

    # ------------------------------------------------------------------ physics tick
    def tick(self, t_s: float, dt_s: float) -> list[bytes]:
        """Advance by ``dt_s`` to ``t_s``; returns the log-data packets due now."""
        self.t_s = t_s
        v = self.veh
        if self.estop_watchdog_last_s is not None and t_s - self.estop_watchdog_last_s > ESTOP_WATCHDOG_S:
            self.estop_watchdog_last_s = None
            self._emergency_stop("emergency-stop watchdog expired")
        if self.bat.state == 4 and v.motors_on:
            v.stop_motors()
            self._event("battery_shutdown")
        was_crashed = v.crashed
        v.step(t_s, dt_s)
        if v.crashed and not was_crashed:
            self._event("crash", reason=v.crash_reason, position_m=[round(float(x), 3) for x in v.pos_m])
        self.bat.step(dt_s, v.motors_on, self.param("pm.lowVoltage"), self.param("pm.criticalLowVoltage"))
        ext_recent = self.ext_pos is not None and (t_s - self.ext_t_s) < self.est.p.mocap_timeout_s
        if self.positioning == "optitrack":
            ok = self.mocap_ok
        elif self.positioning == "loco":
            ok = self.uwb_ok
        else:
            ok = True
        prev = self.est_pos.copy()
        self.est_pos, self.est_yaw = self.est.update(dt_s, v.pos_m, v.yaw_rad, measurements_ok=ok,
                                                     ext_pos_m=self.ext_pos if ext_recent else None)
        self.est_vel = 0.8 * self.est_vel + 0.2 * (self.est_pos - prev) / max(dt_s, 1e-6) if dt_s > 0 else self.est_vel
        out = []
        for blk in self.log_blocks.values():
            if blk.running and t_s + 1e-9 >= blk.next_s:
                blk.next_s = max(blk.next_s + blk.period_s, t_s)
                out.append(self._log_packet(blk))
        return out

    def _log_packet(self, blk: LogBlock) -> bytes:
        ts = int(self.t_s * 1000) & 0xFFFFFF
        body = bytearray([blk.block_id, ts & 0xFF, (ts >> 8) & 0xFF, (ts >> 16) & 0xFF])
        for var_id, fetch in blk.ops:
            val = self._log_value(var_id)
            fmt = _LOG_FMT[fetch]
            if fmt[-1] in "BHIbhi":
                info = np.iinfo({"B": np.uint8, "H": np.uint16, "I": np.uint32, "b": np.int8, "h": np.int16,
                                 "i": np.int32}[fmt[-1]])
                val = int(min(max(round(val), info.min), info.max))
            body += struct.pack(fmt, val)
        return bytes([header(5, 2)]) + bytes(body)

    def _emergency_stop(self, reason: str) -> None:
        self.veh.stop_motors()
        self.locked = True
        self.armed = False
        self._event("emergency_stop", reason=reason)

    # ------------------------------------------------------------------ packets
    def handle(self, pkt: bytes, t_s: float) -> list[bytes]:
        """Answer one incoming CRTP packet."""
        self.t_s = t_s
        if not pkt:
            return []
        if pkt[0] == 0xFF and len(pkt) == 1:  # cflib scan probe / null packet
            return [b"\xff"]
        port, ch = parse_header(pkt[0])
        data = pkt[1:]
        try:
            fn = {15: self._linkctrl, 13: self._platform, 5: self._log, 2: self._param, 4: self._mem,
                  8: self._hl, 6: self._loc, 3: self._commander, 7: self._commander_generic,
                  9: self._supervisor}.get(port)
            return fn(ch, data) if fn is not None else []
        except (struct.error, IndexError, KeyError, ValueError, UnicodeDecodeError) as e:
            self.bad_packets += 1
            if self.bad_packets <= 20 or self.bad_packets % 1000 == 0:  # bounded: garbage must not flood the journal
                self._event("bad_packet", port=port, channel=ch, error=str(e), count=self.bad_packets)
            return []

    @staticmethod
    def _reply(port: int, ch: int, data: bytes) -> list[bytes]:
        return [bytes([header(port, ch)]) + bytes(data)]

    def _linkctrl(self, ch: int, data: bytes) -> list[bytes]:
        if ch == 0:  # echo (latency pings)
            return self._reply(15, 0, data)
        if ch == 1:  # link source
            return self._reply(15, 1, b"Bitcraze Crazyflie")
        return []

    def _platform(self, ch: int, data: bytes) -> list[bytes]:
        if ch == 1 and data:
            if data[0] == 0:
                return self._reply(13, 1, bytes([0, PROTOCOL_VERSION]))
            if data[0] == 1:
                return self._reply(13, 1, bytes([1]) + b"n3dr-sim")
            if data[0] == 2:  # device type name
                return self._reply(13, 1, bytes([2]) + b"Crazyflie 2.1 (sim)")
        if ch == 0 and data:
            if data[0] == 1 and len(data) >= 2:  # legacy arming
                self._arm(bool(data[1]))
            elif data[0] == 2:
                self._recover()
        return []

    # -- log
    def _log(self, ch: int, data: bytes) -> list[bytes]:
        if ch == 0:
            cmd = data[0]
            if cmd == 3:
                return self._reply(5, 0, struct.pack("<BHIBB", 3, len(self.log_toc), self.log_crc, LOG_MAX_BLOCKS,
                                                     LOG_MAX_OPS))
            if cmd == 2:
                idx = struct.unpack("<H", data[1:3])[0]
                self.toc_item_requests += 1
                if idx >= len(self.log_toc):
                    return []
                t, g, n = self.log_toc[idx]
                return self._reply(5, 0, struct.pack("<BHB", 2, idx, t) + g.encode() + b"\0" + n.encode() + b"\0")
            return []
        if ch != 1:
            return []
        cmd = data[0]
        if cmd == 5:  # reset
            self.log_blocks.clear()
            return self._reply(5, 1, bytes([5, 0, 0]))
        blk_id = data[1]
        if cmd in (6, 7, 0, 1):  # create / append (v2: 16-bit ids; v1: 8-bit)
            v2 = cmd in (6, 7)
            if cmd in (6, 0):
                if blk_id in self.log_blocks:
                    return self._reply(5, 1, bytes([cmd, blk_id, EEXIST]))
                if len(self.log_blocks) >= LOG_MAX_BLOCKS:
                    return self._reply(5, 1, bytes([cmd, blk_id, ENOMEM]))
                blk = LogBlock(blk_id)
            else:
                blk = self.log_blocks.get(blk_id)
                if blk is None:
                    return self._reply(5, 1, bytes([cmd, blk_id, ENOENT]))
            ops = list(blk.ops)
            i, step = 2, (3 if v2 else 2)
            while i + step <= len(data):
                fetch = data[i] & 0x0F
                var_id = struct.unpack("<H", data[i + 1:i + 3])[0] if v2 else data[i + 1]
                if var_id >= len(self.log_toc) or fetch not in _LOG_FMT:
                    return self._reply(5, 1, bytes([cmd, blk_id, ENOENT]))
                ops.append((var_id, fetch))
                i += step
            total_ops = sum(len(b.ops) for b in self.log_blocks.values() if b is not blk) + len(ops)
            trial = LogBlock(blk_id, ops)
            if trial.size() > LOG_MAX_LEN or total_ops > LOG_MAX_OPS:
                return self._reply(5, 1, bytes([cmd, blk_id, E2BIG]))
            blk.ops = ops
            self.log_blocks[blk_id] = blk
            return self._reply(5, 1, bytes([cmd, blk_id, 0]))
        blk = self.log_blocks.get(blk_id)
        if cmd == 2:  # delete
            if blk is None:
                return self._reply(5, 1, bytes([2, blk_id, ENOENT]))
            del self.log_blocks[blk_id]
            return self._reply(5, 1, bytes([2, blk_id, 0]))
        if cmd == 3:  # start, period in 10 ms units
            if blk is None:
                return self._reply(5, 1, bytes([3, blk_id, ENOENT]))
            period = data[2] if len(data) > 2 else 0
            if period < 1:
                return self._reply(5, 1, bytes([3, blk_id, EINVAL]))
            blk.period_s = period * 0.01
            blk.running = True
            blk.next_s = self.t_s + blk.period_s  # first packet one period after start, as the firmware timer
            return self._reply(5, 1, bytes([3, blk_id, 0]))
        if cmd == 4:  # stop
            if blk is None:
                return self._reply(5, 1, bytes([4, blk_id, ENOENT]))
            blk.running = False
            return self._reply(5, 1, bytes([4, blk_id, 0]))
        return []

    # -- params
    def _param_type(self, idx: int) -> int:
        return self.param_toc[idx][0] & ~PARAM_RO & 0xFF

    def _param_fmt(self, idx: int) -> str:
        return _PARAM_FMT[self._param_type(idx)]

    def _param_encode(self, idx: int) -> bytes:
        fmt = self._param_fmt(idx)
        val = self.param_values[idx]
        return struct.pack(fmt, float(val) if fmt[-1] in "efd" else int(val))

    def _param_set(self, idx: int, raw: bytes) -> None:
        fmt = self._param_fmt(idx)
        val = struct.unpack(fmt, raw[: struct.calcsize(fmt)])[0]
        name = "{}.{}".format(*self.param_toc[idx][1:])
        self.param_values[idx] = val
        if name == "kalman.resetEstimation" and val:
            self.est.reset()
            self._event("estimator_reset")

    def _param(self, ch: int, data: bytes) -> list[bytes]:
        if ch == 0:
            cmd = data[0]
            if cmd == 3:
                return self._reply(2, 0, struct.pack("<BHI", 3, len(self.param_toc), self.param_crc))
            if cmd == 2:
                idx = struct.unpack("<H", data[1:3])[0]
                self.toc_item_requests += 1
                if idx >= len(self.param_toc):
                    return []
                t, g, n = self.param_toc[idx]
                return self._reply(2, 0, struct.pack("<BHB", 2, idx, t) + g.encode() + b"\0" + n.encode() + b"\0")
            return []
        if ch == 1:  # read
            idx = struct.unpack("<H", data[:2])[0]
            if idx >= len(self.param_toc):
                return self._reply(2, 1, struct.pack("<HB", idx, ENOENT))
            return self._reply(2, 1, struct.pack("<HB", idx, 0) + self._param_encode(idx))
        if ch == 2:  # write → echo the new value
            idx = struct.unpack("<H", data[:2])[0]
            if idx >= len(self.param_toc):
                return []
            if not self.param_toc[idx][0] & PARAM_RO:
                self._param_set(idx, data[2:])
            return self._reply(2, 2, struct.pack("<H", idx) + self._param_encode(idx))
        if ch == 3 and data:  # misc
            cmd = data[0]
            if cmd == 0:  # set by name: (0, group\0name\0, type, value)
                parts = data[1:].split(b"\0", 2)
                name = f"{parts[0].decode()}.{parts[1].decode()}"
                rest = parts[2]
                idx = self.param_index.get(name)
                err = ENOENT if idx is None else 0
                if idx is not None:
                    self._param_set(idx, rest[1:])
                return self._reply(2, 3, data[: len(data) - len(rest)] + bytes([err]))
            if cmd in (6, 7):  # default value (v1/v2 layouts): reply (cmd, id, status, value)
                idx = struct.unpack("<H", data[1:3])[0]
                if idx >= len(self.param_toc):
                    return self._reply(2, 3, struct.pack("<BHB", cmd, idx, ENOENT))
                return self._reply(2, 3, struct.pack("<BHB", cmd, idx, 0) + self._param_encode(idx))
            if cmd in (3, 4, 5):  # persistent storage: not supported → ENOENT
                idx = struct.unpack("<H", data[1:3])[0]
                return self._reply(2, 3, struct.pack("<BHB", cmd, idx, ENOENT))
        return []

    def _mem(self, ch: int, data: bytes) -> list[bytes]:
        if ch == 0 and data and data[0] == 1:
            return self._reply(4, 0, bytes([1, 0]))
        return []

    # -- commands
    def _flight_allowed(self) -> bool:
        v = self.veh
        return self.armed and not self.locked and not v.crashed and not v.tumbled and self.bat.state != 4

    def _hl(self, ch: int, data: bytes) -> list[bytes]:
        cmd = data[0]
        v = self.veh
        self.low_level_override = False
        if cmd in (7, 8):  # takeoff_2 / land_2: '<BBff?f'
            _, _, height, yaw, use_current, dur = struct.unpack("<BBff?f", data[:16])
            yaw_goal = None if use_current else yaw
            if cmd == 7:
                if not self._flight_allowed():
                    self._event("takeoff_refused", armed=self.armed, locked=self.locked, crashed=v.crashed)
                    return []
                if not v.flying:
                    v.ref = None
                goal = np.array([v.pos_m[0], v.pos_m[1], height])
                if v.flying:
                    p, _, _ = v._ref_state(self.t_s)
                    goal[:2] = p[:2]
                v.plan(self.t_s, goal, yaw_goal, dur, "takeoff")
                self._event("takeoff", height_m=height, duration_s=dur)
            else:
                if not v.flying:
                    return []
                p, _, _ = v._ref_state(self.t_s)
                v.plan(self.t_s, np.array([p[0], p[1], height]), yaw_goal, dur, "land")
                self._event("land", height_m=height, duration_s=dur)
        elif cmd in (12, 4):  # go_to v2 '<BBBBfffff' / legacy '<BBBfffff'
            if cmd == 12:
                _, _, rel, _linear, x, y, z, yaw, dur = struct.unpack("<BBBBfffff", data[:24])
            else:
                _, _, rel, x, y, z, yaw, dur = struct.unpack("<BBBfffff", data[:23])
            if not v.flying or not v.motors_on:
                return []
            goal = np.array([x, y, z], float)
            p, _, _ = v._ref_state(self.t_s)
            if rel:
                goal = goal + p[:3]
                yaw = p[3] + yaw
            v.plan(self.t_s, goal, yaw, dur, "goto")
            self._event("go_to", goal_m=[round(float(c), 3) for c in goal], yaw_rad=round(float(yaw), 3),
                        duration_s=dur, relative=bool(rel))
        elif cmd == 3:  # stop: motors off
            v.stop_motors()
            self._event("hl_stop")
        return []

    def _loc(self, ch: int, data: bytes) -> list[bytes]:
        if ch == 0 and len(data) >= 12:
            self.ext_pos = np.array(struct.unpack("<fff", data[:12]), float)
            self.ext_t_s = self.t_s
        elif ch == 1 and data:
            kind = data[0]
            if kind == 8 and len(data) >= 29:
                vals = struct.unpack("<fffffff", data[1:29])
                self.ext_pos = np.array(vals[:3], float)
                self.ext_quat = np.array(vals[3:], float)
                self.ext_t_s = self.t_s
            elif kind == 3:
                self._emergency_stop("emergency stop (legacy)")
            elif kind == 4:
                self.estop_watchdog_last_s = self.t_s
        return []

    def _commander(self, ch: int, data: bytes) -> list[bytes]:
        if ch == 0 and len(data) >= 14:
            _roll, _pitch, _yawrate, thrust = struct.unpack("<fffH", data[:14])
            self.low_level_override = True
            if thrust == 0 and self.veh.motors_on:
                # a zero-thrust setpoint (cflib sends one on close_link) stops the motors
                self.veh.stop_motors()
                self._event("setpoint_stop")
        return []

    def _commander_generic(self, ch: int, data: bytes) -> list[bytes]:
        if ch == 1 and data and data[0] == 0:  # notify setpoint stop → hand back to the HL commander
            self.low_level_override = False
        elif ch == 0 and data and data[0] == 0:  # TYPE_STOP
            self.low_level_override = True
            if self.veh.motors_on:
                self.veh.stop_motors()
                self._event("setpoint_stop")
        return []

    def _arm(self, do_arm: bool) -> bool:
        if do_arm and (self.locked or self.veh.crashed):
            return False
        if not do_arm and self.veh.motors_on:
            self.veh.stop_motors()
        self.armed = bool(do_arm)
        self._event("arming", armed=self.armed)
        return True

    def _recover(self) -> bool:
        v = self.veh
        if self.locked:
            return False
        if v.crashed and not v.motors_on:
            v.crashed = v.tumbled = False
            v.roll_rad = v.pitch_rad = 0.0
            self._event("crash_recovered")
            return True
        return not v.crashed

    def _supervisor(self, ch: int, data: bytes) -> list[bytes]:
        cmd = data[0]
        if ch == 0 and cmd == 0x0C:
            return self._reply(9, 0, struct.pack("<BH", 0x8C, self.supervisor_bits()))
        if ch == 1:
            if cmd == 0x01:
                ok = self._arm(bool(data[1]) if len(data) > 1 else True)
                return self._reply(9, 1, bytes([0x81, int(ok), int(self.armed)]))
            if cmd == 0x02:
                ok = self._recover()
                return self._reply(9, 1, bytes([0x82, int(ok), int(not self.veh.crashed)]))
            if cmd == 0x03:
                self._emergency_stop("emergency stop")
            elif cmd == 0x04:
                self.estop_watchdog_last_s = self.t_s
        return []
