"""The recorder's run-end prediction from the pose feed (``FrameRecorder.watch_run``), hand-built poses."""

from __future__ import annotations

import math

from n3dr.geometry import CameraIntrinsics
from n3dr.link.crazyflie import Telemetry
from n3dr.link.hub import PoseHistory
from n3dr.mission.pilot import PilotState
from n3dr.mission.recorder import FrameRecorder


def _at(deg: float, r: float = 0.6, z: float = 1.0) -> tuple[float, float, float]:
    return (r * math.cos(math.radians(deg)), r * math.sin(math.radians(deg)), z)


def _recorder(ended: list[int]) -> FrameRecorder:
    return FrameRecorder(
        None, n_uavs=2, camera=CameraIntrinsics(324, 244, 183.0, 183.0, 162.0, 122.0), mount_pitch_down_rad=0.0,  # type: ignore[arg-type]
        source="optitrack", image_budget=100, queue_size=4, spacing_rad=math.radians(16), radius_m=0.6,
        section_of=lambda p: 0, on_stored=lambda fr: None, center_m=(0.0, 0.0, 1.0), novel_only=True,
        on_run_end=ended.append,
    )


def _fly(h: PoseHistory, t0: float, deg0: float, deg1: float, n: int = 11, dt: float = 0.025) -> float:
    """Samples from ``deg0`` to ``deg1`` along the 0.6 m orbit, one every ``dt``; returns the last time."""
    for k in range(n):
        h.add(Telemetry(t0 + k * dt, 0, _at(deg0 + (deg1 - deg0) * k / (n - 1)), 0.0))
    return t0 + (n - 1) * dt


def test_a_run_ends_when_the_uav_turns_back_over_its_images() -> None:
    """UAV 0 stored images every 16 degrees up to 60; flying on (60 → 64) its run goes on; once it
    turns back (66 → 64) its next capture (48) would revisit its image at 44: the run ends then,
    once, not at the revisit skip 1-2 s later. The other UAV, a UAV not scanning and a closed run
    are left alone."""
    ended: list[int] = []
    rec = _recorder(ended)
    rec._stored_m[0] = [_at(a) for a in (12.0, 28.0, 44.0, 60.0)]
    rec._run_open[0] = True
    h = PoseHistory()
    t = _fly(h, 100.0, 60.0, 64.0)
    rec.watch_run(0, PilotState.SCAN, _at(64.0), t, h)
    assert ended == [] and rec._run_open[0]
    t = _fly(h, t + 0.025, 66.0, 64.0)  # turned back
    rec.watch_run(0, PilotState.RETURN, _at(64.0), t, h)
    assert ended == []  # not scanning: its images merge at the mission's end anyway
    rec.watch_run(0, PilotState.SCAN, _at(64.0), t, h)
    assert ended == [0] and not rec._run_open[0] and rec.run_ends_predicted == 1
    rec.watch_run(0, PilotState.SCAN, _at(64.0), t + 0.1, h)
    rec.watch_run(1, PilotState.SCAN, _at(64.0), t + 0.1, h)  # UAV 1 has no open run
    assert ended == [0]


def test_a_hovering_uav_ends_its_run_but_the_static_orbit_never_does() -> None:
    ended: list[int] = []
    rec = _recorder(ended)
    rec._stored_m[0] = [_at(a) for a in (28.0, 44.0)]
    rec._run_open[0] = True
    h = PoseHistory()
    t = _fly(h, 50.0, 44.5, 44.5)  # holding still 0.5 degrees past its last image
    rec.novel_only = False  # the static orbit: no dynamic skip, so no run to end
    rec.watch_run(0, PilotState.SCAN, _at(44.5), t, h)
    assert ended == []
    rec.novel_only = True
    rec.watch_run(0, PilotState.SCAN, _at(44.5), t + 0.1, h)
    assert ended == [0]


