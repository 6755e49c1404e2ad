"""Thin asyncio adapter between the mission daemon and the pure planner.

The daemon feeds it UAV states (:meth:`CoverageManager.update_uav`, latest wins) and cloud
updates (:meth:`CoverageManager.submit`, a one-slot queue: a newer cloud replaces one not yet
planned on — only the latest cloud matters), and awaits decisions
(:meth:`CoverageManager.next_decision`). Planning runs in a worker thread
(``asyncio.to_thread``; numpy and open3d release the GIL) under a timeout, so the event loop
never blocks. Each decision is handed to ``record`` (e.g. ``Session.append_coverage``) before
it is published. The static policy's lap counter and the stall rule's streaks
(:class:`~n3dr.planning.stall.StallTracker`) are kept here: a decision that gives a cell up is
made again at once with that cell counted as covered, so the plan it publishes already sends
the UAV elsewhere (or ends the mission).
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import time
from collections.abc import Callable
from pathlib import Path

from n3dr.planning.assignment import UavState
from n3dr.planning.coverage import CoverageInput
from n3dr.planning.errors import PlanningError
from n3dr.planning.policies import CoverageDecision, PlannerSettings, decide
from n3dr.planning.stall import GivenUp, StallTracker

CAMERA_FILES = ("cameras.json", "images.json", "registered.json")


def sfm_update(sfm_iteration_dir: str | Path, iteration: int | None = None) -> CoverageInput:
    """The coverage input of one SfM merge: ``<dir>/points.ply`` and, when present, its cameras JSON."""
    from n3dr.planning.io import load_coverage_input

    d = Path(sfm_iteration_dir)
    cams = next((d / n for n in CAMERA_FILES if (d / n).is_file()), None)
    if iteration is None and d.name.isdigit():
        iteration = int(d.name)
    return load_coverage_input(d / "points.ply", cams, iteration)


class CoverageManager:
    """Owns the planner's state across updates; see the module docstring."""

    def __init__(
        self,
        settings: PlannerSettings,
        *,
        policy: str | None = None,
        record: Callable[[dict], None] | None = None,
        timeout_s: float = 30.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.settings = settings
        self.policy = policy or settings.policy
        self._record = record
        self._timeout_s = timeout_s
        self._states: dict[int, UavState] = {}
        self._pending: asyncio.Queue[CoverageInput] = asyncio.Queue(maxsize=1)
        self._decisions: asyncio.Queue[CoverageDecision] = asyncio.Queue(maxsize=1)
        self.static_steps_done = 0
        self.last: CoverageDecision | None = None
        self._clock = clock
        self.stall = StallTracker(settings.geom, min_decisions=0 if self.policy == "static" else settings.stall_decisions,
                                  min_s=settings.stall_s)
        self.newly_given_up: list[GivenUp] = []
        """The cells the last decision gave up (the daemon journals them)."""

    def update_uav(self, state: UavState) -> None:
        """Latest known pose of a UAV (cheap; call from telemetry)."""
        self._states[state.uav] = state

    def remove_uav(self, uav: int) -> bool:
        """Forget a UAV that is lost or landed: the next decisions spread every uncovered region
        over the remaining UAVs. Returns whether it was known."""
        return self._states.pop(int(uav), None) is not None

    def submit(self, inp: CoverageInput) -> None:
        """Queue a cloud update; an older one still waiting is dropped (latest wins)."""
        with contextlib.suppress(asyncio.QueueEmpty):
            self._pending.get_nowait()
        self._pending.put_nowait(inp)

    async def decide_now(self, inp: CoverageInput) -> CoverageDecision:
        """Plan on ``inp`` with the current UAV states (in a thread, under the timeout).

        A UAV removed while the plan was being made (lost, crashed, landed) gets no plan in the
        returned decision."""
        if not self._states:
            raise PlanningError("the coverage manager has no UAV state yet", hint="call update_uav() for every flying UAV first")
        states = list(self._states.values())
        positions = {st.uav: st.position_m for st in states}

        def plan() -> tuple[CoverageDecision, list[GivenUp]]:
            d = decide(inp, states, self.settings, policy=self.policy, static_steps_done=self.static_steps_done,
                       given_up=self.stall.cells())
            new = self.stall.observe(d, positions, self._clock())
            if new:  # counted as covered from now on: plan again so this decision already acts on it
                d = decide(inp, states, self.settings, policy=self.policy, static_steps_done=self.static_steps_done,
                           given_up=self.stall.cells())
            return d, new

        try:
            decision, self.newly_given_up = await asyncio.wait_for(asyncio.to_thread(plan), timeout=self._timeout_s)
        except (TimeoutError, asyncio.TimeoutError):
            raise PlanningError(f"planning took longer than {self._timeout_s} s") from None
        gone = sorted({p.uav for p in decision.plans} - set(self._states))
        if gone:  # lost, crashed or landed while the plan was being made: their plans go nowhere
            decision = dataclasses.replace(decision, plans=tuple(p for p in decision.plans if p.uav in self._states))
        if not decision.terminate:
            self.static_steps_done += 1
        self.last = decision
        if self._record is not None:
            self._record(decision.to_record())
        return decision

    async def run(self) -> None:
        """Plan on every submitted cloud until cancelled; stops after a terminating decision."""
        while True:
            inp = await self._pending.get()
            decision = await self.decide_now(inp)
            with contextlib.suppress(asyncio.QueueEmpty):
                self._decisions.get_nowait()  # an unread older decision is superseded
            self._decisions.put_nowait(decision)
            if decision.terminate:
                return

    async def next_decision(self, timeout_s: float | None = None) -> CoverageDecision:
        """Await the next decision published by :meth:`run`."""
        return await asyncio.wait_for(self._decisions.get(), timeout=timeout_s)
