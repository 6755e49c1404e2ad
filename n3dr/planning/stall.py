"""The stall rule: a cell a UAV has flown for a while without any of its scores rising is given up.

Algorithm 1 sends a UAV to the worst region and waits there until the region is covered. Its
stop rule has parts that flying more of the same arc cannot always raise: measured in the virtual
lab (tall, seed 0, budget 100, session 27), region 3's view rule read f = 0.941 against the 0.95
asked in all of 40 decisions from decision 28 on. UAV 1 slow-orbited the region's centre on its
ring, its new images (the stall valve's, every ~3 s) saw what the earlier ones had seen, and the
mission flew on to the 150 s time limit with 85 images where the rest of the object had been
covered after ~50.

The rule: a (region, ring) cell (ring 0 with one ring) is **flown** in a decision when a UAV is
sent to it and is already inside it (its azimuth in the region's sector, its altitude nearest
that ring's). A cell's **progress** is the vector (S_k / τ_k capped at 1, f_k, a_jk) of the
decision's scores; it rises when any part rises by more than :data:`PROGRESS_EPS` over the best
seen so far. A cell that is not covered, has been flown in ``min_decisions`` decisions and for
``min_s`` seconds (the time between consecutive decisions in which it was flown) since its
progress last rose, and that has some SfM points (S_k > 0: a cell without any waits for the live
SfM, not for the flight), is **given up**: from then on the planner counts it as covered
(:func:`~n3dr.planning.policies.decide`, ``given_up``), so the UAVs go elsewhere and the mission
ends when everything else is covered. Each give-up is journaled with its scores, so the operator
sees which part of the object the stop rule could not confirm.

What a give-up cannot hide: the evaluation's geometric coverage
(:func:`n3dr.mission.metrics.geometric_coverage`) is measured on the truth surface, not on the
planner's scores. Pure state, no I/O; the clock is the caller's.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from n3dr.planning.assignment import UavState, current_region
from n3dr.planning.view_coverage import capture_rings

PROGRESS_EPS = np.array([0.01, 0.002, 0.002])
"""Smallest rise of (S_k / τ_k, f_k, a_jk) that counts as progress: 1 % of τ_k; f_k and a_jk one
sample in ~500 (a region's hull has 300–900 samples at the default 1.5 cm spacing; its arc is
sampled every 0.25°, 360 per quadrant)."""


@dataclass(frozen=True)
class GivenUp:
    """A cell given up by the stall rule, with what it had reached (journaled as ``cell_given_up``)."""

    region: int
    ring: int
    decisions: int
    flown_s: float
    iteration: int | None
    ratio: float
    """S_k / τ_k capped at 1 (the gain policy: its covered fraction)."""
    seen: float | None
    arc: float | None

    def to_record(self) -> dict:
        r = lambda v: None if v is None else round(float(v), 4)  # noqa: E731
        return {"region": self.region, "ring": self.ring, "decisions": self.decisions, "flown_s": round(self.flown_s, 2),
                "iteration": self.iteration, "ratio": r(self.ratio), "seen": r(self.seen), "arc": r(self.arc)}

    def describe(self) -> str:
        parts = [f"{name} {v:.3f}" for name, v in (("S/τ", self.ratio), ("f", self.seen), ("a", self.arc)) if v is not None]
        return (f"region {self.region} ring {self.ring} given up after {self.decisions} decisions, {self.flown_s:.0f} s flown "
                f"without progress ({', '.join(parts)})")


@dataclass
class _Streak:
    best: np.ndarray
    decisions: int = 0
    flown_s: float = 0.0
    last_flown_t: float | None = None


def _ratio(r) -> float:
    """S_k / τ_k capped at 1 (the gain policy, without τ: its covered fraction)."""
    if r.tau is None:
        return min(float(r.score), 1.0)
    return 1.0 if r.tau <= 0 else min(float(r.score) / float(r.tau), 1.0)


def cell_progress(decision) -> dict[tuple[int, int], tuple[tuple[float, float | None, float | None], bool]]:
    """``{(region, ring): ((S_k / τ_k capped at 1, f_k, a_jk), covered)}`` of a
    :class:`~n3dr.planning.policies.CoverageDecision` (f and a None where the decision has none);
    one ring: the regions' own f_k and a_k, ring 0."""
    if decision.cells:
        return {(c.region, c.ring): ((_ratio(decision.regions[c.region]), c.seen, c.arc), bool(c.covered))
                for c in decision.cells}
    return {(r.index, 0): ((_ratio(r), r.seen, r.arc), bool(r.covered)) for r in decision.regions}


