"""``n3dr sim`` as a child process: one ``ready`` line, real sockets, clean exit on SIGTERM."""

from __future__ import annotations

import json
import os
import selectors
import signal
import socket
import subprocess
import sys
import time


def _start(*args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "n3dr", "sim", *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})


def _read_line(p: subprocess.Popen, timeout_s: float) -> str:
    sel = selectors.DefaultSelector()
    sel.register(p.stdout, selectors.EVENT_READ)
    if not sel.select(timeout_s):
        raise TimeoutError("no line from n3dr sim")
    return p.stdout.readline()


def test_sim_command_ready_line_and_sigterm(tmp_path):
    p = _start("--uavs", "2", "--crtp-base-port", "0", "--cpx-base-port", "0", "--truth", str(tmp_path / "truth"),
               "--positioning", "optitrack", "--faults", "radio_loss_pct=0")
    try:
        line = _read_line(p, 60.0)
        assert line.startswith("ready ")
        info = json.loads(line[len("ready "):])
        assert info["uavs"] == 2 and len(info["uris"]) == 2 and len(info["cpx_ports"]) == 2
        assert info["positioning"] == "optitrack"
        port = int(info["uris"][1].rsplit(":", 1)[1])
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.settimeout(2.0)
        s.sendto(b"\xfc\x01\x02", ("127.0.0.1", port))  # CRTP echo
        assert s.recv(64) == b"\xfc\x01\x02"
        c = socket.create_connection(("127.0.0.1", info["cpx_ports"][0]), timeout=5.0)
        assert c.recv(4)[2:] == b"\x63\x05"  # a CPX image header packet from GAP8 to HOST, APP
        c.close()
        p.send_signal(signal.SIGTERM)
        assert p.wait(timeout=15) == 0
    finally:
        if p.poll() is None:
            p.kill()
    assert (tmp_path / "truth" / "object.ply").exists()
    assert (tmp_path / "truth" / "frames.jsonl").read_text().strip()


def test_sim_command_bad_input_is_one_line_error():
    for args in (["--faults", "warp_drive=1"], ["--uavs", "0"], ["--scene", "/no/such/mesh.obj"]):
        t = time.monotonic()
        r = subprocess.run([sys.executable, "-m", "n3dr", "sim", *args], capture_output=True, text=True, timeout=60)
        assert r.returncode == 2, args
        assert r.stderr.strip().startswith("error:") and "Traceback" not in r.stderr
        assert len(r.stderr.strip().splitlines()) == 1
        assert time.monotonic() - t < 60


def test_spawn_lab_helper_and_dataset_cli(tmp_path):
    from n3dr.sim.lab import spawn_lab

    proc, info = spawn_lab(["--uavs", "1", "--crtp-base-port", "0", "--cpx-base-port", "0", "--camera", "rgb"])
    try:
        assert info["status"] == "ready" and info["uris"][0].startswith("udp://127.0.0.1:")
    finally:
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=15) == 0
    r = subprocess.run([sys.executable, "-m", "n3dr.sim.dataset", "capture", str(tmp_path / "cap"), "--n-images", "2",
                        "--n-uavs", "1"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout.strip().splitlines()[-1])["out_dir"] == str((tmp_path / "cap").resolve())
    assert len((tmp_path / "cap" / "frames.jsonl").read_text().splitlines()) == 2
    r = subprocess.run([sys.executable, "-m", "n3dr.sim.dataset", "capture", str(tmp_path / "cap"), "--n-images", "2"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and r.stderr.startswith("error:")  # refuses to overwrite a session


def test_port_in_use_is_a_typed_error(make_lab):
    import pytest

    from n3dr.sim.config import SimConfig
    from n3dr.sim.lab import VirtualLab
    from n3dr.sim.scenes import SimError

    lab = make_lab(cameras=False)
    port = lab.crtp_ports[0]
    with pytest.raises(SimError, match=f"UDP port {port}"):
        VirtualLab(SimConfig(), n_uavs=1, crtp_ports=[port], cpx_ports=[0]).start()