def test_frames_on_the_way_to_another_ring_are_skipped() -> None:
    """With several rings a dynamic UAV climbs from one to the next at its azimuth; a frame whose
    height is more than the tolerance from the pilot's set-point is skipped (``between_rings``,
    ending the run); on the ring, at the set-point, it is not. Off (None): never."""
    import asyncio
    from types import SimpleNamespace

    ended: list[int] = []
    rec = _recorder(ended)
    rec.ring_change_tolerance_m = 0.05
    rec._run_open[0] = True
    h = PoseHistory()
    for k in range(11):  # climbing from 1.0 to 1.2 m at azimuth 30 over 0.25 s
        h.add(Telemetry(10.0 + 0.025 * k, 0, _at(30.0, z=1.0 + 0.02 * k), 0.0))
    frame = SimpleNamespace(t_header_mono=10.125, t_wall=0.0, image=None)
    climbing = SimpleNamespace(state=PilotState.SCAN, target=(*_at(30.0, z=1.45)[:2], 1.45, 0.0))
    asyncio.run(rec._handle(0, frame, climbing, h))  # at 1.1 m, set-point 1.45 m
    assert rec.counts[0].skipped["between_rings"] == 1 and ended == [0]
    rec.ring_change_tolerance_m = None
    rec.novel_only = False
    rec._last[0] = (_at(30.0, z=1.1), 0.0)  # just stored there: the spacing rule skips it instead
    asyncio.run(rec._handle(0, frame, climbing, h))
    assert rec.counts[0].skipped == {"between_rings": 1, "spacing": 1}
    rec.ring_change_tolerance_m = 0.05
    on_ring = SimpleNamespace(state=PilotState.SCAN, target=(*_at(30.0)[:2], 1.12, 0.0))  # 2 cm: on its ring
    asyncio.run(rec._handle(0, frame, on_ring, h))
    assert rec.counts[0].skipped == {"between_rings": 1, "spacing": 2}


def test_the_lowest_ring_has_its_own_capture_spacing() -> None:
    """``mission.flight.lowest_ring_capture_spacing_deg``: within the ring tolerance of a UAV's lowest
    ring altitude (UAV 1 flies 10 cm higher) the spacing is the lowest ring's; elsewhere, and when
    off, the general one; the revisit rule on that ring uses it too."""
    rec = _recorder([])
    assert rec.spacing_at(0, _at(0.0, z=1.0)) == math.radians(16)  # off
    rec.ring_change_tolerance_m, rec.lowest_ring_m, rec.lowest_ring_spacing_rad = 0.05, [1.0, 1.1], math.radians(11)
    assert rec.spacing_at(0, _at(0.0, z=1.03)) == math.radians(11)
    assert rec.spacing_at(0, _at(0.0, z=1.33)) == math.radians(16)  # the upper ring
    assert rec.spacing_at(1, _at(0.0, z=1.0)) == math.radians(16)  # UAV 1's lowest ring is at 1.1 m
    assert rec.spacing_at(1, _at(0.0, z=1.1)) == math.radians(11)
    # a frame 13 degrees on from UAV 0's last image: stored on the lowest ring, too close on the upper one
    from n3dr.mission.geometry import moved_enough, revisits

    assert moved_enough((_at(0.0), 0.0), (_at(13.0), 0.0), 0.6, rec.spacing_at(0, _at(13.0)))
    assert not revisits([_at(0.0)], _at(13.0), 0.6, rec.spacing_at(0, _at(13.0)))
    up = _at(13.0, z=1.33)
    assert not moved_enough((_at(0.0, z=1.33), 0.0), (up, 0.0), 0.6, rec.spacing_at(0, up))
    # the top ring's own spacing (mission.flight.top_ring_capture_spacing_deg), UAV 1 10 cm higher
    rec.top_ring_m, rec.top_ring_spacing_rad = [1.22, 1.32], math.radians(24)
    assert rec.spacing_at(0, _at(0.0, z=1.23)) == math.radians(24)
    assert rec.spacing_at(1, _at(0.0, z=1.23)) == math.radians(16)  # between UAV 1's rings
    assert rec.spacing_at(1, _at(0.0, z=1.31)) == math.radians(24)
    assert rec.spacing_at(0, _at(0.0, z=1.03)) == math.radians(11)  # the lowest ring keeps its own


