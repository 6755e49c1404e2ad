"""What a pilot flies while it scans a dynamic policy (``n3dr/mission/strategies.py``): a plan that is
the one the UAV flies already is not re-sent when the daemon says so (``keep_same``: the live model
has not grown since it was sent), the slow orbit goes on; a new one preempts at once."""

from __future__ import annotations

import asyncio
import contextlib

from n3dr.mission.strategies import DynamicScan, same_plan
from n3dr.planning.coverage import OrbitGeometry
from n3dr.planning.policies import UavPlan
from n3dr.planning.waypoints import Limits, Waypoint

GEOM = OrbitGeometry(center_m=(0.0, 0.0, 1.0), radius_m=0.7, altitude_m=1.0, delta_z_m=0.1, regions=4, slices=24)
LIMITS = Limits(max_speed_mps=0.3, max_yaw_rate_radps=0.8, geofence_min_m=(-2, -2, 0), geofence_max_m=(2, 2, 2), min_separation_m=0.5)


def _plan(region: int, goal: tuple[float, float, float], tag: float) -> UavPlan:
    """A go-to path of two waypoints and a slow orbit of three; ``tag`` marks each set-point's yaw."""
    path = (Waypoint((goal[0], goal[1] - 0.1, goal[2]), tag, 0.1), Waypoint(goal, tag + 0.01, 0.1))
    slow = tuple(Waypoint((goal[0] + dx, goal[1], goal[2]), tag + 0.1 + 0.01 * n, 0.1) for n, dx in enumerate((0.05, -0.05, 0.0)))
    return UavPlan(0, region, goal, tag, path, slow, 0.2, 0.2)


class _Journal:
    def __init__(self) -> None:
        self.events: list[tuple[str, dict]] = []

    def journal_event(self, event: str, **fields) -> None:
        self.events.append((event, fields))


class _Pilot:
    """What DynamicScan uses of :class:`~n3dr.mission.pilot.Pilot`; ``go_to`` records each yaw (the tag)."""

    index = 0

    def __init__(self) -> None:
        self.yaws: list[float] = []
        self.arrived = asyncio.Event()

    def position(self):
        return (0.7, 0.0, 1.0)

    async def go_to(self, wp, duration_s=None, *, wake_on=None) -> bool:
        self.yaws.append(round(wp[3], 3))
        for _ in range(3):
            await asyncio.sleep(0)
            if wake_on is not None and wake_on.is_set():
                return True
        return False

    async def wait(self, seconds, *, wake_on=None) -> bool:
        await asyncio.sleep(0)
        return False

    def _check_airworthy(self) -> None:
        return None


def test_the_plan_flown_already_is_kept_and_a_new_one_preempts() -> None:
    a = _plan(2, (-0.5, -0.5, 1.0), 1.0)
    same = _plan(2, (-0.49, -0.505, 1.0), 2.0)  # the next decision: same region, goal 1.1 cm away
    other = _plan(3, (0.5, -0.5, 1.0), 3.0)
    assert same_plan(a, same) and not same_plan(a, other)
    assert not same_plan(a, _plan(2, (-0.46, -0.5, 1.0), 4.0))  # 4 cm: another goal

    async def fly() -> tuple[_Pilot, list[bool]]:
        pilot, scan = _Pilot(), DynamicScan(GEOM, LIMITS, (0.0, 0.0, 1.0), 1, journal=_Journal())
        sent = [scan.set_plan(0, a)]
        task = asyncio.create_task(scan.scan(pilot))
        while len(pilot.yaws) < 2 + 3 + 1:  # path, one slow-orbit cycle, into the next
            await asyncio.sleep(0)
        sent.append(scan.set_plan(0, same, keep_same=True))
        n = len(pilot.yaws)
        while len(pilot.yaws) < n + 4:
            await asyncio.sleep(0)
        sent.append(scan.set_plan(0, other, keep_same=True))
        while 3.0 not in pilot.yaws or len(pilot.yaws) < pilot.yaws.index(3.0) + 2:
            await asyncio.sleep(0)
        task.cancel()
        return pilot, sent

    pilot, sent = asyncio.run(fly())
    fresh = DynamicScan(GEOM, LIMITS, (0.0, 0.0, 1.0), 1, journal=_Journal())
    fresh.current[0] = a
    assert fresh.set_plan(0, same) and fresh.plans[0] is same  # without keep_same: re-sent as before
    assert sent == [True, False, True]
    assert 2.0 not in pilot.yaws and 2.01 not in pilot.yaws  # the same plan was never flown: no restart of its path
    k = pilot.yaws.index(3.0)  # the new region's path came right after a slow-orbit set-point of the first plan
    assert set(pilot.yaws[:k]) <= {1.0, 1.01, 1.1, 1.11, 1.12} and pilot.yaws[k - 1] in (1.1, 1.11, 1.12)
    assert pilot.yaws[2:k].count(1.1) >= 2  # the slow orbit went on cycling
    assert pilot.yaws[k + 1] == 3.01


def test_a_uav_is_in_transit_on_its_plans_path_only() -> None:
    """``DynamicScan.in_transit``: true while the pilot flies a plan's go-to path, false on its slow
    orbit there, and false again when a new plan preempts the path (the recorder's stall valve is
    shut in transit, docs/architecture.md)."""
    a = _plan(2, (-0.5, -0.5, 1.0), 1.0)

    class Watch(_Pilot):
        def __init__(self, scan: DynamicScan) -> None:
            super().__init__()
            self.scan, self.seen = scan, []

        async def go_to(self, wp, duration_s=None, *, wake_on=None) -> bool:
            self.seen.append((round(wp[3], 3), self.scan.in_transit(0)))
            return await super().go_to(wp, duration_s, wake_on=wake_on)

    async def fly() -> list[tuple[float, bool]]:
        scan = DynamicScan(GEOM, LIMITS, (0.0, 0.0, 1.0), 1, journal=_Journal())
        pilot = Watch(scan)
        scan.set_plan(0, a)
        task = asyncio.create_task(scan.scan(pilot))
        while len(pilot.yaws) < 2 + 3:
            await asyncio.sleep(0)
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
        assert not scan.in_transit(0)
        return pilot.seen

    seen = asyncio.run(fly())
    assert seen[:5] == [(1.0, True), (1.01, True), (1.1, False), (1.11, False), (1.12, False)], seen
