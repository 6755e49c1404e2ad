"""``n3dr fly`` against the virtual lab through real cflib (udp://) and CPX (TCP), as a user runs it."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import REPO, env, run_fly

from n3dr.session import Session, read_jsonl


def _events(session: Path) -> list[dict]:
    return Session.open(session).read_journal().records


def _transitions(events: list[dict], uav: int) -> list[str]:
    return [e["to"] for e in events if e["event"] == "state" and e["uav"] == uav]


def _check_last_image_triggers(session: Path, events: list[dict], *, min_right: float, min_flagged: float,
                               require_merges: bool = True) -> None:
    """The recorder flags a scan image as its section's last when the UAV's next capture lies beyond the
    boundary, and that image triggers the section's merge (``last_image``) at once — not when the pose
    feed later sees the crossing (``section``, the fallback: reversals, a new plan). ``require_merges``
    False: a dynamic mission whose merges were all triggered by predicted run ends (``run_end``, which
    fire first when a UAV's next capture would be skipped) may have none; the flags are still checked."""
    merges = [e for e in events if e["event"] == "sfm_update" and e["trigger"] == "last_image"]
    assert merges or not require_merges, [e["trigger"] for e in events if e["event"] == "sfm_update"]
    # triggered when the image is submitted: before, the pose feed saw the crossing one capture interval
    # later (0.2-0.8 s measured, the largest part of the loop latency)
    assert all(e["trigger_delay_s"] < 0.05 for e in merges), [round(e["trigger_delay_s"], 3) for e in merges]
    scan: dict[int, list[dict]] = {}
    for f in read_jsonl(session / "frames.jsonl").records:
        if f.get("state") == "scan":
            scan.setdefault(f["uav"], []).append(f)
    pairs = [(a, b) for fs in scan.values() for a, b in zip(fs[:-1], fs[1:], strict=True)]
    flagged = [b["section"] != a["section"] for a, b in pairs if a.get("last_of_section")]
    changes = [bool(a.get("last_of_section")) for a, b in pairs if b["section"] != a["section"]]
    print(f"last_of_section: {sum(flagged)}/{len(flagged)} right, {sum(changes)}/{len(changes)} section changes flagged")
    assert flagged and sum(flagged) >= min_right * len(flagged), (sum(flagged), len(flagged))
    assert sum(changes) >= min_flagged * len(changes), (sum(changes), len(changes))


def test_bad_set_exits_2_without_a_session(sessions: Path) -> None:
    p = subprocess.run([sys.executable, "-m", "n3dr", "fly", "--sim", "--sessions", str(sessions), "--set", "mission.regions=-3"],
                       capture_output=True, text=True, timeout=60, env=env(), cwd=REPO)
    assert p.returncode == 2
    assert "mission.regions" in p.stderr and len(p.stderr.strip().splitlines()) == 1
    assert not sessions.exists()  # nothing flown, no session folder
    p = subprocess.run([sys.executable, "-m", "n3dr", "fly", "--sim", "--sessions", str(sessions), "--aideck", "nohost"],
                       capture_output=True, text=True, timeout=60, env=env(), cwd=REPO)
    assert p.returncode == 2 and "HOST:PORT" in p.stderr and not sessions.exists()
    p = subprocess.run([sys.executable, "-m", "n3dr", "fly", "--sessions", str(sessions), "--positioning", "optitrack"],
                       capture_output=True, text=True, timeout=60, env=env(), cwd=REPO)
    assert p.returncode == 2 and "mocap_host" in p.stderr and not sessions.exists()


@pytest.mark.slow
def test_static_two_uav_mission_poses_match_truth(sessions: Path) -> None:
    rc, out, session = run_fly(sessions, "--static", "--uavs", "2", "--positioning", "optitrack", "--max-images", "24",
                               "--time-limit", "120")
    assert rc == 0, out
    assert session is not None and (session / "orbit.json").exists() and (session / "truth" / "object.ply").exists()
    events = _events(session)
    for k in (0, 1):  # the explicit state machine, every transition journaled
        assert _transitions(events, k) == ["reset_estimator", "preflight", "arm", "takeoff", "bootstrap", "scan", "return",
                                           "land", "landed"]
    summary = [e for e in events if e["event"] == "summary"][-1]
    assert summary["outcome"] in ("orbit_flown", "budget")
    # each landed drone's camera (on its legs, facing the object) sees the room: pixel std 32.6-32.9 measured
    # (2.0 while the simulated body sat in the floor plane; the pre-flight check rejects ≤ 6)
    ok = {e["uav"]: e["camera_std"] for e in events if e["event"] == "preflight_ok"}
    assert set(ok) == {0, 1} and all(v > 20.0 for v in ok.values()), ok
    # OptiTrack through motioncapture's real optitrack backend, from the lab's NatNet peer on loopback,
    # forwarded to each drone with send_extpose at ≥ 50 Hz (checked before take-off; here over the flight)
    assert any(e["event"] == "mocap_connected" for e in events)
    t_first = min(e["t"] for e in events if e["event"] == "state" and e["to"] == "preflight")
    for body in summary["mocap"]:
        assert body["forwarded"] / (summary["t"] - t_first) >= 50.0, body
    frames, problems = Session.open(session).read_frames()
    assert problems == [] and {f.uav for f in frames} == {0, 1}
    assert len(frames) <= 24
    truth = read_jsonl(session / "truth" / "frames.jsonl").records
    errs, dts, allow = [], [], []
    for f in frames:
        assert f.pose is not None and f.pose.source == "optitrack" and f.pose.quat_xyzw is not None
        # the image's stamp is its exposure: header arrival (stamped at recv on the stream's reader thread)
        # minus camera.capture_latency_s (the sim preset sets it to the lab's fixed exposure-to-header
        # delay); the truth frame exposed closest to it is this image
        t = min((r for r in truth if r["uav"] == f.uav), key=lambda r: abs(r["t_capture"] - f.t_capture))
        dts.append(f.t_capture - t["t_capture"])
        errs.append(float(np.linalg.norm(np.subtract(f.pose.position_m, t["position_m"]))))
        # OptiTrack noise (sub-mm) + interpolation of its 120 Hz stream + the motion during the stamp error
        # at ≤ 0.5 m/s (the fastest the truth shows between orbit and ring changes)
        allow.append(0.012 + 0.5 * abs(dts[-1]))
    errs, dts, allow = np.array(errs), np.array(dts), np.array(allow)
    # stamp − exposure: what is left is the lab's send slack (≤ 30 ms, a later frame is not sent) and the
    # host's recv wake-up. Measured (scripts/bench_stamps.py → docs/bench_stamps*.json, 2 shared cores):
    # max 5-19 ms quiet, 44-55 ms beside 2 busy processes (once 0.12 s); reading on the event loop under
    # that load: 0.25 s. 0.1 s = half the frame period: beyond it the nearest-exposure match is ambiguous.
    bad = [(f.file, round(float(d), 4)) for f, d in zip(frames, dts, strict=True) if abs(d) >= 0.1]
    assert not bad, bad
    # position: the image's pose comes from the host's own OptiTrack stream at the exposure (sub-mm
    # noise + interpolation), so every frame lies within 1.2 cm + the motion during its stamp error.
    # Measured: max 4 mm quiet, 17 mm beside 2 busy processes (from the drone's estimate, as before:
    # 67-69 mm, the drone's external pose arriving late while the daemon plans)
    over = [(f.file, round(float(e), 4), round(float(d), 4)) for f, e, d, a in zip(frames, errs, dts, allow, strict=True) if e > a]
    assert not over, over
    assert np.median(errs) < 0.003, errs.round(4)
    # hovering (the bootstrap images): no motion during the camera's latency, only OptiTrack noise and wobble
    boot = np.array([e for e, f in zip(errs, frames, strict=True) if "bootstrap" in f.extra])
    assert len(boot) == 4 and np.all(boot < 0.005), boot
    # UAV 1 flies Δz = 10 cm above UAV 0 (the paper's altitude offset)
    z = {k: np.median([f.pose.position_m[2] for f in frames if f.uav == k]) for k in (0, 1)}
    assert z[1] - z[0] == pytest.approx(0.10, abs=0.02)
    # the near-RT SfM ran on the journaled images and the coverage manager recorded its scores; on the
    # regular orbit the recorder's last-of-section flag is nearly always right (38/39 measured at 64 images)
    assert any(e["event"] == "sfm_update" for e in events)
    _check_last_image_triggers(session, events, min_right=0.8, min_flagged=0.8)
    assert (session / "coverage.jsonl").exists()
    orbit = json.loads((session / "orbit.json").read_text())
    r = [np.hypot(*np.subtract(f.pose.position_m[:2], orbit["center_m"][:2])) for f in frames if f.extra.get("state") == "scan"]
    assert np.all(np.abs(np.array(r) - orbit["radius_m"]) < 0.05)


@pytest.mark.slow
def test_dynamic_two_uav_mission_terminates_by_coverage_before_its_budget(sessions: Path) -> None:
    # With the current coverage (largest DBSCAN cluster at eps 3 cm) the two sides of the printed
    # object form separate clusters and min S_k never reaches τ in test time; a wider DBSCAN
    # neighbourhood and a fixed τ = 40 (per region, 1 cm voxels) make termination reachable.
    rc, out, session = run_fly(sessions, "--uavs", "2", "--regions", "4", "--max-images", "120", "--time-limit", "150",
                               "--set", "planning.dbscan_eps_m=0.08", "--set", "mission.tau_coverage=40")
    assert rc == 0, out
    assert session is not None
    events = _events(session)
    summary = [e for e in events if e["event"] == "summary"][-1]
    assert summary["outcome"] == "covered", summary
    frames, _ = Session.open(session).read_frames()
    assert len(frames) < 120  # terminated by coverage, not by the budget
    decisions = [e for e in events if e["event"] == "coverage_decision"]
    assert decisions[-1]["terminate"] and min(decisions[-1]["scores"]) >= 40
    assert min(decisions[-1]["seen"]) >= 0.95, decisions[-1]  # every region photographed from its own arc (view rule)
    moving = [d for d in decisions if not d["terminate"]]
    assert moving and all(len({p["region"] for p in d["plans"]}) == len(d["plans"]) == 2 for d in moving)  # distinct regions
    cov = read_jsonl(session / "coverage.jsonl").records
    assert len(cov) == len(decisions)
    # every plan's yaw faces the object centre from its goal
    for d in moving:
        for p in d["plans"]:
            x, y, _ = p["goal_m"]
            assert abs(np.arctan2(-y, -x) - p["yaw_rad"]) % (2 * np.pi) < 0.05 or abs(abs(np.arctan2(-y, -x) - p["yaw_rad"]) - 2 * np.pi) < 0.05
    for k in (0, 1):
        assert _transitions(events, k)[-1] == "landed"
    # a merge triggered from the pose feed: a section left, a section's last image, or (since stop 22) a
    # run's end predicted from the pose feed — which takes most merges, so a mission may have no other
    assert any(e["event"] == "sfm_update" and e["trigger"] in ("section", "last_image", "run_end") for e in events)
    # (session 25: on a slower day every merge of this mission was a run end: no last_image merge at all)
    _check_last_image_triggers(session, events, min_right=0.5, min_flagged=0.5, require_merges=False)
    # frames in a region the latest decision has covered are not stored (the budget goes to the rest);
    # the 3 s no-image valve may let a few through
    # and a slow orbit's way back does not photograph the same positions again (revisit). Either
    # rule may see few frames in one run (covered_region per run: 0-86 per UAV, revisit 3-46, 8
    # runs), so the test asks that the two together kept frames out.
    skipped = sum(c["skipped"].get("covered_region", 0) + c["skipped"].get("revisit", 0) for c in summary["images"])
    assert skipped > 0, summary["images"]
    print("covered_region skips", skipped, "stored", len(frames))
