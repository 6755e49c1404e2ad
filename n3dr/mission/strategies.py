"""What a pilot flies while it scans: the static orbit or the coverage planner's plans.

* :class:`StaticOrbit` — the paper's baseline: from its take-off azimuth, ``revolutions`` turns on
  each ring of the orbit plan (lowest first, UAV i at +i·Δz), yaw locked on the object centre.
* :class:`DynamicScan` — the closed loop: each :class:`~n3dr.planning.policies.UavPlan` (go-to path
  along the orbit to the region, then its slow orbit) replaces the previous one at once; while no
  plan is new the UAV slow-orbits inside its current region (paper Section III-A). With several
  rings a plan's first go-to climbs or descends to its ring (``UavPlan.ring``), and the slow orbit
  stays on it.
"""

from __future__ import annotations

import asyncio
import math
from typing import Any

import numpy as np

from n3dr.mission.geometry import orbit_waypoints, start_azimuth
from n3dr.mission.pilot import Pilot


class StaticOrbit:
    def __init__(self, orbit: Any, *, speed_mps: float, revolutions: float, journal: Any, step_deg: float = 15.0,
                 ring_turns: list[float] | None = None) -> None:
        self.orbit = orbit
        self.ring_turns = ring_turns or [1.0] * orbit.n_rings  # turns per revolution on each ring (the top ring is shared)
        self.speed_mps = speed_mps
        self.revolutions = revolutions
        self.journal = journal
        self.step_rad = math.radians(step_deg)

    async def scan(self, pilot: Pilot) -> None:
        o, i = self.orbit, pilot.index
        c = tuple(float(v) for v in o.center_m)
        a0 = start_azimuth(pilot.s.start_m, c, i)
        for ring in range(o.n_rings):
            wps = orbit_waypoints(c, o.radius_m, o.altitude_m(i, ring), a0, 2 * math.pi * self.revolutions * self.ring_turns[ring],
                                  self.step_rad)
            await pilot.go_to(wps[0])  # onto the ring (or up to the next one)
            self.journal.journal_event("ring", uav=i, ring=ring, altitude_m=round(o.altitude_m(i, ring), 3))
            leg_s = max(0.5, o.radius_m * self.step_rad / self.speed_mps)
            for wp in wps[1:]:
                self.journal.journal_event("waypoint", uav=i, position_m=[round(v, 3) for v in wp[:3]], yaw_rad=round(wp[3], 3))
                await pilot.go_to(wp, leg_s)
                pilot._check_airworthy()

    def set_plan(self, uav: int, plan: Any, *, keep_same: bool = False) -> bool:  # the static orbit ignores the planner
        return False


SAME_GOAL_M = 0.02
"""Two plans with goals this close (same region and ring) are the same plan (:meth:`DynamicScan.set_plan`)."""


def same_plan(a: Any, b: Any) -> bool:
    """Same region, ring and goal within :data:`SAME_GOAL_M`."""
    return (a.region == b.region and getattr(a, "ring", 0) == getattr(b, "ring", 0)
            and math.dist(a.position_m, b.position_m) <= SAME_GOAL_M)


class DynamicScan:
    def __init__(self, geom: Any, limits: Any, centroid_m: tuple[float, float, float], n_uavs: int, *, journal: Any) -> None:
        self.geom = geom
        self.limits = limits
        self.centroid = np.asarray(centroid_m, float)
        self.journal = journal
        self.plans: list[Any] = [None] * n_uavs
        self.events = [asyncio.Event() for _ in range(n_uavs)]
        self.current: list[Any] = [None] * n_uavs
        self.transit: list[bool] = [False] * n_uavs
        """Per UAV: flying a plan's path to its goal (False once it holds or slow-orbits there)."""

    def in_transit(self, uav: int) -> bool:
        """UAV ``uav`` flies a plan's path to its goal (the recorder's stall valve stays shut)."""
        return self.transit[uav]

    def set_plan(self, uav: int, plan: Any, *, keep_same: bool = False) -> bool:
        """Newest plan wins: the pilot leaves whatever it flies for it at once — unless ``keep_same``
        and it is the plan the UAV flies already (same region, ring and goal within ``SAME_GOAL_M``,
        none newer pending): then the UAV goes on with it (returns False). The daemon keeps it while
        the live model has not grown since the plan was sent: re-sending it would only restart the
        same path and cut the slow orbit short at its start (measured in the crashed-UAV fault test:
        with the model stuck at 9 registered, a merge every 3–10 s re-sent UAV 0 the same goal twelve
        times, and its images alternated between the same two spots of the slow orbit's first half)."""
        cur = self.current[uav]
        if keep_same and self.plans[uav] is None and cur is not None and same_plan(cur, plan):
            return False
        self.plans[uav] = plan
        self.events[uav].set()
        return True

    def _local_slow_orbit(self, pilot: Pilot) -> list[Any]:
        from n3dr.planning.waypoints import (
            orbit_azimuth,
            slow_orbit_amplitude,
            slow_orbit_waypoints,
        )

        g = self.geom
        pos = np.asarray(pilot.position() or (0.0, 0.0, pilot.s.altitude_m))
        az = orbit_azimuth(pos, g)
        cur = self.current[pilot.index]
        z = pilot.s.altitude_m if cur is None else float(cur.position_m[2])  # the ring it flies now
        amp = slow_orbit_amplitude(g, [az], [z], self.limits)[0]
        return slow_orbit_waypoints(g, az, amp, z, self.centroid, self.limits)

    async def scan(self, pilot: Pilot) -> None:
        i, ev = pilot.index, self.events[pilot.index]
        while True:
            plan, self.plans[i] = self.plans[i], None
            ev.clear()
            if plan is None:
                hold = self._local_slow_orbit(pilot)
            else:
                self.current[i] = plan
                self.journal.journal_event("waypoint", uav=i, region=plan.region, ring=getattr(plan, "ring", 0),
                                           position_m=[round(v, 3) for v in plan.position_m], yaw_rad=round(plan.yaw_rad, 3),
                                           segments=len(plan.path), duration_s=round(plan.duration_s, 2))
                preempted = False
                self.transit[i] = True
                try:
                    for wp in plan.path:
                        if await pilot.go_to((*wp.position_m, wp.yaw_rad), max(wp.duration_s, 0.1), wake_on=ev):
                            preempted = True
                            break
                        pilot._check_airworthy()
                finally:
                    self.transit[i] = False
                if preempted:
                    continue
                hold = list(plan.slow_orbit)
            await self._hold(pilot, hold, ev)

    async def _hold(self, pilot: Pilot, wps: list[Any], ev: asyncio.Event) -> None:
        """Slow-orbit (or hover when there is no room) until a new plan arrives."""
        if not wps:
            while not await pilot.wait(1.0, wake_on=ev):
                pilot._check_airworthy()
            return
        while True:
            for wp in wps:
                if await pilot.go_to((*wp.position_m, wp.yaw_rad), max(wp.duration_s, 0.1), wake_on=ev):
                    return
                pilot._check_airworthy()
