"""The firmware state machine packet by packet (no sockets): error replies, limits, bad input."""

from __future__ import annotations

import struct

import numpy as np
import pytest

from n3dr.sim.crtp_firmware import E2BIG, EEXIST, EINVAL, ENOENT, ENOMEM, SimFirmware, header
from n3dr.sim.dynamics import Battery, BatteryParams, Vehicle, VehicleParams
from n3dr.sim.estimator import Estimator, EstimatorParams


@pytest.fixture()
def fw() -> SimFirmware:
    veh = Vehicle(VehicleParams(hover_drift_std_m=0.0), np.random.default_rng(0), np.array([0.0, 0.0, 0.0]))
    return SimFirmware(veh, Estimator(EstimatorParams("loco"), np.random.default_rng(1)), Battery(BatteryParams()),
                       positioning="loco")


def pk(port: int, ch: int, data: bytes) -> bytes:
    return bytes([header(port, ch)]) + data


def test_log_block_limits_and_errors(fw):
    x = fw.log_index["stateEstimate.x"]
    one = bytes([7]) + struct.pack("<H", x)  # fetch as float
    assert fw.handle(pk(5, 1, bytes([6, 1]) + one * 6), 0.0) == [pk(5, 1, bytes([6, 1, 0]))]  # 24 B fits
    assert fw.handle(pk(5, 1, bytes([6, 1]) + one), 0.0) == [pk(5, 1, bytes([6, 1, EEXIST]))]
    assert fw.handle(pk(5, 1, bytes([7, 1]) + one), 0.0) == [pk(5, 1, bytes([7, 1, E2BIG]))]  # 28 B > 26
    assert fw.handle(pk(5, 1, bytes([7, 9]) + one), 0.0) == [pk(5, 1, bytes([7, 9, ENOENT]))]
    assert fw.handle(pk(5, 1, bytes([6, 2]) + bytes([7]) + struct.pack("<H", 999)), 0.0)[0][-1] == ENOENT
    for b in range(2, 17):
        assert fw.handle(pk(5, 1, bytes([6, b]) + one), 0.0)[0][-1] == 0
    assert fw.handle(pk(5, 1, bytes([6, 17]) + one), 0.0)[0][-1] == ENOMEM  # 16 blocks at most
    assert fw.handle(pk(5, 1, bytes([3, 1, 0])), 0.0)[0][-1] == EINVAL  # period 0
    assert fw.handle(pk(5, 1, bytes([3, 1, 2])), 0.0)[0][-1] == 0  # 20 ms
    out = []
    for k in range(1, 11):
        out += fw.tick(k * 0.01, 0.01)
    data = [p for p in out if p[0] == header(5, 2) and p[1] == 1]
    assert len(data) == 5  # every 20 ms over 100 ms
    ts = [p[2] | p[3] << 8 | p[4] << 16 for p in data]
    assert np.all(np.diff(ts) == 20)
    assert struct.unpack("<f", data[0][5:9])[0] == pytest.approx(fw.est_pos[0], abs=0.05)
    assert fw.handle(pk(5, 1, bytes([2, 1])), 0.0)[0][-1] == 0
    assert fw.handle(pk(5, 1, bytes([2, 1])), 0.0)[0][-1] == ENOENT
    assert fw.handle(pk(5, 1, bytes([5])), 0.0) == [pk(5, 1, bytes([5, 0, 0]))]
    assert fw.log_blocks == {}


def test_params_read_only_and_bad_ids(fw):
    ro = fw.param_index["deck.bcAI"]
    reply = fw.handle(pk(2, 2, struct.pack("<HB", ro, 0)), 0.0)
    assert reply == [pk(2, 2, struct.pack("<HB", ro, 1))] and fw.param("deck.bcAI") == 1
    assert fw.handle(pk(2, 1, struct.pack("<H", 999)), 0.0) == [pk(2, 1, struct.pack("<HB", 999, ENOENT))]
    i = fw.param_index["pm.lowVoltage"]
    assert fw.handle(pk(2, 1, struct.pack("<H", i)), 0.0) == [pk(2, 1, struct.pack("<HBf", i, 0, 3.2))]


def test_hl_stop_and_setpoint_stop(fw):
    fw.handle(pk(8, 0, struct.pack("<BBff?f", 7, 0, 0.5, 0.0, True, 1.0)), 0.0)
    t = 0.0
    for _ in range(150):
        t += 0.01
        fw.tick(t, 0.01)
    assert fw.veh.motors_on and fw.veh.pos_m[2] == pytest.approx(0.5, abs=0.01)
    fw.handle(pk(8, 0, struct.pack("<BB", 3, 0)), t)  # HL stop: motors off, the drone falls
    assert not fw.veh.motors_on
    for _ in range(100):
        t += 0.01
        fw.tick(t, 0.01)
    assert fw.veh.crashed and fw.supervisor_bits() & (1 << 7) and fw.supervisor_bits() & (1 << 5)
    assert fw.handle(pk(9, 0, bytes([0x0C])), t) == [pk(9, 0, struct.pack("<BH", 0x8C, fw.supervisor_bits()))]
    assert fw.handle(pk(9, 1, bytes([0x02])), t) == [pk(9, 1, bytes([0x82, 1, 1]))]  # crash recovery
    assert not fw.veh.crashed


def test_garbage_never_raises(fw):
    rng = np.random.default_rng(0)
    for _ in range(3000):
        n = int(rng.integers(0, 32))
        fw.handle(bytes(rng.integers(0, 256, n, dtype=np.uint8)), 0.0)
    # still answers properly afterwards
    assert fw.handle(pk(13, 1, bytes([0])), 0.0) == [pk(13, 1, bytes([0, 12]))]
    assert fw.handle(pk(15, 1, bytes([0])), 0.0)[0][1:19] == b"Bitcraze Crazyflie"
    assert fw.handle(b"\xff", 0.0) == [b"\xff"]
    events = []
    fw.on_event = lambda name, fields: events.append(name)
    n0 = fw.bad_packets
    for _ in range(2500):
        fw.handle(pk(8, 0, bytes([12, 0, 0])), 0.0)  # a go_to cut short
    assert fw.bad_packets == n0 + 2500
    assert len(events) <= 25  # counted, but reported a bounded number of times
