"""Failsafes of ``n3dr fly`` in the virtual lab (scripted faults, signals), through real cflib and CPX.

Lab time starts when the lab is ready; the daemon takes off about 3-6 s later and scans from
about 8-12 s on (2 shared cores), so faults are scheduled from 16 s on.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from pathlib import Path

import pytest
from conftest import REPO, env, fly_cmd, run_fly, session_of

from n3dr.session import Session, read_jsonl


def _journal(session: Path) -> list[dict]:
    return Session.open(session).read_journal().records


LANDED_CAMERA_MIN_STD = 20.0
"""Pixel std of a landed drone's first image is 32.6-32.9 in the printed scene (journal ``preflight_ok``);
``mission.flight.camera_min_std`` (6) rejects a blind one."""


def _transitions(events: list[dict], uav: int) -> list[str]:
    return [e["to"] for e in events if e["event"] == "state" and e["uav"] == uav]


def _final_state(events: list[dict], uav: int) -> str:
    return [e["to"] for e in events if e["event"] == "state" and e["uav"] == uav][-1]


def _wait_for(pred, timeout_s: float, proc: subprocess.Popen) -> None:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if pred():
            return
        if proc.poll() is not None:
            raise AssertionError(f"n3dr fly exited early with {proc.returncode}: {proc.stdout.read() if proc.stdout else ''}")
        time.sleep(0.2)
    raise AssertionError("timed out")


def _newest_session(sessions: Path) -> Path | None:
    found = sorted(p for p in sessions.glob("*") if (p / "journal.jsonl").exists()) if sessions.exists() else []
    return found[-1] if found else None


def _both_scanning(sessions: Path) -> bool:
    s = _newest_session(sessions)
    if s is None:
        return False
    ev = read_jsonl(s / "journal.jsonl").records
    return {e["uav"] for e in ev if e["event"] == "state" and e["to"] == "scan"} == {0, 1}


def _assert_uav0_finished_alone(events: list[dict], rc: int, out: str, session: Path, t_fault: float) -> None:
    """UAV 1 dropped out at ``t_fault``: UAV 0 went on scanning, got every later plan, and landed; exit 0."""
    assert _final_state(events, 0) == "landed"  # the other went on and landed
    summary = [e for e in events if e["event"] == "summary"][-1]
    assert rc == 0 and summary["outcome"] in ("budget", "covered"), out
    frames, problems = Session.open(session).read_frames()
    assert problems == []
    assert any(f.uav == 0 and f.t_capture > t_fault for f in frames)  # UAV 0 kept scanning
    # after the fault only UAV 0 gets plans: the planner took over UAV 1's regions
    later = [e for e in events if e["event"] == "coverage_decision" and e["t"] > t_fault and e["plans"]]
    assert all({p["uav"] for p in e["plans"]} == {0} for e in later)


@pytest.mark.slow
def test_link_loss_of_one_uav_the_other_finishes(sessions: Path) -> None:
    # the time limit leaves room for UAV 0 to finish alone slowly (see the crash test below)
    rc, out, session = run_fly(sessions, "--uavs", "2", "--max-images", "40", "--time-limit", "200",
                               "--faults", "link_drop_at_s=16,uavs=1", timeout_s=300.0)
    assert session is not None, out
    events = _journal(session)
    assert _final_state(events, 1) == "lost"
    assert any(e["event"] == "fault" and e.get("uav") == 1 and e["kind"] == "lost" for e in events)
    t_lost = next(e["t"] for e in events if e["event"] == "state" and e["uav"] == 1 and e["to"] == "lost")
    _assert_uav0_finished_alone(events, rc, out, session, t_lost)


@pytest.mark.slow
def test_crashed_uav_is_marked_and_the_other_finishes(sessions: Path) -> None:
    # a motor of UAV 1 fails mid-mission: it falls, the lab's firmware supervisor reports it crashed and
    # tumbled (supervisor.info over the real cflib log stream), the daemon marks it, UAV 0 goes on.
    # The time limit leaves room for a slow finish alone: in one run (stop 22) UAV 0's live model stayed
    # at 9 registered images for 70 s before the re-solve recovered it, and the mission had 38 of its
    # 40 images when the old 120 s limit ended it. What is asserted is that UAV 0 finishes, not how fast.
    rc, out, session = run_fly(sessions, "--uavs", "2", "--max-images", "40", "--time-limit", "200",
                               "--faults", "motor_fail_at_s=16,uavs=1", timeout_s=300.0)
    assert session is not None, out
    events = _journal(session)
    assert _final_state(events, 1) == "crashed"
    fault = next(e for e in events if e["event"] == "fault" and e.get("uav") == 1 and e["kind"] == "crashed")
    assert "crashed or tumbled" in fault["reason"]
    lab = read_jsonl(session / "truth" / "events.jsonl").records  # what really happened, in the lab
    fail = next(e for e in lab if e["event"] == "motor_failure")
    crash = next(e for e in lab if e["event"] == "crash")
    assert fail["uav"] == crash["uav"] == 1 and fail["flying"] and "floor" in crash["reason"]
    assert 0 <= fault["t"] - crash["t"] < 1.0  # marked within a second of the impact (telemetry at 50 Hz)
    # the mission completed with the UAV left: exit 0 as for a lost link; the crash is in the journal,
    # the summary and the printed per-UAV lines
    _assert_uav0_finished_alone(events, rc, out, session, fault["t"])
    u1 = [e for e in events if e["event"] == "summary"][-1]["uavs"][1]
    assert u1["state"] == "crashed" and f"{u1['name']}: crashed" in out
    frames, _ = Session.open(session).read_frames()
    assert not any(f.uav == 1 and f.t_capture > fault["t"] for f in frames)  # nothing stored from the wreck
    from n3dr.link.crazyflie import SUPERVISOR_IS_CRASHED

    tel = [r for r in read_jsonl(session / "telemetry.jsonl").records if r["uav"] == 1]
    assert tel[-1]["position_m"][2] < 0.1 and tel[-1]["supervisor"] & SUPERVISOR_IS_CRASHED  # on the floor, crashed


@pytest.mark.slow
def test_the_only_uav_crashing_ends_the_mission_early_with_exit_1(sessions: Path) -> None:
    rc, out, session = run_fly(sessions, "--uavs", "1", "--max-images", "40", "--time-limit", "120",
                               "--faults", "motor_fail_at_s=16")
    assert rc == 1 and session is not None, out  # ended early: the session is complete up to the crash
    events = _journal(session)
    assert _final_state(events, 0) == "crashed"
    summary = [e for e in events if e["event"] == "summary"][-1]
    assert summary["outcome"] == "no_uav_left" and "crashed" in summary["reason"]
    assert "mission ended early" in out and "crashed" in out.split("mission ended early", 1)[1].splitlines()[0]
    frames, problems = Session.open(session).read_frames()
    assert problems == [] and len(frames) >= 2  # what it took before the crash is kept


@pytest.mark.slow
def test_a_covered_camera_is_not_flown_and_the_other_flies(sessions: Path) -> None:
    rc, out, session = run_fly(sessions, "--uavs", "2", "--max-images", "16", "--time-limit", "90",
                               "--faults", "lens_covered_at_s=0,uavs=1")
    assert session is not None, out
    events = _journal(session)
    grounded = [e for e in events if e["event"] == "state" and e["uav"] == 1 and e["to"] == "grounded"]
    assert len(grounded) == 1 and _transitions(events, 1)[-1] == "grounded"
    reason = grounded[0]["reason"]
    assert reason.startswith("camera sees a nearly uniform image") and "\n" not in reason
    std_blind = float(reason.split("pixel std ")[1].split(" ")[0])
    assert std_blind < 3.0  # only the sensor noise (2 grey levels) over the light leaking round the cover
    assert "takeoff" not in _transitions(events, 1)  # not flown
    assert any(e["event"] == "fault" and e.get("uav") == 1 and e["kind"] == "grounded" for e in events)
    # the other one: standing on its legs facing the object, its camera sees the room (before the drones
    # got their resting height the landed camera sat in the floor plane: pixel std 2)
    ok = [e for e in events if e["event"] == "preflight_ok"]
    assert [e["uav"] for e in ok] == [0] and ok[0]["camera_std"] > LANDED_CAMERA_MIN_STD, ok
    assert _final_state(events, 0) == "landed"
    frames, problems = Session.open(session).read_frames()
    assert problems == [] and {f.uav for f in frames} == {0} and len(frames) == 16
    assert rc == 0 and f"{[e for e in events if e['event'] == 'summary'][-1]['uavs'][1]['name']}: grounded" in out, out


@pytest.mark.slow
def test_battery_sag_lands_that_uav(sessions: Path) -> None:
    rc, out, session = run_fly(sessions, "--uavs", "2", "--max-images", "30", "--time-limit", "120",
                               "--faults", "battery_sag_v=0.7,uavs=1")
    assert session is not None, out
    events = _journal(session)
    assert any(e["event"] == "fault" and e.get("uav") == 1 and e["kind"] == "battery_low" for e in events)
    ret = next(e for e in events if e["event"] == "state" and e["uav"] == 1 and e["to"] == "return")
    assert "battery low" in ret["reason"]
    assert _final_state(events, 1) == "landed" and _final_state(events, 0) == "landed"
    frames, _ = Session.open(session).read_frames()
    assert sum(f.uav == 0 for f in frames) > sum(f.uav == 1 for f in frames)  # UAV 0 scanned on
    tel = [r for r in read_jsonl(session / "telemetry.jsonl").records if r["uav"] == 1]
    assert tel[-1]["position_m"][2] < 0.1  # on the floor
    assert rc == 0, out


@pytest.mark.slow
def test_camera_stall_corrupt_and_truncated_frames_are_counted_by_kind(sessions: Path) -> None:
    from n3dr.link.aideck import PROBLEM_KINDS

    # JPEG payloads: a flipped byte can make a frame undecodable (raw frames carry no checksum, so
    # bit flips in them reach the image as noise, as with the real AI-deck)
    rc, out, session = run_fly(sessions, "--uavs", "1", "--max-images", "16", "--time-limit", "90",
                               "--set", "sim.camera_format=jpeg",
                               "--faults", "cpx_corrupt_pct=20,cpx_truncate_pct=20,camera_stall_at_s=14,camera_stall_duration_s=6.5")
    assert session is not None and rc == 0, out
    events = _journal(session)
    summary = [e for e in events if e["event"] == "summary"][-1]
    problems = summary["stream_problems"][0]
    assert set(problems) <= set(PROBLEM_KINDS)  # a bounded set of keys, whatever the bad lengths were
    truth = read_jsonl(session / "truth" / "frames.jsonl").records
    truncated = sum(1 for t in truth if t.get("fault") == "truncated")
    corrupted = sum(1 for t in truth if t.get("fault") == "corrupted")
    assert truncated >= 2 and corrupted >= 2
    assert abs(problems.get("truncated", 0) - truncated) <= 1  # every cut frame is counted, once
    assert problems.get("undecodable", 0) <= corrupted
    assert problems.get("stalled", 0) >= 1  # 6.5 s without a byte > the 5 s read timeout: reconnect
    frames, bad = Session.open(session).read_frames()
    assert bad == [] and len(frames) == 16  # the mission completed on the good frames
    img = summary["images"][0]
    assert img["received"] == img["stored"] + sum(img["skipped"].values()) + sum(img["dropped"].values())


@pytest.mark.slow
def test_sigint_mid_flight_lands_both_and_exits_130(sessions: Path) -> None:
    proc = subprocess.Popen(fly_cmd(sessions, "--uavs", "2", "--max-images", "200", "--time-limit", "120"),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env(), cwd=REPO)
    try:
        _wait_for(lambda: _both_scanning(sessions), 120, proc)
        time.sleep(1.0)
        proc.send_signal(signal.SIGINT)
        try:
            out, _ = proc.communicate(timeout=90)
        except subprocess.TimeoutExpired:
            proc.send_signal(signal.SIGUSR1)  # the daemon dumps its threads' stacks
            time.sleep(2)
            proc.kill()
            out, _ = proc.communicate()
            raise AssertionError(f"no exit within 90 s of SIGINT:\n{out[-6000:]}") from None
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, out
    session = session_of(out)
    assert session is not None
    events = _journal(session)
    for k in (0, 1):
        assert _final_state(events, k) == "aborted"
        assert any(e["event"] == "land" and e["uav"] == k for e in events)
        tel = [r for r in read_jsonl(session / "telemetry.jsonl").records if r["uav"] == k]
        assert tel[-1]["position_m"][2] < 0.1  # landed before the daemon exited
    assert [e for e in events if e["event"] == "summary"][-1]["outcome"] == "interrupted"


@pytest.mark.slow
def test_sigkill_leaves_a_session_that_sfm_reads(sessions: Path, tmp_path: Path) -> None:
    proc = subprocess.Popen(fly_cmd(sessions, "--uavs", "2", "--max-images", "200", "--time-limit", "120"),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env(), cwd=REPO)
    try:
        def enough() -> bool:
            s = _newest_session(sessions)
            return s is not None and len(read_jsonl(s / "frames.jsonl").records) >= 10

        _wait_for(enough, 120, proc)
        proc.kill()
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
    session = _newest_session(sessions)
    assert session is not None
    lab_pid = next(e["pid"] for e in read_jsonl(session / "journal.jsonl").records if e["event"] == "lab_started")
    t_end = time.monotonic() + 20
    while time.monotonic() < t_end and _alive(lab_pid):
        time.sleep(0.2)
    assert not _alive(lab_pid)  # the lab went with its daemon
    frames, problems = Session.open(session).read_frames()
    assert len(frames) >= 10 and all(f.pose is not None for f in frames)
    out_dir = tmp_path / "sfm"
    p = subprocess.run([os.sys.executable, "-m", "n3dr", "sfm", "--session", str(session), "--out", str(out_dir),
                        "--workers", "1", "--no-progress"], capture_output=True, text=True, timeout=300, env=env(), cwd=REPO)
    assert p.returncode == 0, p.stdout + p.stderr
    stats = json.loads((out_dir / "stats.json").read_text())
    assert stats["total"] == len(frames) and stats["registered"] >= 2


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie counts as gone
        return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"
    except OSError:
        return False


@pytest.mark.slow
def test_stale_optitrack_stream_lands_that_uav(sessions: Path) -> None:
    rc, out, session = run_fly(sessions, "--uavs", "2", "--positioning", "optitrack", "--max-images", "30",
                               "--time-limit", "120", "--faults", "mocap_dropout_at_s=16,uavs=1")
    assert session is not None, out
    events = _journal(session)
    fault = next(e for e in events if e["event"] == "fault" and e.get("kind") == "mocap_stale")
    assert fault["uav"] == 1 and "stale" in fault["reason"]
    assert _final_state(events, 1) == "aborted"  # landed where it was: no position source left
    assert _final_state(events, 0) == "landed"
    assert rc == 0, out
