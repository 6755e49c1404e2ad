"""The (ring, region) cells of an orbit plan with several rings: algorithm1's view and arc rules per cell.

:func:`~n3dr.planning.orbit.plan_orbit` gives a tall object 2–3 rings, each looking at one
horizontal slab of it. The regions of :mod:`~n3dr.planning.coverage` are azimuth sectors, so with
one region per sector a UAV that flies only the lowest ring fills every region's view and arc rule
while the upper slab is seen only obliquely from below (measured on the ``tall`` scene, session 22:
algorithm1 stopped "covered" after 42 images, all on ring 0, at 83.5 % of the static orbit's
geometric coverage). With J > 1 rings the arc half of the stop rule is therefore kept per cell
(ring j, region k):

* a capture belongs to the ring of its UAV whose altitude (Δz included) is nearest its height
  (:func:`~n3dr.planning.view_coverage.capture_rings`);
* a_jk: the arc rule on ring j's captures alone (every UAV together, gap ``view_max_gap_deg``), so
  every ring has to be flown along every region's arc without a hole above 24°. The per-UAV gap
  (``view_max_ring_gap_deg``) stays a one-ring rule: there the UAVs' Δz is the only vertical spread
  of the views, with rings the rings give it (static's images of the tall scene, thinned to every
  5th per UAV and ring — 20 images — keep its 0.928 geometric coverage; one ring alone gives
  0.72–0.76). Measured with it on the lowest ring as well (5e1e07b, reverted; seed 0, budget 100):
  tall 70 images instead of 46 for the same 0.928, printed with its top ring 61 images (80 % of
  static's) and 0.825 instead of 49 (64 %) and 0.815;
* on the **lowest ring** the arc counts only the captures taken at the lowest altitude (the
  lowest flying UAV's ring 0, within Δz / 2, or lower: :func:`lowest_altitude`), and only that UAV
  is ranked for its holes (for the others those cells read as if the arc were flown). Surfaces
  that face down are seen from there alone: printed with its top ring (seed 0, budget 100,
  session 23's missions, truth mesh), 80 % of the surface static saw and algorithm1 missed faced
  down, static without UAV 1's ring-0 images kept 0.8319 of its 0.8325, and the 6 images a greedy
  search adds to algorithm1's to pass static's coverage were all UAV 0's ring-0 images (its own
  ring-0 arc had a 62° hole that UAV 1's images, 10 cm higher, closed for the pooled rule). With
  one UAV left it is the lowest;
* S_k (the SfM's points) and f_k (the view rule on the region's hull, every camera of its sector
  whatever its ring) stay per region, shared by its cells. (A view rule per cell — own cameras on
  the cell's ring, hull samples by the ring that views them best — was tried first: the top ring
  that :func:`~n3dr.planning.orbit.plan_orbit` adds above a one-ring object, flown half a turn per
  UAV, has too few own cameras per sector, so a complete static capture of the printed block did
  not read as covered and the dynamic mission never terminated.)
* cell (j, k) is covered when S_k ≥ τ_k, f_k ≥ f_min and a_jk = 1; region k when all its cells
  are; the object when every region is. The planner ranks cells like regions (to photograph, then
  waiting for points, then covered) and sends each UAV to a cell, distinct regions for distinct
  UAVs (:func:`~n3dr.planning.assignment.ranked_cells`); the plan's first move takes the UAV to the
  cell's ring at its own azimuth, and the separation check samples that climb like every other
  segment.

With one ring nothing here is used: :func:`~n3dr.planning.policies.decide` keeps its one-ring rule.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from n3dr.planning.coverage import OrbitGeometry
from n3dr.planning.view_coverage import arc_coverage, arc_hold_azimuths

ARC_OPEN_FIRST = 1e-3
"""Added to the priority of a cell to photograph whose arc the UAV cannot fill (flown, or ring 0 above
the lowest altitude): ties go to cells where its images still count for the arc."""

LOWEST_TOLERANCE_M = 0.05
"""Captures within this height of the lowest altitude belong to it when the UAVs share one altitude (Δz = 0)."""


@dataclass(frozen=True)
class CellScore:
    """One (ring, region) cell: its region's f_k, a_jk and the verdicts (``covered`` includes the region's S_k ≥ τ_k)."""

    ring: int
    region: int
    seen: float | None
    arc: float | None
    covered: bool
    photographed: bool
    given_up: bool = False
    """Given up by the stall rule (:mod:`~n3dr.planning.stall`): ``covered`` without its scores saying so."""


@dataclass(frozen=True)
class RingCells:
    """Per cell (J, R) the rule's parts, and per UAV and cell (U, R, J) the planner's priority and hold.

    Attributes:
        seen: f_k of each cell's region (J, R) or None (view rule off or no captures). arc: a_jk (J, R) or None.
        covered, photographed: (J, R) bool.
        need: (U, R, J) priority, lower first (:func:`~n3dr.planning.assignment.ranked_cells`).
        holds: (U, R, J) hold azimuth (rad; NaN: the region's centre) or None.
    """

    seen: np.ndarray | None
    arc: np.ndarray | None
    covered: np.ndarray
    photographed: np.ndarray
    need: np.ndarray
    holds: np.ndarray | None
    given_up: np.ndarray | None = None
    """(J, R) bool: cells the stall rule gave up (counted in ``covered``), or None."""

    def scores(self) -> tuple[CellScore, ...]:
        j_n, r_n = self.covered.shape
        return tuple(CellScore(j, k, None if self.seen is None else float(self.seen[j, k]),
                               None if self.arc is None else float(self.arc[j, k]),
                               bool(self.covered[j, k]), bool(self.photographed[j, k]),
                               bool(self.given_up is not None and self.given_up[j, k]))
                     for j in range(j_n) for k in range(r_n))


def ring_cells(geom: OrbitGeometry, n_uavs: int, ratio_s: np.ndarray, seen: np.ndarray | None,
               captures_m: np.ndarray | None, capture_ring: np.ndarray | None, centroid_m: np.ndarray, *,
               view_min_fraction: float, view_max_gap_deg: float | tuple[float, ...], lowest: np.ndarray | None = None,
               fills_lowest: np.ndarray | None = None, given_up: np.ndarray | None = None) -> RingCells:
    """The cell rule of the module docstring.

    Args:
        ratio_s: (R,) S_k / τ_k (inf where τ_k = 0).
        seen: (R,) f_k (:func:`~n3dr.planning.view_coverage.hull_view_coverage`) or None (view rule
            off or no captures: then only S_k counts, as without rings).
        captures_m, capture_ring: (C, 3) where the images were taken and (C,) their rings (the arc rule).
        view_max_gap_deg: the arc rule's largest gap, one for every ring or (J,) one per ring
            (:func:`~n3dr.planning.policies.ring_gaps_deg`); 0 (or 0 on ring 0) turns the rule off.
        lowest: (C,) bool, the captures taken at the lowest altitude (:func:`lowest_altitude`): ring 0's
            arc counts only these; None: every ring-0 capture.
        fills_lowest: (U,) bool, the UAVs flying that altitude; for the others ring 0's cells read as
            if its arc were flown (their images there add none to it). None: every UAV.
        given_up: (J, R) bool, cells the stall rule gave up (:mod:`~n3dr.planning.stall`): covered,
            and ranked with the covered cells. None: none.
    """
    j_n, r_n = geom.n_rings, geom.regions
    ratio_s = np.asarray(ratio_s, dtype=float)
    ratio = np.broadcast_to(ratio_s, (j_n, r_n)).copy()
    if seen is not None:
        seen = np.broadcast_to(np.asarray(seen, dtype=float), (j_n, r_n)).copy()
        ratio = np.minimum(ratio, seen / view_min_fraction)
    ratio_view = ratio.copy()  # S_k and f_k, without the arc rule
    arc = holds = None
    gaps = np.broadcast_to(np.asarray(view_max_gap_deg, dtype=float), (j_n,))
    if seen is not None and gaps[0] > 0 and captures_m is not None:
        cams = np.asarray(captures_m, dtype=float).reshape(-1, 3)
        ring = np.asarray(capture_ring, dtype=int)
        groups = [ring == j for j in range(j_n)]
        if lowest is not None:
            groups[0] = groups[0] & np.asarray(lowest, dtype=bool)
        arc = np.stack([arc_coverage(cams[m], centroid_m, geom, gaps[j]) for j, m in enumerate(groups)])
        hold_jr = np.stack([arc_hold_azimuths([(cams[m], gaps[j])], centroid_m, geom) for j, m in enumerate(groups)])
        holds = np.broadcast_to(hold_jr.T[None], (n_uavs, r_n, j_n)).copy()
        ratio = np.minimum(ratio, np.where(arc >= 1.0 - 1e-9, 1.0, arc))
    covered = ratio >= 1.0
    seen_ok = np.zeros((j_n, r_n), bool) if seen is None else seen >= view_min_fraction
    photographed = seen_ok.copy()
    if arc is not None:
        photographed &= arc >= 1.0 - 1e-9

    def priority(r: np.ndarray, cov: np.ndarray, ph: np.ndarray) -> np.ndarray:
        # worst first: cells still to photograph (by ratio), then those photographed and waiting for
        # the SfM's points (flying there adds no image), then the covered ones
        return np.where(cov, 2.0 + np.minimum(r, 1e6), np.where(ph, 1.0 + ratio_s[None, :], r))

    need = np.broadcast_to(priority(ratio, covered, photographed).T[None], (n_uavs, r_n, j_n)).copy()
    if arc is not None:
        closed = np.broadcast_to((arc >= 1.0 - 1e-9).T[None], (n_uavs, r_n, j_n)).copy()  # (U, R, J)
        if fills_lowest is not None and not np.all(fills_lowest):
            above = ~np.asarray(fills_lowest, dtype=bool)
            need[above, :, 0] = priority(ratio_view[:1], ratio_view[:1] >= 1.0, seen_ok[:1])[0]
            closed[above, :, 0] = True  # their images there add nothing to ring 0's arc
        # among cells still to photograph, one whose arc the UAV can still fill comes first: while the
        # live model lags (S_k = 0 everywhere) every such cell's ratio is 0, and the shortest travel
        # kept each UAV slow-orbiting its own flown cell on stall-valve images (session 24)
        need = np.where((need < 1.0) & closed, need + ARC_OPEN_FIRST, need)
    if given_up is not None:
        given_up = np.asarray(given_up, dtype=bool).reshape(j_n, r_n)
        covered = covered | given_up
        need = np.where(given_up.T[None], np.maximum(need, 2.0), need)
    return RingCells(seen=seen, arc=arc, covered=covered, photographed=photographed, need=need, holds=holds,
                     given_up=given_up)


def lowest_altitude(geom: OrbitGeometry, uavs: list[int], captures_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(lowest (C,), fills (U,))``: the captures taken at the lowest ring-0 altitude of the UAVs
    ``uavs`` (within Δz / 2 of it, or anything lower: a UAV no longer flying may have been lower),
    and which of those UAVs fly it. Surfaces that face down are seen from there alone."""
    alt = np.array([geom.cell_altitude_m(int(u), 0) for u in uavs], dtype=float)
    low = float(alt.min())
    tol = 0.5 * geom.delta_z_m if geom.delta_z_m > 0 else LOWEST_TOLERANCE_M
    cams = np.asarray(captures_m, dtype=float).reshape(-1, 3)
    return cams[:, 2] <= low + tol, alt <= low + 1e-9


def least_flown_rings(geom: OrbitGeometry, captures_m: np.ndarray | None, capture_ring: np.ndarray | None,
                      centroid_m: np.ndarray) -> np.ndarray:
    """(R,) for each region the ring with the fewest captures in its sector (ties: the lower ring) —
    the gain policy's ring (its coverage of surface directions has no ring of its own)."""
    from n3dr.planning.coverage import azimuths, region_of_azimuth

    counts = np.zeros((geom.n_rings, geom.regions), int)
    if captures_m is not None and len(captures_m):
        cams = np.asarray(captures_m, dtype=float).reshape(-1, 3)
        reg = region_of_azimuth(azimuths(cams, centroid_m), geom.regions, geom.offset_rad)
        np.add.at(counts, (np.asarray(capture_ring, dtype=int), reg), 1)
    return np.argmin(counts, axis=0)