def _vector(parts: tuple[float, float | None, float | None]) -> np.ndarray:
    return np.array([0.0 if v is None else float(v) for v in parts])


def uav_cell(position_m, uav: int, geom) -> tuple[int, int]:
    """The (region, ring) cell a UAV at ``position_m`` is in: its azimuth's region
    (:func:`~n3dr.planning.assignment.current_region`) and its capture ring
    (:func:`~n3dr.planning.view_coverage.capture_rings`: the ring whose altitude for this UAV,
    Δz included, is nearest its height)."""
    pos = tuple(float(v) for v in position_m)
    k = current_region(UavState(int(uav), pos), geom)
    j = int(capture_rings(np.asarray([pos]), geom, np.asarray([int(uav)]))[0])
    return k, j


@dataclass
class StallTracker:
    """The stall rule of the module docstring across a mission's decisions (0 ``min_decisions``: off)."""

    geom: object
    min_decisions: int = 8
    min_s: float = 20.0
    given_up: dict[tuple[int, int], GivenUp] = field(default_factory=dict)
    _streaks: dict[tuple[int, int], _Streak] = field(default_factory=dict)

    @property
    def enabled(self) -> bool:
        return self.min_decisions > 0

    def cells(self) -> frozenset[tuple[int, int]]:
        """The (region, ring) cells given up so far."""
        return frozenset(self.given_up)

    def observe(self, decision, positions_m: dict[int, tuple[float, float, float]], now_s: float) -> list[GivenUp]:
        """Update the streaks with one decision (the UAVs where they were when it was made, at time
        ``now_s``); returns the cells given up by it."""
        if not self.enabled or decision.terminate:
            return []
        flown = set()
        for p in decision.plans:  # without cells (one ring, or the gain policy) a region is ring 0's cell
            pos = positions_m.get(p.uav)
            if pos is None:
                continue
            k, j = uav_cell(pos, p.uav, self.geom)
            if decision.cells and (k, j) == (p.region, p.ring):
                flown.add((k, j))
            elif not decision.cells and k == p.region:
                flown.add((k, 0))
        new: list[GivenUp] = []
        for cell, (parts, covered) in cell_progress(decision).items():
            if cell in self.given_up:
                continue
            if covered:
                self._streaks.pop(cell, None)
                continue
            v = _vector(parts)
            st = self._streaks.get(cell)
            if st is None or np.any(v > st.best + PROGRESS_EPS):  # progress: a new streak
                st = _Streak(best=v if st is None else np.maximum(st.best, v))
                self._streaks[cell] = st
            if cell in flown:
                if st.last_flown_t is not None:
                    st.flown_s += max(0.0, now_s - st.last_flown_t)
                st.last_flown_t = now_s
                st.decisions += 1
            else:
                st.last_flown_t = None  # the time until it is flown again does not count
            # a cell without a single SfM point (S_k = 0; gain: no covered bin) waits for the SfM, not
            # for the flight: measured (session 28, gain, budget 150), region 2 was given up at 35 s
            # with score 0 and reached 0.48 at 45 s, when the live model took its images in
            if st.decisions >= self.min_decisions and st.flown_s >= self.min_s and v[0] > 0.0:
                g = GivenUp(cell[0], cell[1], st.decisions, st.flown_s, decision.iteration, *parts)
                self.given_up[cell] = g
                self._streaks.pop(cell, None)
                new.append(g)
        return new
