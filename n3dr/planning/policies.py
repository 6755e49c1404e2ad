"""Viewpoint policies: ``static`` (the paper's baseline orbit), ``algorithm1`` (the paper), ``gain`` (ours).

All three score the regions, decide whether the object is covered and, if not, send every UAV
to a distinct region through :mod:`n3dr.planning.assignment` (safe, feasible paths):

* ``static`` — the fixed orbit: each UAV advances one region counter-clockwise per decision
  and the mission ends after ``planning.static_laps`` orbits (shared between the UAVs). Scores
  are Algorithm 1's, for display only.
* ``algorithm1`` — S_k = |C_k| (counted on the object cluster thinned to one point per
  ``planning.coverage_voxel_m`` voxel, so S_k saturates once the region is covered) and, with
  registered cameras, f_k = the seen fraction of the region's visible hull
  (:mod:`~n3dr.planning.view_coverage`); a region is covered when S_k ≥ τ_k (τ_k is
  ``mission.tau_coverage`` or, with ``"auto"``, :func:`~n3dr.planning.coverage.auto_tau` of the
  region's visible object surface and the observed density) and f_k ≥ ``view_min_fraction``;
  terminate when every region is; otherwise the UAV(s) go to the region(s) with the smallest
  min(S_k / τ_k, f_k / f_min) (ties: the shorter flight), waypoint at the region's centre on the
  orbit at the UAV's altitude, yaw ψ = atan2(y_obj − y_uav, x_obj − x_uav).
* ``gain`` — coverage is the fraction of each region's surface-direction bins with enough
  well-triangulated points (:func:`n3dr.planning.direction_coverage.direction_coverage`); terminate when
  every region reaches ``gain_terminate_fraction``; otherwise pick the assignment with the
  largest expected gain (the unmet need of the bins a region observes, bins shared between two
  UAVs' regions counted once) per metre flown.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import numpy as np

from n3dr.planning.assignment import (
    SafePlan,
    UavState,
    assign,
    current_region,
    plan_paths,
    ranked_cells,
    ranked_tuples,
    travel_m,
)
from n3dr.planning.camera_visibility import visibility_from_cameras
from n3dr.planning.coverage import (
    CoverageInput,
    OrbitGeometry,
    PreparedCloud,
    auto_tau,
    prepare_cloud,
    visibility,
    visible_area_m2,
    voxel_downsample,
)
from n3dr.planning.direction_coverage import direction_coverage, well_triangulated
from n3dr.planning.errors import PlanningError
from n3dr.planning.rings import CellScore, least_flown_rings, lowest_altitude, ring_cells
from n3dr.planning.view_coverage import (
    ViewCoverage,
    arc_coverage,
    arc_hold_azimuths,
    capture_rings,
    hull_view_coverage,
    ring_of,
)
from n3dr.planning.waypoints import Limits, Waypoint

POLICIES = ("static", "algorithm1", "gain")


@dataclass(frozen=True)
class PlannerSettings:
    """Everything the policies read, resolved from ``mission`` and ``planning`` config."""

    geom: OrbitGeometry
    limits: Limits
    tau_coverage: int | None
    """τ_coverage, or None for the automatic per-region τ (:func:`~n3dr.planning.coverage.auto_tau`)."""
    r_filter_m: float
    policy: str = "algorithm1"
    coverage_voxel_m: float | None = None
    """S_k counts one point per voxel of this size (None: every point, the paper's raw |C_k|)."""
    tau_fraction: float = 0.35
    tau_min_points: int = 20
    tau_top_regions: int = 1
    visibility_from_cameras: bool = True
    """With registered cameras in the input, S_k counts what region k's cameras saw
    (:mod:`~n3dr.planning.camera_visibility`) instead of what its orbit arc could see."""
    object_box_m: tuple[tuple[float, float, float], tuple[float, float, float]] | None = None
    """(centre, half extent) of the object's box (the orbit plan's); None: from the cloud."""
    dbscan_eps_m: float = 0.03
    dbscan_min_points: int = 10
    max_incidence_deg: float = 80.0
    normal_radius_m: float = 0.06
    normal_max_nn: int = 30
    remove_below_z_m: float | None = None
    static_laps: float = 1.0
    gain_direction_bins: int = 96
    gain_min_points_per_bin: int = 8
    gain_min_track: int = 3
    gain_min_triangulation_deg: float = 5.0
    gain_terminate_fraction: float = 0.9
    gain_travel_offset_m: float = 0.3
    view_min_fraction: float = 0.0
    """algorithm1: f_k a covered region needs (0: the view rule is off)."""
    view_min_cameras: int = 5
    view_own_cameras: int = 3
    view_max_incidence_deg: float = 55.0
    view_min_spread_deg: float = 10.0
    view_max_gap_deg: float = 0.0
    """algorithm1 with the view rule: largest gap between capture azimuths on a photographed
    region's arc, degrees (0: no arc rule; :func:`~n3dr.planning.view_coverage.arc_coverage`)."""
    view_max_ring_gap_deg: float = 0.0
    """The same for each ring's (UAV altitude's) own captures, with two or more UAVs (0: off)."""
    view_top_ring_max_gap_deg: float = 0.0
    """The gap of the top ring's arc rule on orbit plans with a top ring (0: ``view_max_gap_deg``)."""
    stall_decisions: int = 0
    """The stall rule (:mod:`~n3dr.planning.stall`): decisions a cell must be flown without progress
    before it is given up (0: off)."""
    stall_s: float = 20.0
    """The stall rule: seconds a cell must be flown without progress as well."""


def settings_from_config(config, orbit=None, *, cloud_m: np.ndarray | None = None) -> PlannerSettings:
    """:class:`PlannerSettings` from an :class:`~n3dr.config.N3drConfig`.

    The orbit (radius, ring altitudes, object box) is ``orbit`` (an
    :class:`~n3dr.planning.orbit.OrbitPlan`, e.g. a session's ``orbit.json``) or
    :func:`~n3dr.planning.orbit.plan_orbit` of the mission (with ``cloud_m`` for the object's
    box when the operator did not measure it) — the same geometry the UAVs fly.
    """
    from n3dr.planning.orbit import plan_orbit

    m, p = config.mission, config.planning
    if orbit is None:
        orbit = plan_orbit(m, cloud_m=cloud_m)
    centroid = None if m.object_centroid_m == "auto" else tuple(float(v) for v in m.object_centroid_m)
    geom = OrbitGeometry(
        center_m=(float(orbit.center_m[0]), float(orbit.center_m[1]), float(m.orbit_center_m[2])),
        radius_m=float(orbit.radius_m),
        altitude_m=float(orbit.ring_altitudes_m[0]),
        delta_z_m=m.delta_z_m,
        regions=m.regions,
        slices=p.slices,
        offset_rad=p.region_offset_rad,
        centroid_m=centroid,
        ring_altitudes_m=tuple(float(a) for a in orbit.ring_altitudes_m),
        top_ring=bool(getattr(orbit, "top_ring", False)),
    )
    box = orbit.object_box_m()
    obj_box = None if box is None else (tuple(float(v) for v in box[0]), tuple(float(v) for v in box[1]))
    limits = Limits(
        max_speed_mps=p.max_speed_mps,
        max_yaw_rate_radps=p.max_yaw_rate_radps,
        geofence_min_m=p.geofence_min_m,
        geofence_max_m=p.geofence_max_m,
        min_separation_m=p.min_separation_m,
        waypoint_spacing_rad=p.waypoint_spacing_rad,
        sample_dt_s=p.sample_dt_s,
        slow_orbit_speed_mps=p.slow_orbit_speed_mps,
        slow_orbit_fraction=p.slow_orbit_fraction,
    )
    return PlannerSettings(
        geom=geom,
        limits=limits,
        tau_coverage=None if m.tau_coverage == "auto" else int(m.tau_coverage),
        r_filter_m=m.r_filter_m,
        policy=p.policy,
        coverage_voxel_m=p.coverage_voxel_m,
        tau_fraction=p.tau_auto_fraction,
        tau_min_points=p.tau_auto_min_points,
        tau_top_regions=max(1, -(-m.regions // 4)),
        visibility_from_cameras=p.visibility_from_cameras,
        object_box_m=obj_box,
        dbscan_eps_m=p.dbscan_eps_m,
        dbscan_min_points=p.dbscan_min_points,
        max_incidence_deg=p.max_incidence_deg,
        normal_radius_m=p.normal_radius_m,
        normal_max_nn=p.normal_max_nn,
        remove_below_z_m=p.remove_below_z_m,
        static_laps=p.static_laps,
        gain_direction_bins=p.gain_direction_bins,
        gain_min_points_per_bin=p.gain_min_points_per_bin,
        gain_min_track=p.gain_min_track,
        gain_min_triangulation_deg=p.gain_min_triangulation_deg,
        gain_terminate_fraction=p.gain_terminate_fraction,
        gain_travel_offset_m=p.gain_travel_offset_m,
        view_min_fraction=p.view_min_fraction,
        view_min_cameras=p.view_min_cameras,
        view_own_cameras=p.view_own_cameras,
        view_max_incidence_deg=p.view_max_incidence_deg,
        view_min_spread_deg=p.view_min_spread_deg,
        view_max_gap_deg=p.view_max_gap_deg,
        view_max_ring_gap_deg=p.view_max_ring_gap_deg,
        view_top_ring_max_gap_deg=p.view_top_ring_max_gap_deg,
        stall_decisions=p.stall_decisions,
        stall_s=p.stall_s,
    )


def ring_gaps_deg(geom: OrbitGeometry, settings: PlannerSettings) -> tuple[float, ...]:
    """(J,) the arc rule's largest gap on each ring: ``view_max_gap_deg``, the top ring's
    ``view_top_ring_max_gap_deg`` where the plan has one and it is set (its images see the top face
    from above: the side rings see the rest, session 29)."""
    gaps = [float(settings.view_max_gap_deg)] * geom.n_rings
    if geom.top_ring and geom.n_rings > 1 and settings.view_max_gap_deg > 0 and settings.view_top_ring_max_gap_deg > 0:
        gaps[-1] = float(settings.view_top_ring_max_gap_deg)
    return tuple(gaps)


@dataclass(frozen=True)
class RegionScore:
    """One region: its score (S_k for static/algorithm1, covered fraction for gain), |C_k| and centre."""

    index: int
    score: float
    points: int
    center_m: tuple[float, float, float]
    tau: float | None = None
    """This region's threshold (τ_k; None for the gain policy)."""
    seen: float | None = None
    """f_k, the seen fraction of the region's visible hull (None: no cameras or the view rule off)."""
    covered: bool = False
    """The policy's verdict for this region (algorithm1: S_k ≥ τ_k and f_k ≥ f_min)."""
    photographed: bool = False
    """f_k ≥ f_min and a_k = 1: the region's hull has been photographed, its arc without holes
    (it may still wait for the SfM's points)."""
    arc: float | None = None
    """a_k, the fraction of the region's arc within half ``view_max_gap_deg`` of a capture azimuth
    (None: the view rule or the arc rule off)."""
    given_up: bool = False
    """Given up by the stall rule (:mod:`~n3dr.planning.stall`; with rings: one of its cells): counted
    as covered without its scores saying so."""


@dataclass(frozen=True)
class UavPlan:
    """Where one UAV goes: the region, its goal pose, the go-to path and the slow orbit that follows."""

    uav: int
    region: int
    position_m: tuple[float, float, float]
    yaw_rad: float
    path: tuple[Waypoint, ...]
    slow_orbit: tuple[Waypoint, ...]
    length_m: float
    duration_s: float
    ring: int = 0
    """The ring of the orbit plan the UAV flies to (``position_m`` is at its altitude, Δz included)."""


@dataclass(frozen=True)
class CoverageDecision:
    """The outcome of one coverage update (``threshold``: τ_coverage, or the gain policy's fraction)."""

    policy: str
    regions: tuple[RegionScore, ...]
    terminate: bool
    plans: tuple[UavPlan, ...]
    centroid_m: tuple[float, float, float]
    counts: dict[str, int] = field(default_factory=dict)
    min_separation_m: float | None = None
    iteration: int | None = None
    threshold: float | None = None
    cells: tuple[CellScore, ...] = ()
    """With an orbit plan of several rings: every (ring, region) cell (:mod:`~n3dr.planning.rings`)."""
    n_rings: int = 1

    def to_json(self) -> dict:
        """The ``n3dr plan --json`` object (rounded so that output is stable)."""
        return {
            "regions": [
                {"index": r.index, "score": round(float(r.score), 6) if self.policy == "gain" else int(r.score), "center": [round(v, 6) for v in r.center_m]}
                for r in self.regions
            ],
            "terminate": bool(self.terminate),
            "waypoints": [
                {"uav": p.uav, "region": p.region, "position": [round(v, 6) for v in p.position_m], "yaw_rad": round(p.yaw_rad, 6),
                 **({"ring": p.ring} if self.n_rings > 1 else {})}
                for p in self.plans
            ],
        }

    def to_record(self) -> dict:
        """A ``coverage.jsonl`` line: the JSON object plus policy, τ, centroid, counts, separation."""
        rec = self.to_json()
        rec.update(
            policy=self.policy,
            tau=self.threshold,
            iteration=self.iteration,
            centroid_m=[round(v, 6) for v in self.centroid_m],
            points=[r.points for r in self.regions],
            taus=None if self.policy == "gain" else [int(r.tau) for r in self.regions if r.tau is not None],
            seen=None if all(r.seen is None for r in self.regions) else [None if r.seen is None else round(r.seen, 4) for r in self.regions],
            covered=[bool(r.covered) for r in self.regions],
            given_up=[bool(r.given_up) for r in self.regions],
            photographed=[bool(r.photographed) for r in self.regions],
            arc=None if all(r.arc is None for r in self.regions) else [None if r.arc is None else round(r.arc, 4) for r in self.regions],
            counts=dict(self.counts),
            min_separation_m=None if self.min_separation_m is None or not np.isfinite(self.min_separation_m) else round(self.min_separation_m, 4),
        )
        if self.n_rings > 1:
            rec["cells"] = [{"ring": c.ring, "region": c.region, "seen": None if c.seen is None else round(c.seen, 4),
                             "arc": None if c.arc is None else round(c.arc, 4), "covered": c.covered,
                             "photographed": c.photographed, "given_up": c.given_up} for c in self.cells]
        return rec


def _prepare(inp: CoverageInput, s: PlannerSettings) -> PreparedCloud:
    return prepare_cloud(
        inp,
        s.geom,
        r_filter_m=s.r_filter_m,
        dbscan_eps_m=s.dbscan_eps_m,
        dbscan_min_points=s.dbscan_min_points,
        normal_radius_m=s.normal_radius_m,
        normal_max_nn=s.normal_max_nn,
        remove_below_z_m=s.remove_below_z_m,
        object_box_m=None if s.object_box_m is None else (np.asarray(s.object_box_m[0]), np.asarray(s.object_box_m[1])),
    )


def region_scores(prep: PreparedCloud, settings: PlannerSettings,
                  camera_centers_m: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, dict[str, int]]:
    """S_k and τ_k of every region: ``(S (R,) int, τ (R,) int, stats)``.

    S_k = |C_k| of the object cluster thinned to one point per ``coverage_voxel_m`` voxel
    (every point when None); with ``camera_centers_m`` (the registered cameras) and
    ``visibility_from_cameras``, C_k holds the points region k's own cameras faced
    (:func:`~n3dr.planning.camera_visibility.visibility_from_cameras`), else those facing its
    orbit arc (:func:`~n3dr.planning.coverage.visibility`). τ_k = ``tau_coverage``, or with auto
    :func:`~n3dr.planning.coverage.auto_tau` on the regions' visible areas of the object's box
    (the orbit plan's size, else the cluster's extent, placed at C_obj). ``stats``: the number of
    voxels and, with auto, the reference density ρ_ref (points per m², rounded).
    """
    g = settings.geom
    p, n = prep.points_m, prep.normals
    if settings.coverage_voxel_m:
        p, n = voxel_downsample(p, n, settings.coverage_voxel_m)
    cams = None if camera_centers_m is None else np.asarray(camera_centers_m, dtype=float).reshape(-1, 3)
    use_cams = bool(settings.visibility_from_cameras and cams is not None and len(cams))
    if use_cams:
        vis = visibility_from_cameras(p, n, prep.centroid_m, g, cams, settings.max_incidence_deg)
    else:
        vis = visibility(p, n, prep.centroid_m, g, settings.max_incidence_deg)
    S = vis.sum(axis=1).astype(int)
    stats = {"voxels": int(len(p)), "camera_visibility": int(use_cams)}
    if settings.tau_coverage is not None:
        return S, np.full(g.regions, int(settings.tau_coverage)), stats
    c = prep.centroid_m
    areas = visible_area_m2(c, _box_half(prep, settings), c, g, settings.max_incidence_deg)
    tau, rho = auto_tau(S, areas, fraction=settings.tau_fraction, min_points=settings.tau_min_points, top=settings.tau_top_regions)
    stats["rho_ref_per_m2"] = int(round(rho))
    return S, tau, stats


def view_scores(prep: PreparedCloud, settings: PlannerSettings, inp: CoverageInput) -> ViewCoverage | None:
    """f_k of every region (:func:`~n3dr.planning.view_coverage.hull_view_coverage`) on the object's
    box about C_obj (the orbit plan's size, else the cluster's extent, as for the automatic τ), from
    the capture positions of ``inp`` when given, else its registered cameras; None without either
    or with ``view_min_fraction`` = 0."""
    cams = _view_cameras(inp)
    if settings.view_min_fraction <= 0 or cams is None or not len(cams):
        return None
    c = prep.centroid_m
    return hull_view_coverage(c, _box_half(prep, settings), c, settings.geom, cams,
                              max_incidence_deg=settings.view_max_incidence_deg,
                              min_cameras=settings.view_min_cameras, own_cameras=settings.view_own_cameras,
                              min_spread_deg=settings.view_min_spread_deg)


def _hole(arc: np.ndarray) -> np.ndarray:
    """a_k as a coverage ratio: 1 once the arc has no hole (a_k = 1 up to rounding)."""
    return np.where(arc >= 1.0 - 1e-9, 1.0, arc)


def _arc_rule(inp: CoverageInput, centroid_m: np.ndarray, settings: PlannerSettings,
              states: list[UavState]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The arc rule (:mod:`~n3dr.planning.view_coverage`): ``(a_k (R,), that of every capture (R,),
    that of each UAV ring (U, R), where each UAV holds in each region (U, R) azimuth rad, NaN: the
    region's centre)``.

    a_k is the smaller of the arc coverage of every capture (gap ``view_max_gap_deg``) and of each
    ring's captures (gap ``view_max_ring_gap_deg``; a ring is a UAV's altitude, a capture belongs
    to the UAV that took it, ``inp.capture_uavs``, else to a ring by its height,
    :func:`~n3dr.planning.view_coverage.ring_of`); with one UAV or the ring gap 0 only the first
    counts."""
    g = settings.geom
    cams = _view_cameras(inp)
    arc = arc_coverage(cams, centroid_m, g, settings.view_max_gap_deg)
    u = len(states)
    ring_arc = np.ones((u, g.regions))
    groups: list[list[tuple[np.ndarray, float]]] = [[(cams, settings.view_max_gap_deg)] for _ in range(u)]
    if u > 1 and settings.view_max_ring_gap_deg > 0:
        uavs = _view_uavs(inp, len(cams))
        if uavs is not None:  # by the UAV that took it; captures of a UAV no longer flying: no ring
            index = {st.uav: i for i, st in enumerate(states)}
            ring = np.array([index.get(int(v), -1) for v in uavs], dtype=int)
        else:
            ring = ring_of(cams, [g.uav_altitude_m(st.uav) for st in states])
        for i in range(u):
            ring_arc[i] = arc_coverage(cams[ring == i], centroid_m, g, settings.view_max_ring_gap_deg)
            groups[i].append((cams[ring == i], settings.view_max_ring_gap_deg))
    holds = np.stack([arc_hold_azimuths(grp, centroid_m, g) for grp in groups])
    return np.minimum(arc, ring_arc.min(axis=0)), arc, ring_arc, holds


def _view_uavs(inp: CoverageInput, n: int) -> np.ndarray | None:
    """(n,) the UAV of each of :func:`_view_cameras`'s positions when the input says (capture positions only)."""
    if inp.capture_centers_m is None or inp.capture_uavs is None or len(inp.capture_uavs) != n:
        return None
    return np.asarray(inp.capture_uavs, dtype=int)


def _view_cameras(inp: CoverageInput) -> np.ndarray | None:
    """(C, 3) where the images were taken (capture positions, else the registered cameras), or None."""
    src = inp.capture_centers_m if inp.capture_centers_m is not None else inp.camera_centers_m
    return None if src is None else np.asarray(src, dtype=float).reshape(-1, 3)


def _box_half(prep: PreparedCloud, settings: PlannerSettings) -> np.ndarray:
    """Half extent (3,) of the object's box: the orbit plan's, else the cluster's 98th percentile about C_obj."""
    if settings.object_box_m is not None:
        return np.asarray(settings.object_box_m[1], dtype=float)
    if len(prep.points_m):
        return np.maximum(np.percentile(np.abs(prep.points_m - prep.centroid_m), 98, axis=0), 0.01)
    return np.full(3, 0.05)


def _plans(safe: SafePlan, states: list[UavState]) -> tuple[UavPlan, ...]:
    out = []
    rings = safe.rings or (0,) * len(states)
    for st, k, tr, slow, j in zip(states, safe.regions, safe.trajectories, safe.slow_orbits, rings, strict=True):
        g = tr.goal
        out.append(UavPlan(st.uav, int(k), g.position_m, g.yaw_rad, tr.waypoints, slow, tr.length_m, tr.duration_s, int(j)))
    return tuple(out)


def decide(
    inp: CoverageInput,
    states: list[UavState],
    settings: PlannerSettings,
    *,
    policy: str | None = None,
    static_steps_done: int = 0,
    given_up: frozenset[tuple[int, int]] = frozenset(),
) -> CoverageDecision:
    """One coverage update → :class:`CoverageDecision`. Pure and deterministic.

    Args:
        inp: the cloud (and optionally camera centres).
        states: the UAVs now (1 or more, distinct ``uav`` indices).
        settings: resolved config.
        policy: overrides ``settings.policy``.
        static_steps_done: decisions already taken by the static policy (its lap counter).
        given_up: (region, ring) cells the stall rule gave up (:mod:`~n3dr.planning.stall`; ring 0
            with one ring and for the gain policy): algorithm1 and gain count them as covered and
            send no UAV there; the static policy ignores them.
    """
    policy = policy or settings.policy
    if policy not in POLICIES:
        raise PlanningError(f"unknown policy {policy!r}", hint=f"one of {', '.join(POLICIES)}")
    if policy == "static":
        given_up = frozenset()  # the fixed orbit flies its laps whatever the scores
    g = settings.geom
    if not states:
        raise PlanningError("no UAV states given")
    for st in states:
        if st.uav < 0 or not (np.isfinite(st.position_m).all() and np.isfinite(st.yaw_rad)) or len(st.position_m) != 3:
            raise PlanningError(f"UAV {st.uav}: position {st.position_m} / yaw {st.yaw_rad} is not a finite pose with index >= 0")
    if len({s.uav for s in states}) != len(states):
        raise PlanningError("two UAV states share one index")
    if len(states) > g.regions:
        raise PlanningError(f"{len(states)} UAVs need at least {len(states)} regions, got {g.regions}")
    states = sorted(states, key=lambda s: s.uav)
    prep = _prepare(inp, settings)
    c = prep.centroid_m
    # (J, R) the cells the stall rule gave up; without cells (one ring, gain) ring 0 stands for the region
    gone = np.array([[(k, j) in given_up for k in range(g.regions)] for j in range(g.n_rings)])
    points, taus, stats = region_scores(prep, settings, inp.camera_centers_m)
    centers = [tuple(float(v) for v in g.orbit_point(float(g.region_center_azimuth(k)), g.altitude_m)) for k in range(g.regions)]

    holds = None  # algorithm1's arc rule: where each UAV holds in each region (each cell with rings)
    cells = None  # with several rings: the (ring, region) cells (n3dr.planning.rings)
    if policy == "gain":
        good = well_triangulated(
            prep.points_m,
            prep.normals,
            inp.camera_centers_m,
            max_incidence_deg=settings.max_incidence_deg,
            min_track=settings.gain_min_track,
            min_triangulation_deg=settings.gain_min_triangulation_deg,
        )
        cov = direction_coverage(
            prep, g, good, n_bins=settings.gain_direction_bins, min_points_per_bin=settings.gain_min_points_per_bin, max_incidence_deg=settings.max_incidence_deg
        )
        scores = cov.fraction
        covered = (scores >= settings.gain_terminate_fraction) | gone[0]
        terminate = bool(covered.all())
        seen, photographed, arc = None, np.zeros(g.regions, bool), None
    elif g.n_rings > 1:  # the arc rule per (ring, region) cell
        scores = points.astype(float)
        cams = _view_cameras(inp)
        cam_rings = None if cams is None else capture_rings(cams, g, _view_uavs(inp, len(cams)))
        view = view_scores(prep, settings, inp)
        seen = None if view is None else view.fraction
        ratio_s = np.where(taus > 0, points / np.maximum(taus, 1), np.inf)
        lowest, fills = (None, None) if cams is None else lowest_altitude(g, [st.uav for st in states], cams)
        cells = ring_cells(g, len(states), ratio_s, seen, cams, cam_rings, c,
                           view_min_fraction=settings.view_min_fraction, view_max_gap_deg=ring_gaps_deg(g, settings),
                           lowest=lowest, fills_lowest=fills, given_up=gone)
        covered, photographed = cells.covered.all(axis=0), cells.photographed.all(axis=0)
        arc = None if cells.arc is None else cells.arc.min(axis=0)
        terminate = bool(covered.all())
        need, holds = cells.need, cells.holds
    else:
        scores = points.astype(float)
        view = view_scores(prep, settings, inp)
        seen = None if view is None else view.fraction
        ratio_s = np.where(taus > 0, points / np.maximum(taus, 1), np.inf)  # 1 = just covered
        ratio = ratio_s if seen is None else np.minimum(ratio_s, seen / settings.view_min_fraction)
        arc = None
        if seen is not None and settings.view_max_gap_deg > 0:  # even arc sampling, no holes
            arc, pooled_arc, ring_arc, holds = _arc_rule(inp, c, settings, states)
        # per UAV: how far region k is from photographed by what that UAV can add (U, R)
        ratio_u = np.broadcast_to(ratio, (len(states), g.regions))
        if arc is not None:
            ratio_u = np.minimum(ratio_u, np.minimum(_hole(pooled_arc)[None, :], _hole(ring_arc)))
            ratio = np.minimum(ratio, _hole(arc))
        covered = (ratio >= 1.0) | gone[0]
        photographed = np.zeros(g.regions, bool) if seen is None else seen >= settings.view_min_fraction
        if arc is not None:
            photographed &= arc >= 1.0 - 1e-9
        terminate = bool(covered.all())
        # worst first: regions still to photograph (by ratio, for the UAV that can fill them), then
        # those photographed and waiting for the SfM's points (flying there adds no image), then the
        # covered ones
        need = np.where(covered, 2.0 + np.minimum(ratio, 1e6), np.where(photographed, 1.0 + ratio_s, ratio_u))

    safe: SafePlan | None = None
    if policy == "static":
        terminate = static_steps_done >= int(np.ceil(settings.static_laps * g.regions / len(states)))
        if not terminate:
            target = tuple((current_region(s, g) + 1) % g.regions for s in states)
            safe = plan_paths(states, target, g, c, settings.limits) if len(set(target)) == len(target) else None
            if safe is None:  # fall back to any safe assignment of distinct regions, nearest first
                safe = assign(states, ranked_tuples(np.zeros(g.regions), states, g), g, c, settings.limits)
    elif not terminate:
        if policy == "algorithm1":
            candidates: list = (ranked_cells(np.round(need, 9), states, g) if cells is not None
                                else ranked_tuples(np.round(need, 9), states, g))
        else:
            observable = np.where(gone[0][:, None], False, cov.observable)  # given-up regions promise no gain
            candidates = _gain_candidates(observable, cov.deficit, states, g, settings.gain_travel_offset_m)
            if g.n_rings > 1:  # gain has no rings of its own: each region on its least flown ring
                cams = _view_cameras(inp)
                cam_rings = None if cams is None else capture_rings(cams, g, _view_uavs(inp, len(cams)))
                ring = least_flown_rings(g, cams, cam_rings, c)
                candidates = [tuple((k, int(ring[k])) for k in t) for t in candidates]
        safe = assign(states, candidates, g, c, settings.limits, holds=holds)

    is_gain = policy == "gain"
    regions = tuple(RegionScore(k, float(scores[k]), int(points[k]), centers[k], None if is_gain else float(taus[k]),
                                None if seen is None else float(seen[k]), bool(covered[k]), bool(photographed[k]),
                                None if arc is None else float(arc[k]),
                                bool(gone[:, k].any()))
                    for k in range(g.regions))
    return CoverageDecision(
        policy=policy,
        regions=regions,
        terminate=terminate,
        plans=_plans(safe, states) if safe is not None else (),
        centroid_m=tuple(float(v) for v in c),
        counts={**prep.counts, **stats},
        min_separation_m=safe.min_separation_m if safe is not None else None,
        iteration=inp.iteration,
        threshold=float(settings.gain_terminate_fraction) if is_gain else (
            None if settings.tau_coverage is None else float(settings.tau_coverage)),
        cells=() if cells is None else cells.scores(),
        n_rings=g.n_rings,
    )


def _gain_candidates(observable: np.ndarray, deficit: np.ndarray, states: list[UavState], g: OrbitGeometry, offset_m: float) -> list[tuple[int, ...]]:
    """Region tuples sorted by expected gain per metre (bins seen by two chosen regions count once)."""
    trav = np.array([[travel_m(s, k, g) for k in range(g.regions)] for s in states])
    scored = []
    for t in itertools.permutations(range(g.regions), len(states)):
        seen = np.zeros(observable.shape[1], dtype=bool)
        util = 0.0
        for i, k in enumerate(t):
            new = observable[k] & ~seen
            util += float(deficit[new].sum()) / (trav[i, k] + offset_m)
            seen |= observable[k]
        scored.append((-round(util, 9), round(float(trav[np.arange(len(t)), list(t)].sum()), 9), t))
    scored.sort()
    return [t for _, _, t in scored]


def opposing_starts(geom: OrbitGeometry, n_uavs: int, first_azimuth_rad: float | None = None) -> list[UavState]:
    """Opposing start poses on the orbit: UAV i at azimuth a0 + 2π·i/n, at its altitude, facing the centre.

    ``a0`` defaults to the centre of region 0's opposite side (π + half a sector) for UAV 0.
    """
    a0 = float(geom.region_center_azimuth(0)) + np.pi if first_azimuth_rad is None else first_azimuth_rad
    out = []
    for i in range(n_uavs):
        a = a0 + 2.0 * np.pi * i / n_uavs
        p = geom.orbit_point(a, geom.uav_altitude_m(i))
        yaw = float(np.arctan2(geom.center_m[1] - p[1], geom.center_m[0] - p[0]))
        out.append(UavState(i, (float(p[0]), float(p[1]), float(p[2])), yaw))
    return out
