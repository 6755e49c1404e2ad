"""Pure flight geometry of the daemon (hand-checked values)."""

from __future__ import annotations

import math

import pytest

from n3dr.mission.geometry import (
    bootstrap_points,
    clamp_to_fence,
    moved_enough,
    next_capture_position,
    orbit_waypoints,
    revisits,
    run_ends,
    section_of,
    start_azimuth,
    static_spacing_rad,
)


def test_orbit_waypoints_face_the_centre() -> None:
    wps = orbit_waypoints((0.0, 0.0, 0.0), 1.0, 1.2, math.pi, 2 * math.pi, math.radians(15))
    assert len(wps) == 25
    for x, y, z, yaw in wps:
        assert math.hypot(x, y) == pytest.approx(1.0)
        assert z == 1.2
        assert math.cos(yaw) * -x + math.sin(yaw) * -y == pytest.approx(1.0)  # body +x points at the centre


def test_section_of_with_offset() -> None:
    assert section_of((1.0, 0.01, 1.0), (0.0, 0.0, 0.0), 4) == 0
    assert section_of((-1.0, 0.01, 1.0), (0.0, 0.0, 0.0), 4) == 1
    assert section_of((0.0, -1.0, 1.0), (0.0, 0.0, 0.0), 4) == 3
    # with region 0 starting at 90°, the +x axis is in the last section
    assert section_of((1.0, 0.01, 1.0), (0.0, 0.0, 0.0), 4, math.pi / 2) == 3
    assert section_of((1.0, 0.0, 0.0), (0.0, 0.0, 0.0), 24) == 0


def test_clamp_to_fence() -> None:
    p, c = clamp_to_fence((2.5, -0.5, 0.1), (-2.0, -2.0, 0.2), (2.0, 2.0, 2.0))
    assert c and p == (2.0, -0.5, 0.2)
    p, c = clamp_to_fence((1.0, 1.0, 1.0), (-2.0, -2.0, 0.2), (2.0, 2.0, 2.0))
    assert not c and p == (1.0, 1.0, 1.0)


def test_capture_rule() -> None:
    r, sp = 1.0, math.radians(6)  # 6° on a 1 m orbit = 10.5 cm
    assert moved_enough(None, ((0, 0, 1), 0.0), r, sp)
    assert not moved_enough(((0, 0, 1), 0.0), ((0.1, 0, 1), 0.0), r, sp)
    assert moved_enough(((0, 0, 1), 0.0), ((0.11, 0, 1), 0.0), r, sp)
    assert moved_enough(((0, 0, 1), 0.0), ((0, 0, 1), math.radians(7)), r, sp)  # turned on the spot
    # novel views only (dynamic policies): a slow orbit's way back passes the images it stored
    stored = [(1.0, 0.0, 1.0), (math.cos(sp), math.sin(sp), 1.0)]
    assert revisits(stored, (math.cos(sp / 2), math.sin(sp / 2), 1.0), r, sp)  # between two stored images
    assert not revisits(stored, (math.cos(2.1 * sp), math.sin(2.1 * sp), 1.0), r, sp)  # just over one arc on (chord): new
    assert not revisits(stored, (1.0, 0.0, 1.11), r, sp)  # the other UAV's ring, 11 cm above: its own views
    assert not revisits([], (1.0, 0.0, 1.0), r, sp)
    # two UAVs, one ring, one turn each, 100 images: one every 7.2°
    assert math.degrees(static_spacing_rad(2, 1, 1.0, 100)) == pytest.approx(7.2)
    # a shared top ring (half a turn per UAV): 1.5 turns each, 2 UAVs, 150 images -> 7.2 degrees again
    assert math.degrees(static_spacing_rad(2, 1.5, 1.0, 150)) == pytest.approx(7.2)


