"""OptiTrack positioning: motioncapture's real optitrack backend ↔ the lab's NatNet peer on loopback,
poses forwarded to the simulated Crazyflie with send_extpose over real cflib."""

from __future__ import annotations

import asyncio
import time

import numpy as np
import pytest

from n3dr.link.crazyflie import UavLink
from n3dr.mission.mocap import MocapError, MocapFeed, probe_natnet, quat_xyzw_to_rpy


def test_closed_form_attitude_matches_the_rotation_matrix_route() -> None:
    """The stream's per-pose attitude (closed form) equals ``R_to_rpy(quat_xyzw_to_R(q))`` (scipy),
    also for unnormalised quaternions and near the pitch singularity."""
    from n3dr.geometry import R_to_quat_xyzw, R_to_rpy, quat_xyzw_to_R, rpy_to_R

    rng = np.random.default_rng(3)
    qs = [R_to_quat_xyzw(rpy_to_R(*a)) for a in rng.uniform([-3.1, -1.5, -3.1], [3.1, 1.5, 3.1], (200, 3))]
    qs += [2.5 * np.asarray(qs[0]), R_to_quat_xyzw(rpy_to_R(0.3, 1.5699, -2.0)), (0.0, 0.0, 0.0, 1.0)]
    for q in qs:
        want = R_to_rpy(quat_xyzw_to_R(np.asarray(q, float) / np.linalg.norm(q)))
        assert quat_xyzw_to_rpy(tuple(q)) == pytest.approx(want, abs=1e-6), q


def test_silent_mocap_host_is_an_error_not_a_frozen_daemon() -> None:
    import socket

    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))  # a port that never answers
    t0 = time.monotonic()
    with pytest.raises(MocapError, match="no NatNet answer"):
        probe_natnet("127.0.0.1", s.getsockname()[1], 0.3)
    assert time.monotonic() - t0 < 2.0
    s.close()


def test_natnet_poses_reach_the_drone_with_send_extpose(tmp_path) -> None:
    # the lab in its own process, as with `n3dr fly --sim` (motioncapture's connect holds the GIL
    # until the server answers, so server and client cannot share an interpreter)
    import signal

    from n3dr.session import read_jsonl
    from n3dr.sim.lab import spawn_lab

    proc, info = spawn_lab(["--uavs", "2", "--positioning", "optitrack", "--natnet-port", "0", "--crtp-base-port", "0",
                            "--cpx-base-port", "0", "--truth", str(tmp_path / "truth")], detach=True)
    names = info["rigid_bodies"]

    async def main() -> None:
        feed = MocapFeed("127.0.0.1", names, command_port=info["natnet_port"], interface_ip="127.0.0.1")
        link = UavLink(info["uris"][1], cache_dir=tmp_path / "cache")
        try:
            await feed.start()
            await link.connect()
            await link.start_telemetry(period_ms=20)
            fwd = asyncio.create_task(feed.forward(1, link))
            await asyncio.sleep(2.0)
            b = feed.bodies[1]
            assert b.rate_hz >= 50.0, b.rate_hz  # the lab streams at 120 Hz; forwarded at ≥ 50 Hz
            p, q, _ = b.latest
            assert np.linalg.norm(np.subtract(p, info["start_positions_m"][1])) < 0.04  # standing at its spot (+ rest height)
            est = link.latest.position_m  # the estimator follows the external pose (sub-mm noise)
            assert np.linalg.norm(np.subtract(est, p)) < 0.003
            assert feed.bodies[0].latest is not None  # both rigid bodies are in the stream
            # every pose received is kept for the recorder's look-up at an image's exposure (120 Hz for 2 s)
            h = b.history
            assert len(h) >= 150
            at = h.attitude_at(time.monotonic() - 0.5)
            assert at is not None and np.linalg.norm(np.subtract(at[0], p)) < 0.003  # it stands still: sub-mm noise
            assert abs(at[1]) < 0.05 and abs(at[2]) < 0.05  # level on its legs
            fwd.cancel()
        finally:
            feed.stop()
            await link.close()

    try:
        asyncio.run(asyncio.wait_for(main(), 60))
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(15)
    assert read_jsonl(tmp_path / "truth" / "events.jsonl").records  # the lab ran (and wrote its truth)
