"""Each scripted fault does what it says."""

from __future__ import annotations

import socket
import struct
import time

import numpy as np
import pytest
from sim_helpers import wait_until

from n3dr.errors import ConfigError
from n3dr.sim.aideck import IMG_MAGIC
from n3dr.sim.config import FaultsConfig
from n3dr.sim.estimator import Estimator, EstimatorParams
from n3dr.sim.faults import FaultSchedule, parse_fault_spec


def _udp(port: int) -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.connect(("127.0.0.1", port))
    s.settimeout(0.05)
    return s


def _ping(s: socket.socket, tag: int) -> bool:
    """One CRTP echo (port 15 ch 0); True if the same bytes come back."""
    msg = bytes([0xFC]) + struct.pack("<I", tag)
    s.send(msg)
    try:
        while True:
            if s.recv(64) == msg:
                return True
    except TimeoutError:
        return False


def test_radio_packet_loss_percentage(make_lab):
    lab = make_lab(rtf=1.0, cameras=False, faults={"radio_loss_pct": 30.0})
    s = _udp(int(lab.uris[0].rsplit(":", 1)[1]))
    s.settimeout(0.01)
    got = sum(_ping(s, i) for i in range(400))
    # each ping survives two 30 % drops: p = 0.49, 400 pings → mean 196, sigma 10; ±5 sigma
    assert 146 <= got <= 246


def test_link_drop_window(make_lab):
    lab = make_lab(rtf=1.0, cameras=False, faults={"link_drop_at_s": 0.6, "link_drop_duration_s": 0.8})
    s = _udp(int(lab.uris[0].rsplit(":", 1)[1]))
    results = []
    t_end = time.monotonic() + 2.0
    i = 0
    while time.monotonic() < t_end:
        t = lab.sim_time_s()
        results.append((t, _ping(s, i)))
        i += 1
        time.sleep(0.02)
    before = [ok for t, ok in results if t < 0.55]
    during = [ok for t, ok in results if 0.65 < t < 1.35]
    after = [ok for t, ok in results if t > 1.45]
    assert before and all(before)
    assert during and not any(during)
    assert after and all(after)


def test_link_drop_for_good_and_events_of_crash(make_lab, tmp_path):
    lab = make_lab(rtf=1.0, cameras=False, faults={"link_drop_at_s": 0.3})
    s = _udp(int(lab.uris[0].rsplit(":", 1)[1]))
    assert _ping(s, 1)
    time.sleep(0.4)
    assert not any(_ping(s, i) for i in range(10))


def _read_exact(sock: socket.socket, n: int) -> bytes:
    buf = bytearray()
    while len(buf) < n:
        chunk = sock.recv(n - len(buf))
        if not chunk:
            raise ConnectionError("closed")
        buf += chunk
    return bytes(buf)


def _read_cpx_stream(sock: socket.socket, duration_s: float) -> list[tuple[float, bytes]]:
    """Raw CPX packets (arrival time, payload) for ``duration_s``."""
    out = []
    t_end = time.monotonic() + duration_s
    sock.settimeout(0.2)
    while time.monotonic() < t_end:
        try:
            length = struct.unpack("<H", _read_exact(sock, 2))[0]
            body = _read_exact(sock, length)
        except TimeoutError:
            continue
        out.append((time.monotonic(), body[2:]))
    return out


def _headers(pkts: list[tuple[float, bytes]]) -> list[tuple[float, tuple]]:
    return [(t, struct.unpack("<BHHBBI", p)) for t, p in pkts if len(p) == 11 and p[0] == IMG_MAGIC]