class _FakeSession:
    def add_frame(self, **kw):
        from types import SimpleNamespace

        return SimpleNamespace(file=f"images/uav{kw['uav']}/x.png")

    def resolve(self, f):
        return f


def _valve_frame(stored_deg: tuple[float, ...], frame_deg: float, open_cell, stored: list, z: float = 1.1,
                 in_transit=None) -> dict:
    """UAV 1 stored images at ``stored_deg`` (the last one last) and nothing for 4 s, UAV 0 one a
    second ago (the shared valve is shut); its next scan frame is taken at ``frame_deg``."""
    import asyncio
    import time
    from types import SimpleNamespace

    rec = _recorder([])
    rec.session, rec.on_stored, rec.open_cell, rec.in_transit = _FakeSession(), stored.append, open_cell, in_transit
    for a in stored_deg:
        rec._stored_m[1].append(_at(a, z=z))
    rec._last[1] = (_at(stored_deg[-1], z=z), math.radians(stored_deg[-1]) + math.pi)
    now = time.monotonic()
    rec.counts[0].last_stored_mono = now - 1.0
    rec.counts[1].last_stored_mono = now - 4.0
    h = PoseHistory()
    for k in range(11):
        h.add(Telemetry(20.0 + 0.025 * k, 0, _at(frame_deg, z=z), math.radians(frame_deg) + math.pi))
    frame = SimpleNamespace(t_header_mono=20.2, t_wall=0.0, image=None)
    pilot = SimpleNamespace(state=PilotState.SCAN, target=(*_at(frame_deg)[:2], z, 0.0))
    asyncio.run(rec._handle(1, frame, pilot, h))
    return {"skipped": dict(rec.counts[1].skipped), "stored": rec.counts[1].stored}


def test_a_uav_held_in_a_narrow_arc_hole_gets_the_stall_valve_on_its_own() -> None:
    """Session 28's stall (tall, seed 1): UAV 1 held in a 30.5° hole between its images at 0.4° and
    30.9°. No frame in it is 16° (the capture spacing) from both, so each was skipped (``revisit`` or
    ``spacing``), and UAV 0's images every ~3 s kept the shared valve (no UAV stored for 3 s) shut.
    A frame at 14° lies 16.9° from the last image (far enough) but 13.6° from the one at 0.4° (a
    revisit). With ``open_cell`` the UAV's own 3 s without an image opens the valve in a cell the
    planner still wants photographed (half the spacing, for the revisit rule too): the frame is
    stored and splits the hole into 13.6° and 16.9°."""
    stored: list = []
    assert not _recorder([]).valve_open(1, _at(14.0))  # nobody stored anything yet: no valve
    before = _valve_frame((0.4, 30.9), 14.0, None, stored)  # the shared valve only
    assert before["stored"] == 0 and sum(before["skipped"].values()) == 1, before
    assert _valve_frame((0.4, 30.9), 14.0, lambda uav, pos: False, stored)["stored"] == 0  # a covered cell
    after = _valve_frame((0.4, 30.9), 14.0, lambda uav, pos: uav == 1, stored)
    assert after == {"skipped": {}, "stored": 1}, after
    assert len(stored) == 1 and stored[0].uav == 1


def test_the_stall_valve_stores_in_the_hole_not_back_at_an_image() -> None:
    """Session 29 (printed, seed 1, the top ring): UAV 1 closed its ring with a 26° hole between its
    images at 353° and 19° and was held there for 22 s; each valve opening stored the frame of the
    moment, wherever its slow orbit had taken it: 28°, then 19°, 29° and 18° again, within 1° of
    images it had, and nothing in the hole. Under the valve the revisit rule keeps half the spacing:
    back at 19.5° (0.5° from an image) the frame is a revisit, in the hole at 6° (13° from both
    ends) it is stored."""
    stored: list = []
    ring = (353.0, 19.0, 28.0)
    back = _valve_frame(ring, 19.5, lambda uav, pos: True, stored, z=1.32)
    assert back == {"skipped": {"revisit": 1}, "stored": 0}, back
    hole = _valve_frame(ring, 6.0, lambda uav, pos: True, stored, z=1.32)
    assert hole == {"skipped": {}, "stored": 1}, hole
    # the valve's own spacing: 9° on from the last image is enough (half of 16°), 7° is not
    assert _valve_frame((353.0, 19.0), 28.0, lambda uav, pos: True, stored, z=1.32)["stored"] == 1
    assert _valve_frame((353.0, 19.0), 26.0, lambda uav, pos: True, stored, z=1.32)["skipped"] == {"spacing": 1}