def test_bootstrap_points_offset_sideways_facing_the_centre() -> None:
    (x0, y0, z0, a), (x1, y1, z1, b) = bootstrap_points(math.pi, (0.0, 0.0, 1.0), 0.7, 1.1, 0.08)
    assert (x0, y0, z0) == pytest.approx((-0.7, 0.0, 1.1))
    assert math.dist((x0, y0), (x1, y1)) == pytest.approx(0.08)
    assert x1 == pytest.approx(-0.7)  # tangent to the circle
    assert a == pytest.approx(0.0) and b == pytest.approx(math.atan2(-y1, 0.7))
    assert start_azimuth((1.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0) == pytest.approx(0.0)
    assert start_azimuth((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 1) == pytest.approx(math.pi)


def test_next_capture_position_goes_on_along_the_orbit() -> None:
    c, r, sp = (0.0, 0.0, 0.5), 1.0, math.radians(6)
    here = (math.cos(math.radians(40)), math.sin(math.radians(40)), 1.2)
    before = (math.cos(math.radians(39)), math.sin(math.radians(39)), 1.2)  # counter-clockwise
    nxt = next_capture_position(here, before, c, r, sp)
    assert nxt is not None
    assert math.degrees(math.atan2(nxt[1], nxt[0])) == pytest.approx(46.0)
    assert math.hypot(nxt[0], nxt[1]) == pytest.approx(1.0) and nxt[2] == 1.2
    assert math.dist(nxt, here) == pytest.approx(r * sp, rel=0.01)  # the capture rule's distance (chord ~ arc)
    back = next_capture_position(before, here, c, r, sp)  # clockwise
    assert back is not None and math.degrees(math.atan2(back[1], back[0])) == pytest.approx(33.0)
    # 15-degree sections: from 40 degrees counter-clockwise the next image (46) is in the next section
    assert section_of(here, c, 24) == 2 and section_of(nxt, c, 24) == 3
    # closer in (0.5 m) the same arc is twice the angle
    half = next_capture_position(tuple(0.5 * v for v in here[:2]) + (1.2,), tuple(0.5 * v for v in before[:2]) + (1.2,), c, r, sp)
    assert half is not None and math.degrees(math.atan2(half[1], half[0])) == pytest.approx(52.0)
    # fast along the orbit: 1 degree in 0.05 s and a frame every 0.2 s = 4 degrees per frame, so the
    # first frame 6 degrees on is two frames (8 degrees) on
    fast = next_capture_position(here, before, c, r, sp, earlier_s=0.05, frame_interval_s=0.2)
    assert fast is not None and math.degrees(math.atan2(fast[1], fast[0])) == pytest.approx(48.0)
    faster = next_capture_position(here, before, c, r, sp, earlier_s=0.02, frame_interval_s=0.2)  # 10 degrees per frame
    assert faster is not None and math.degrees(math.atan2(faster[1], faster[0])) == pytest.approx(50.0)
    slow = next_capture_position(here, before, c, r, sp, earlier_s=1.0, frame_interval_s=0.2)  # 0.2 degrees per frame
    assert slow is not None and math.degrees(math.atan2(slow[1], slow[0])) == pytest.approx(46.0)
    # hovering (1 mm of arc) or climbing in place: no prediction
    assert next_capture_position(here, (here[0] - 0.0007, here[1] + 0.0007, 1.2), c, r, sp) is None
    assert next_capture_position(here, (here[0], here[1], 0.8), c, r, sp) is None


def _on_orbit(deg: float, r: float = 1.0, z: float = 1.2) -> tuple[float, float, float]:
    return (r * math.cos(math.radians(deg)), r * math.sin(math.radians(deg)), z)


def test_run_ends_when_the_next_capture_would_be_skipped() -> None:
    """A run's end predicted from the motion: the next capture (6 degrees on, r = 1 m) lands on an
    earlier image of the UAV (turned back) or in a covered region, or the UAV hovers."""
    c, r, sp = (0.0, 0.0, 0.5), 1.0, math.radians(6)
    stored = [_on_orbit(a) for a in (22.0, 28.0, 34.0)]  # counter-clockwise run, last image at 40 is excluded
    here, before = _on_orbit(40.0), _on_orbit(39.0)
    assert not run_ends(here, before, c, r, sp, stored_m=stored)  # going on: 46 degrees is new
    # turned back 2 degrees past the last image: the next capture at 36 is 2 degrees from the image at 34
    assert run_ends(_on_orbit(42.0), _on_orbit(43.0), c, r, sp, stored_m=stored)
    # the same without the novel-view rule (stored_m None): no skip predicted
    assert not run_ends(_on_orbit(42.0), _on_orbit(43.0), c, r, sp)
    # heading into a covered region (45-90 degrees)
    covered = lambda p: 45.0 <= math.degrees(math.atan2(p[1], p[0])) < 90.0  # noqa: E731
    assert run_ends(here, before, c, r, sp, stored_m=stored, covered=covered)
    assert not run_ends(_on_orbit(30.0), _on_orbit(29.0), c, r, sp, covered=covered)  # 36 is not covered
    # hovering (1 mm of arc in the motion window): no new image soon
    assert run_ends(here, (here[0] - 0.0007, here[1] + 0.0007, 1.2), c, r, sp, stored_m=stored)
    assert not run_ends(here, None, c, r, sp, stored_m=stored)  # no motion known yet