def test_camera_stall_window(make_lab):
    lab = make_lab(rtf=1.0, camera_rate_hz=10.0, faults={"camera_stall_at_s": 0.8, "camera_stall_duration_s": 1.0})
    sock = socket.create_connection(("127.0.0.1", lab.cpx_ports[0]))
    t0_wall, t0_sim = time.monotonic(), lab.sim_time_s()
    hdrs = _headers(_read_cpx_stream(sock, 2.6))
    sock.close()
    # each header leaves a fixed camera_latency_s after its exposure: subtract it to get exposure times
    ts = np.array([t - t0_wall + t0_sim - lab.sim.camera_latency_s for t, _ in hdrs])
    assert ((ts > 0.85) & (ts < 1.75)).sum() == 0  # nothing exposed during the stall (+ one frame period)
    assert (ts < 0.8).sum() >= 3 and (ts > 1.9).sum() >= 3  # 10 fps around it


def test_camera_disconnect(make_lab):
    lab = make_lab(rtf=1.0, faults={"camera_disconnect_at_s": 0.5})
    sock = socket.create_connection(("127.0.0.1", lab.cpx_ports[0]))
    sock.settimeout(3.0)
    with pytest.raises(ConnectionError):
        while True:
            _read_exact(sock, 4096)
    assert lab.sim_time_s() >= 0.5
    assert lab.events_named("camera_disconnect")
    again = socket.create_connection(("127.0.0.1", lab.cpx_ports[0]))
    again.settimeout(2.0)
    assert again.recv(16) == b""  # the deck stays down


def test_corrupted_and_truncated_frames(make_lab):
    lab = make_lab(rtf=1.0, camera_rate_hz=5.0, sensor_noise_std=0.0, motion_blur=False, hover_drift_std_m=0.0,
                   faults={"cpx_truncate_pct": 100.0})
    lab.teleport(0, (-1.0, 0.0, 1.0), 0.0)
    sock = socket.create_connection(("127.0.0.1", lab.cpx_ports[0]))
    pkts = _read_cpx_stream(sock, 1.5)
    sock.close()
    # every frame announces 79,056 bytes but fewer arrive before the next header
    idx = [i for i, (_, p) in enumerate(pkts) if len(p) == 11 and p[0] == IMG_MAGIC]
    assert len(idx) >= 3
    for a, b in zip(idx, idx[1:], strict=False):
        size = struct.unpack("<BHHBBI", pkts[a][1])[5]
        got = sum(len(p) for _, p in pkts[a + 1:b])
        assert 0 < got < size
    assert lab.camera_stats()[0].frames_truncated >= 3


def test_corrupted_frames_differ_from_clean_ones(make_lab):
    from n3dr.sim.camera import Renderer, apply_sensor

    lab = make_lab(rtf=1.0, camera_rate_hz=5.0, sensor_noise_std=0.0, motion_blur=False, hover_drift_std_m=0.0,
                   faults={"cpx_corrupt_pct": 100.0})
    lab.teleport(0, (-1.0, 0.0, 1.0), 0.0)
    time.sleep(0.2)
    T = lab.true_T_world_cam(0)  # no wobble, no noise: every frame is this render
    clean = apply_sensor(Renderer(lab.scene, lab.intrinsics).render(T).rgb, mode="bw", rng=None,
                         optical_blur_sigma_px=lab.sim.optical_blur_sigma_px).ravel()  # the lab's lens
    sock = socket.create_connection(("127.0.0.1", lab.cpx_ports[0]))
    pkts = _read_cpx_stream(sock, 1.2)
    sock.close()
    idx = [i for i, (_, p) in enumerate(pkts) if len(p) == 11 and p[0] == IMG_MAGIC]
    data = b"".join(p for _, p in pkts[idx[0] + 1:idx[1]])
    img = np.frombuffer(data, np.uint8)
    assert img.size == clean.size  # the size is intact, the content is not
    bad = np.abs(img.astype(int) - clean) > 1
    assert 0.005 <= bad.mean() <= 0.02  # 1 % of the bytes flipped
    assert lab.camera_stats()[0].frames_corrupted >= 1