def test_the_stall_valve_is_shut_while_the_uav_flies_to_its_goal() -> None:
    """Session 29 (printed, seed 0): on its way to a hole the planner sent it to, UAV 0 stored valve
    images at half the spacing in between images it had (117° between 108° and 121°, 94° between
    89° and 98°). In transit (``in_transit``) the valve stays shut, whichever opened it (its own 3 s
    in an open cell, or no UAV storing for 3 s); holding there, it opens."""
    stored: list = []
    ring = (353.0, 19.0, 28.0)
    moving = _valve_frame(ring, 6.0, lambda uav, pos: True, stored, z=1.32, in_transit=lambda uav: uav == 1)
    assert moving["stored"] == 0 and sum(moving["skipped"].values()) == 1, moving
    holding = _valve_frame(ring, 6.0, lambda uav, pos: True, stored, z=1.32, in_transit=lambda uav: False)
    assert holding == {"skipped": {}, "stored": 1}, holding
    rec = _recorder([])
    import time

    rec.counts[0].last_stored_mono = rec.counts[1].last_stored_mono = time.monotonic() - 4.0  # nobody for 4 s
    assert rec.valve_open(1, _at(6.0))
    rec.in_transit = lambda uav: True
    assert not rec.valve_open(1, _at(6.0))


def test_the_shared_valve_lifts_the_revisit_rule_so_the_loop_gets_an_image() -> None:
    """Session 29 (gain, printed, budget 50): with the revisit rule kept under the shared valve (no
    UAV stored for 3 s), both UAVs slow-orbited regions whose every spot lay within half the spacing
    of an image, stored nothing for 115 s, so no merge and no decision came, and the mission ran to
    its time limit with 14 images. The shared valve lifts the rule (a frame back at 19.5°, next to
    the image at 19°, is stored); a UAV's own valve keeps it at half the spacing (skipped)."""
    import asyncio
    import time
    from types import SimpleNamespace

    def frame_at(deg: float, other_stored_s: float) -> dict:
        rec = _recorder([])
        rec.session, rec.on_stored, rec.open_cell = _FakeSession(), (lambda fr: None), (lambda uav, pos: True)
        for a in (353.0, 19.0, 28.0):
            rec._stored_m[1].append(_at(a))
        rec._last[1] = (_at(28.0), math.radians(28.0) + math.pi)
        now = time.monotonic()
        rec.counts[0].last_stored_mono = now - other_stored_s
        rec.counts[1].last_stored_mono = now - 4.0
        assert rec.valve(1, _at(deg)) == ("shared" if other_stored_s >= 3.0 else "own")
        h = PoseHistory()
        for k in range(11):
            h.add(Telemetry(20.0 + 0.025 * k, 0, _at(deg), math.radians(deg) + math.pi))
        pilot = SimpleNamespace(state=PilotState.SCAN, target=(*_at(deg)[:2], 1.0, 0.0))
        asyncio.run(rec._handle(1, SimpleNamespace(t_header_mono=20.2, t_wall=0.0, image=None), pilot, h))
        return {"skipped": dict(rec.counts[1].skipped), "stored": rec.counts[1].stored}

    assert frame_at(19.5, other_stored_s=5.0) == {"skipped": {}, "stored": 1}
    assert frame_at(19.5, other_stored_s=1.0) == {"skipped": {"revisit": 1}, "stored": 0}