def test_battery_sag(make_lab):
    lab = make_lab(rtf=2.0, n_uavs=2, cameras=False, faults={"battery_sag_v": 0.3, "uavs": [1]})
    lab.teleport(0, (-1.0, 0.0, 1.0))
    lab.teleport(1, (1.0, 0.0, 1.0))
    time.sleep(0.2)
    v0 = lab.call(lambda: lab.firmware[0].bat.vbat(True))
    v1 = lab.call(lambda: lab.firmware[1].bat.vbat(True))
    assert v0 - v1 == pytest.approx(0.3, abs=0.01)  # only UAV 1 is affected


def test_uwb_outliers_and_dropout():
    rng = np.random.default_rng(0)
    base = Estimator(EstimatorParams("loco", outlier_rate_hz=0.0), rng)
    noisy = Estimator(EstimatorParams("loco", outlier_rate_hz=0.0), np.random.default_rng(0))
    noisy.extra_outlier_rate_hz = 2.0
    truth = np.array([0.0, 0.0, 1.0])
    e0, e1 = [], []
    for _ in range(3000):  # 30 s at 100 Hz
        e0.append(np.linalg.norm(base.update(0.01, truth, 0.0)[0] - truth))
        e1.append(np.linalg.norm(noisy.update(0.01, truth, 0.0)[0] - truth))
    # outliers push the estimate ~0.6 m away for 0.2 s: 2 Hz x 0.2 s ≈ 40 % of the time
    assert np.mean(np.array(e0) > 0.4) < 0.01
    assert 0.2 < np.mean(np.array(e1) > 0.4) < 0.6
    # dropout: the error random-walks away from its nominal level
    drift = []
    for _ in range(1000):  # 10 s
        drift.append(np.linalg.norm(base.update(0.01, truth, 0.0, measurements_ok=False)[0] - truth))
    assert base.var_p > base.nominal_var_m2() + 0.05
    assert drift[-1] > 0.05 or max(drift) > 0.15


def test_mocap_dropout_in_the_lab(make_lab):
    lab = make_lab(rtf=2.0, cameras=False, positioning="optitrack",
                   faults={"mocap_dropout_at_s": 1.0, "mocap_dropout_duration_s": None})
    lab.teleport(0, (-1.0, 0.0, 1.0))
    assert wait_until(lambda: lab.sim_time_s() > 0.8, 3.0)
    err_before = lab.call(lambda: float(np.linalg.norm(lab.firmware[0].est.last_error)))
    assert err_before < 0.003  # sub-millimetre noise (1 sigma 0.3 mm per axis)
    assert wait_until(lambda: lab.sim_time_s() > 7.0, 6.0)
    err_after = lab.call(lambda: float(np.linalg.norm(lab.firmware[0].est.last_error)))
    var = lab.call(lambda: lab.firmware[0].est.var_p)
    assert err_after > 0.01 or var > 0.05  # degraded: drifting, and the filter knows it


def test_uwb_dropout_in_the_lab(make_lab):
    lab = make_lab(rtf=4.0, cameras=False, faults={"uwb_dropout_at_s": 0.5})
    assert wait_until(lambda: lab.sim_time_s() > 8.0, 4.0)
    assert lab.call(lambda: lab.firmware[0].est.var_p) > 0.05


def test_fault_spec_parsing_and_schedule():
    spec = parse_fault_spec("radio_loss_pct=10, link_drop_at_s=5,link_drop_duration_s=2,uavs=1")
    assert spec == {"sim.faults.radio_loss_pct": "10", "sim.faults.link_drop_at_s": "5",
                    "sim.faults.link_drop_duration_s": "2", "sim.faults.uavs": [1]}
    with pytest.raises(ConfigError, match="unknown fault"):
        parse_fault_spec("radio_los=3")
    with pytest.raises(ConfigError, match="NAME=VALUE"):
        parse_fault_spec("radio_loss_pct")
    fs = FaultSchedule(FaultsConfig(link_drop_at_s=5.0, link_drop_duration_s=2.0, uavs=[1]))
    assert not fs.link_down(1, 4.99) and fs.link_down(1, 5.0) and fs.link_down(1, 6.99) and not fs.link_down(1, 7.0)
    assert not fs.link_down(0, 6.0)
