"""The mission daemon: the paper's closed loop (Fig. 2) in one asyncio process, one TaskGroup.

Per UAV four tasks: the **pilot** (:class:`~n3dr.mission.pilot.Pilot`, the state machine over its
``UavLink``), the **pose feed** (telemetry → pose history, section triggers, battery/crash/link
watch, the planner's UAV state, telemetry.jsonl at a reduced rate), the **image stream** (CPX →
bounded queue) and the **recorder** (capture rule → session → SfM). Beside them: the SfM feed
(``SfmPipeline.submit`` for every stored image), the merge task (each merge's cloud → the
planner's one-slot queue, latest wins), the planner task (``CoverageManager.decide_now`` → go-to
plans for the pilots, yaw locked on the object), the watchdog (budget, time limit, all landed) and
the status task. Queues: telemetry drop-oldest (``UavLink``), camera frames bounded with counted,
journaled drops, stored frames and clouds bounded by the image budget / one slot.

The mission ends when the planner reports every region covered (dynamic policies), the static
orbit is flown, the image budget is used, the time limit passes or no UAV is left flying; then
every UAV returns to its start spot and lands. Ctrl-C (``interrupt``) lands every UAV where it is;
a second one sends an emergency stop to all. An exception in any task cancels the TaskGroup and
every pilot lands on its way out.
"""

from __future__ import annotations

import asyncio
import contextlib
import inspect
import math
import sys
import time
from collections import deque
from dataclasses import replace
from pathlib import Path
from typing import Any

from n3dr.config import N3drConfig
from n3dr.link.aideck import ImageStream
from n3dr.link.crazyflie import SUPERVISOR_IS_CRASHED, SUPERVISOR_IS_TUMBLED, UavLink
from n3dr.link.hub import PoseHistory
from n3dr.mission.geometry import (
    as_points,
    cloud_extent_xy,
    section_of,
    start_azimuth,
    static_spacing_rad,
)
from n3dr.mission.pilot import CAPTURING, Pilot, PilotSettings, PilotState
from n3dr.mission.recorder import FrameRecorder, StoredFrame, cancel_requested
from n3dr.mission.results import COMPLETED, MissionResult, UavView
from n3dr.mission.strategies import DynamicScan, StaticOrbit
from n3dr.session import JsonlWriter, Session

if sys.version_info >= (3, 11):
    from asyncio import TaskGroup
else:  # pragma: no cover
    from taskgroup import TaskGroup

RING_CHANGE_TOLERANCE_M = 0.05
"""Dynamic policies with several rings: frames farther than this below or above the set-point are
taken on the way to another ring and skipped (``FrameRecorder.ring_change_tolerance_m``)."""


class MissionDaemon:
    """Compose links, streams, SfM and the coverage manager; see the module docstring."""

    def __init__(self, config: N3drConfig, session: Session, *, cache_dir: Path, status: Any | None = None) -> None:
        from n3dr.planning.orbit import plan_orbit, ring_turns
        from n3dr.planning.policies import settings_from_config

        self.config = config
        self.session = session
        self.cache_dir = cache_dir
        m, f = config.mission, config.mission.flight
        self.m, self.f = m, f
        self.policy = config.planning.policy
        self.orbit = plan_orbit(m)
        self.settings = settings_from_config(config, self.orbit)
        self.geom = self.settings.geom
        c = self.orbit.center_m
        self.center_m = (float(c[0]), float(c[1]), float(c[2]))
        self.uavs = m.active_uavs
        n = len(self.uavs)
        self.links = [UavLink(u.uri, cache_dir=cache_dir, command_timeout_s=m.command_timeout_s) for u in self.uavs]
        self.streams = [ImageStream(u.aideck_host, u.aideck_port, bayer=m.camera.mode == "rgb", reader=f.camera_reader)
                        for u in self.uavs]
        self.histories = [PoseHistory() for _ in self.uavs]
        self.views = [UavView(u.name) for u in self.uavs]
        p = config.planning
        self.pilots: list[Pilot] = []
        for i, u in enumerate(self.uavs):
            st = PilotSettings(
                altitude_m=self.orbit.altitude_m(i, 0), center_m=self.center_m, radius_m=float(self.orbit.radius_m),
                start_azimuth_rad=start_azimuth(u.start_position_m, self.center_m, i), start_m=tuple(u.start_position_m),
                fence_lo_m=tuple(p.geofence_min_m), fence_hi_m=tuple(p.geofence_max_m), max_speed_mps=p.max_speed_mps,
                max_yaw_rate_radps=p.max_yaw_rate_radps, takeoff_duration_s=m.takeoff_duration_s,
                land_duration_s=f.land_duration_s, settle_s=f.settle_s, bootstrap_offset_m=f.bootstrap_offset_m,
                telemetry_period_ms=f.telemetry_period_ms, estimator_max_var_m2=f.estimator_max_var_m2,
                estimator_timeout_s=f.preflight_timeout_s,
            )
            self.pilots.append(Pilot(i, u.name, self.links[i], st, session, preflight=self._preflight,
                                     capture=self._capture, on_state=self._on_state))
        if self.policy == "static":
            turns = ring_turns(self.orbit, n)
            spacing = (static_spacing_rad(n, sum(turns), f.static_revolutions, m.image_budget)
                       if f.static_capture_spacing_deg == "auto" else math.radians(float(f.static_capture_spacing_deg)))
            self.strategy: Any = StaticOrbit(self.orbit, speed_mps=f.static_speed_mps, revolutions=f.static_revolutions,
                                             journal=session, ring_turns=turns)
        else:
            spacing = math.radians(f.capture_spacing_deg)
            self.strategy = DynamicScan(self.geom, self.settings.limits, self._centroid(), n, journal=session)
        self.spacing_rad = spacing
        self._last_image_min = -(-config.sfm.min_merge_images // n)
        """Images pending for a UAV's closed section to merge: ``sfm.min_merge_images`` counts every UAV's
        images at a joint crossing (the static orbit), one UAV's section holds about 1/n of them."""
        self.recorder = FrameRecorder(
            session, n_uavs=n, camera=m.camera.intrinsics(), mount_pitch_down_rad=m.camera.mount_pitch_down_rad,
            source=m.positioning, image_budget=m.image_budget, queue_size=f.image_queue_size, spacing_rad=spacing,
            radius_m=float(self.orbit.radius_m), section_of=self.section_of, on_stored=self._on_stored,
            capture_latency_s=m.camera.capture_latency_s, center_m=tuple(float(v) for v in self.geom.center_m),
            covered=None if self.policy == "static" or f.capture_in_covered_regions else self._in_covered_region,
            novel_only=self.policy != "static" and f.capture_novel_only, on_run_end=self._on_run_end,
            ring_change_tolerance_m=RING_CHANGE_TOLERANCE_M if self.policy != "static" and self.orbit.n_rings > 1 else None,
        )
        self._run_ended: set[int] = set()
        """UAVs whose run of new images ended (``FrameRecorder.on_run_end``), merged once their last
        stored image is submitted."""
        self._submitting = False
        self.covered_cells: frozenset[tuple[int, int]] = frozenset()
        """(region, ring) cells not to capture in: the latest decision has them covered or photographed
        (f ≥ f_min); with one ring every cell is (region, 0)."""
        self.capture_positions: list[tuple[float, float, float]] = []
        self.capture_uavs: list[int] = []
        """The UAV of each capture position (the arc rule's rings)."""
        """Where every stored image was taken: the planner's view rule counts these, not the SfM's registrations."""
        self._stored: asyncio.Queue[StoredFrame] = asyncio.Queue(maxsize=m.image_budget + 8)
        self._clouds: asyncio.Queue[tuple[Any, float]] = asyncio.Queue(maxsize=1)
        self.outcome: str | None = None
        self.outcome_reason = ""
        self.stopping = False
        self.interrupts = 0
        self.t0 = time.monotonic()
        self.sfm: Any = None
        self.manager: Any = None
        self.merges: list[dict[str, Any]] = []
        self.sfm_not_submitted = 0
        """Stored images still waiting for SfM when the mission ended (live SfM behind the camera)."""
        self.decisions: list[dict[str, Any]] = []
        self.loop_latencies_s: list[float] = []
        self.plans_kept = 0
        """Decisions whose plan for a UAV was the one it flew already (not re-sent: ``DynamicScan.set_plan``)."""
        self._sent_at_reg: dict[int, int] = {}
        """Registered images of the live model when each UAV's current plan was sent."""
        self.last_decision: Any = None
        self.events: list[tuple[int, str]] = []
        self.n_events = 0
        self.status = status
        self._telemetry = JsonlWriter(session.path / "telemetry.jsonl", fsync=False)
        self.cloud_extent: tuple[tuple[float, float], tuple[float, float]] | None = None
        self.mocap: Any = None
        if m.positioning == "optitrack":
            from n3dr.errors import ConfigError
            from n3dr.mission.mocap import MocapFeed

            if not m.mocap_host:
                raise ConfigError("optitrack positioning needs mission.mocap_host (Motive's address)")
            self.mocap = MocapFeed(m.mocap_host, [u.mocap_name or u.name for u in self.uavs], command_port=f.mocap_command_port,
                                   interface_ip=f.mocap_interface_ip)

    # ------------------------------------------------------------------ helpers
    def _centroid(self) -> tuple[float, float, float]:
        g = self.geom
        return tuple(g.centroid_m) if g.centroid_m is not None else self.center_m  # type: ignore[return-value]

    def section_of(self, position_m: tuple[float, float, float]) -> int:
        """A frame's section: the planner's slice holding it (azimuth about the orbit centre; a region
        is a whole number of slices, so a UAV slow-orbiting inside its region still leaves sections)."""
        return section_of(position_m, self.geom.center_m, self.geom.effective_slices, self.geom.offset_rad)

    def region_of(self, position_m: tuple[float, float, float]) -> int:
        return section_of(position_m, self.geom.center_m, self.geom.regions, self.geom.offset_rad)

    def ring_of(self, position_m: tuple[float, float, float]) -> int:
        """The ring of the orbit plan nearest a position's height (any UAV's Δz; 0 with one ring)."""
        g = self.geom
        if g.n_rings == 1:
            return 0
        return min(range(g.n_rings), key=lambda j: min(abs(position_m[2] - g.cell_altitude_m(i, j)) for i in range(len(self.uavs))))

    def _in_covered_region(self, position_m: tuple[float, float, float]) -> bool:
        """Skip a scan frame here (``mission.flight.capture_in_covered_regions`` off): its region is covered
        — unless no UAV stored an image for 3 s (every UAV waiting in a covered region: without new
        images no merge, so no new plan, would come)."""
        if not self.covered_cells or (self.region_of(position_m), self.ring_of(position_m)) not in self.covered_cells:
            return False
        return not self.recorder.stalled()

    def event(self, text: str) -> None:
        """A line for the dashboard's event log (the journal has the full record)."""
        self.n_events += 1
        self.events.append((self.n_events, f"{time.monotonic() - self.t0:6.1f}s {text}"))
        del self.events[:-200]

    def elapsed_s(self) -> float:
        return time.monotonic() - self.t0

    def finish(self, outcome: str, reason: str) -> None:
        """End the mission: every flying UAV returns and lands (first call wins)."""
        if self.outcome is not None:
            return
        self.outcome, self.outcome_reason = outcome, reason
        self.session.journal_event("mission_end", outcome=outcome, reason=reason, elapsed_s=round(self.elapsed_s(), 2))
        self.event(f"mission end: {outcome} ({reason})")
        for p in self.pilots:
            p.request_return(reason)

    def interrupt(self) -> None:
        """Ctrl-C: first → every UAV lands where it is; second → emergency stop of all."""
        self.interrupts += 1
        if self.interrupts == 1:
            if self.outcome is None:
                self.outcome, self.outcome_reason = "interrupted", "interrupted by the operator (Ctrl-C)"
                self.session.journal_event("mission_end", outcome="interrupted", reason=self.outcome_reason,
                                           elapsed_s=round(self.elapsed_s(), 2))
            self.event("Ctrl-C: landing every UAV (Ctrl-C again: emergency stop)")
            for p in self.pilots:
                p.request_abort("interrupted by the operator")
        else:
            self.session.journal_event("fault", kind="emergency_stop", reason="second Ctrl-C")
            self.event("second Ctrl-C: emergency stop of every UAV")
            for lk in self.links:
                if lk._cf is not None:
                    asyncio.ensure_future(_quiet(lk.emergency_stop()))

    # ------------------------------------------------------------------ pilot callbacks
    def _on_state(self, pilot: Pilot, old: PilotState, new: PilotState) -> None:
        v = self.views[pilot.index]
        v.state, v.reason = new.value, pilot.reason
        self.event(f"{pilot.name}: {old.value} → {new.value}" + (f" ({pilot.reason})" if pilot.reason else ""))
        if new != PilotState.SCAN and self.manager is not None:
            self.manager.remove_uav(pilot.index)
        if new == PilotState.SCAN and self.sfm is not None:  # the bootstrap images: a first model now
            asyncio.ensure_future(_quiet(self.sfm.merge_now("bootstrap")))
        if new in (PilotState.LOST, PilotState.CRASHED, PilotState.GROUNDED):
            self.session.journal_event("fault", uav=pilot.index, kind=new.value, reason=pilot.reason)

    async def _capture(self, pilot: Pilot, kind: str) -> bool:
        fut = self.recorder.request(pilot.index, kind)
        try:
            return await asyncio.wait_for(fut, 3.0)
        except asyncio.TimeoutError:
            self.session.journal_event("capture_missed", uav=pilot.index, kind=kind, reason="no frame within 3 s")
            return False

    async def _preflight(self, pilot: Pilot) -> str | None:
        """Estimator converged, battery above the take-off threshold, camera streams and sees something."""
        f, lk, i = self.f, pilot.link, pilot.index
        t_end = time.monotonic() + f.preflight_timeout_s
        t_start = time.monotonic()
        while True:
            t = lk.latest
            cam = self.recorder.counts[i]
            var_ok = t is not None and t.var_max_m2 is not None and t.var_max_m2 < f.estimator_max_var_m2
            frame_ok = cam.t_last_frame_mono is not None and cam.t_last_frame_mono >= t_start
            if var_ok and frame_ok and t is not None and t.vbat_v is not None:
                break
            if time.monotonic() > t_end:
                if t is None:
                    return f"no telemetry within {f.preflight_timeout_s:.0f} s"
                if not var_ok:
                    return f"estimator not converged (position variance {t.var_max_m2} m² ≥ {f.estimator_max_var_m2} m²)"
                if not frame_ok:
                    return f"camera: no image from {self.uavs[i].aideck_host}:{self.uavs[i].aideck_port} within {f.preflight_timeout_s:.0f} s"
                return "no battery reading"
            await pilot.wait(0.1)
        if t.supervisor_info is not None and t.supervisor_info & (SUPERVISOR_IS_CRASHED | SUPERVISOR_IS_TUMBLED):
            return "supervisor reports crashed or tumbled"
        if self.mocap is not None:
            b = self.mocap.bodies[i]
            if b.rate_hz < f.mocap_min_rate_hz:
                return (f"OptiTrack: rigid body {b.name!r} forwarded at {b.rate_hz:.0f} Hz < {f.mocap_min_rate_hz:.0f} Hz"
                        if b.latest is not None else f"OptiTrack: rigid body {b.name!r} not in the stream")
        if t.vbat_v < f.takeoff_min_battery_v:
            return f"battery {t.vbat_v:.2f} V below the take-off threshold {f.takeoff_min_battery_v:.2f} V"
        if cam.std_last is not None and cam.std_last <= f.camera_min_std:
            return f"camera sees a nearly uniform image (pixel std {cam.std_last:.1f} ≤ {f.camera_min_std:.1f}): covered, blind or facing nothing"
        self.session.journal_event("preflight_ok", uav=i, vbat_v=round(t.vbat_v, 3), var_m2=t.var_max_m2,
                                   camera_std=None if cam.std_last is None else round(cam.std_last, 1))
        return None

    def _on_stored(self, fr: StoredFrame) -> None:
        self.capture_positions.append(tuple(float(v) for v in fr.prior_m))
        self.capture_uavs.append(int(fr.uav))
        try:
            self._stored.put_nowait(fr)
        except asyncio.QueueFull:  # cannot happen: the queue holds the whole budget
            self.session.journal_event("sfm_skip", file=fr.key, what="image", reason="SfM feed queue full")

    # ------------------------------------------------------------------ tasks
    async def _pose_feed(self, i: int) -> None:
        pilot, lk, hist, f, m = self.pilots[i], self.links[i], self.histories[i], self.f, self.m
        await pilot.connected.wait()  # the pilot started the telemetry
        last_section: int | None = None
        low_since: float | None = None
        next_rec = 0.0
        window: deque[float] = deque()
        from n3dr.planning.assignment import UavState

        while not (self.stopping or cancel_requested()):  # 3.11's wait_for can swallow a cancellation
            try:
                s = await asyncio.wait_for(lk.telemetry.get(), f.telemetry_timeout_s)
            except asyncio.TimeoutError:
                if not pilot.done:
                    pilot.fault(PilotState.LOST, f"no telemetry for {f.telemetry_timeout_s:.1f} s (link lost)")
                continue
            if lk.link_lost.is_set() and not pilot.done:
                pilot.fault(PilotState.LOST, f"link lost: {lk.link_lost_reason}")
            hist.add(s)
            window.append(s.t_mono)
            while window and s.t_mono - window[0] > 1.0:
                window.popleft()
            self.views[i].tel_rate_hz = float(len(window))
            self.views[i].telemetry = s
            self.views[i].target = pilot.target
            if not s.is_finite:
                continue
            sec = self.section_of(s.position_m)
            self.views[i].region = self.region_of(s.position_m)
            if sec != last_section and pilot.state in CAPTURING and self.sfm is not None:
                self.sfm.note_section(i, sec, s.t_mono)
            last_section = sec
            self.recorder.watch_run(i, pilot.state, s.position_m, s.t_mono, hist)  # a run's end, seen coming
            if pilot.state == PilotState.SCAN and self.manager is not None:
                self.manager.update_uav(UavState(i, s.position_m, s.yaw_rad))
            if pilot.airborne and pilot.state not in (PilotState.RETURN, PilotState.LAND) and s.vbat_v is not None:
                if s.vbat_v < m.battery_land_v:
                    low_since = low_since if low_since is not None else s.t_mono
                    if s.t_mono - low_since >= f.battery_low_hold_s and pilot.return_reason is None:
                        why = f"battery low ({s.vbat_v:.2f} V < {m.battery_land_v:.2f} V)"
                        self.session.journal_event("fault", uav=i, kind="battery_low", reason=why)
                        pilot.request_return(why)
                else:
                    low_since = None
            if pilot.airborne and s.supervisor_info is not None and s.supervisor_info & (SUPERVISOR_IS_CRASHED | SUPERVISOR_IS_TUMBLED):
                pilot.fault(PilotState.CRASHED, "supervisor reports crashed or tumbled")
            if s.t_mono >= next_rec:
                next_rec = s.t_mono + 1.0 / f.telemetry_record_hz
                self._telemetry.append({"t": time.time(), "uav": i, "state": pilot.state.value,
                                        "position_m": [round(v, 4) for v in s.position_m], "yaw_rad": round(s.yaw_rad, 4),
                                        "vbat_v": s.vbat_v, "supervisor": s.supervisor_info})

    async def _mocap_forward(self, i: int) -> None:
        await self.pilots[i].connected.wait()
        await self.mocap.forward(i, self.links[i])

    def _check_mocap(self) -> None:
        now = time.monotonic()
        for i, p in enumerate(self.pilots):
            b = self.mocap.bodies[i]
            if p.airborne and p.abort_reason is None and b.age_s(now) > self.f.mocap_stale_s:
                why = (f"OptiTrack stream stale: no pose of {b.name!r} for {b.age_s(now):.1f} s" if b.latest is not None
                       else f"OptiTrack: no pose of {b.name!r}")
                self.session.journal_event("fault", uav=i, kind="mocap_stale", reason=why)
                p.request_abort(why)  # no position source: land where it is

    async def _sfm_feed(self) -> None:
        from n3dr.nearrt.pipeline import Frame

        extended = "prior_T_world_cam" in inspect.signature(Frame).parameters  # interface 2 (#11)
        while True:
            fr = await self._stored.get()
            kw: dict[str, Any] = ({"prior_T_world_cam": fr.prior_T_world_cam, "prior_source": fr.prior_source}
                                  if extended else {})
            self._submitting = True
            try:
                await self.sfm.submit(Frame(fr.key, fr.path, fr.uav, fr.section, fr.camera, fr.prior_m, **kw))
            finally:
                self._submitting = False
            if fr.last_of_section:  # merge the section now, not when the pose feed sees the crossing later
                self.sfm.note_last_image(fr.uav, min_images=self._last_image_min)
            self._flush_run_ends()

    def _on_run_end(self, uav: int) -> None:
        self._run_ended.add(uav)
        self._flush_run_ends()

    def _flush_run_ends(self) -> None:
        """Merge the images of UAVs whose run ended, once every stored image is submitted."""
        if self._submitting or not self._stored.empty() or self.sfm is None:
            return
        for uav in sorted(self._run_ended):
            self.sfm.note_last_image(uav, min_images=1, trigger="run_end")  # nothing more is coming from it
        self._run_ended.clear()

    async def _merges(self) -> None:
        from n3dr.planning.adapter import sfm_update

        while True:
            mo = await self.sfm.next_merge()
            t_last_in = time.monotonic() - mo.latency_s
            rec = {"iteration": mo.iteration, "num_reg": mo.num_reg, "num_images": mo.num_images,
                   "num_points": mo.num_points, "latency_s": round(mo.latency_s, 3), "trigger": mo.trigger}
            self.merges.append(rec)
            self.event(f"SfM merge {mo.iteration}: {mo.num_reg}/{mo.num_images} registered, {mo.num_points} points, {mo.latency_s:.1f} s")
            ply = Path(mo.out_dir) / "points.ply"
            if mo.num_reg == 0 or not ply.exists():
                continue
            try:
                inp = await asyncio.to_thread(sfm_update, mo.out_dir, mo.iteration)
            except Exception as e:  # an unreadable cloud: journaled, the loop goes on
                self.session.journal_event("planning_error", iteration=mo.iteration, error=f"{type(e).__name__}: {e}"[:200])
                continue
            self.cloud_extent = cloud_extent_xy(inp.points_m, self.center_m, self.m.r_filter_m)
            with contextlib.suppress(asyncio.QueueEmpty):
                self._clouds.get_nowait()  # latest cloud wins
            self._clouds.put_nowait((inp, t_last_in))

    async def _planner(self) -> None:
        from n3dr.planning.errors import PlanningError

        while True:
            inp, t_last_in = await self._clouds.get()
            if not self.manager._states:  # nobody scanning (still taking off, or all landed)
                continue
            t0 = time.monotonic()
            try:
                d = await self.manager.decide_now(replace(inp, capture_centers_m=as_points(self.capture_positions),
                                                          capture_uavs=tuple(self.capture_uavs)))
            except PlanningError as e:
                self.session.journal_event("planning_error", iteration=inp.iteration, error=e.one_line())
                continue
            lat = time.monotonic() - t_last_in
            self.loop_latencies_s.append(lat)
            self.last_decision = d
            rec = {"iteration": d.iteration, "terminate": d.terminate, "policy": d.policy,
                   "scores": [round(r.score, 4) for r in d.regions], "taus": [r.tau for r in d.regions],
                   "seen": [None if r.seen is None else round(r.seen, 3) for r in d.regions],
                   "plans": [{"uav": p.uav, "region": p.region, "goal_m": [round(v, 3) for v in p.position_m],
                              "yaw_rad": round(p.yaw_rad, 3), **({"ring": p.ring} if d.n_rings > 1 else {})} for p in d.plans],
                   "planning_s": round(time.monotonic() - t0, 3), "loop_latency_s": round(lat, 3)}
            self.decisions.append(rec)
            self.session.journal_event("coverage_decision", **rec)
            self.event(f"coverage: S={rec['scores']} τ={rec['taus']} seen={rec['seen']} → " +
                       ("covered" if d.terminate else ", ".join(f"uav{p.uav}→R{p.region}" + (f"/ring{p.ring}" if d.n_rings > 1 else "")
                                                                 for p in d.plans)))
            if self.policy == "static":
                continue  # the static orbit flies on; the scores are recorded for comparison only
            if d.cells:  # several rings: per (region, ring) cell
                taus = {r.index for r in d.regions if r.tau is not None}
                self.covered_cells = frozenset((c.region, c.ring) for c in d.cells if c.region in taus and (c.covered or c.photographed))
            else:
                self.covered_cells = frozenset((r.index, 0) for r in d.regions if r.tau is not None and (r.covered or r.photographed))
            if d.terminate:
                self.finish("covered", f"every region covered (S_k ≥ τ_k and its hull seen) at merge {d.iteration}")
                continue
            reg = self.merges[-1]["num_reg"] if self.merges else 0
            for plan in d.plans:
                if self.pilots[plan.uav].state != PilotState.SCAN:
                    continue
                # the plan it flies already, and the live model has not grown since it was sent: go on with it
                if self.strategy.set_plan(plan.uav, plan, keep_same=reg <= self._sent_at_reg.get(plan.uav, -1)):
                    self._sent_at_reg[plan.uav] = reg
                else:
                    self.plans_kept += 1
                    self.session.journal_event("plan_kept", uav=plan.uav, region=plan.region, iteration=d.iteration,
                                               registered=reg)

    async def _watchdog(self) -> None:
        m = self.m
        while True:
            await asyncio.sleep(0.2)
            if self.mocap is not None:
                self._check_mocap()
            if self.outcome is None:
                if self.recorder.budget_reached.is_set():
                    self.finish("budget", f"image budget of {m.image_budget} reached")
                elif self.elapsed_s() > m.time_limit_s:
                    self.finish("time_limit", f"time limit of {m.time_limit_s:.0f} s reached before the mission completed")

    async def _status(self) -> None:
        if self.status is None:
            return
        period = 1.0 / self.f.dashboard_hz if getattr(self.status, "live", False) else self.f.status_period_s
        while True:
            with contextlib.suppress(Exception):  # the display never stops the mission
                self.status.update(self)
            await asyncio.sleep(period)

    # ------------------------------------------------------------------ main
    async def run(self) -> MissionResult:
        from n3dr.nearrt.pipeline import SfmPipeline
        from n3dr.planning.adapter import CoverageManager
        from n3dr.planning.orbit import write_orbit_plan

        s = self.session
        write_orbit_plan(self.orbit, s.path / "orbit.json")
        s.journal_event("mission_start", policy=self.policy, uavs=[u.name for u in self.uavs], uris=[u.uri for u in self.uavs],
                        image_budget=self.m.image_budget, time_limit_s=self.m.time_limit_s,
                        orbit=self.orbit.to_dict(), capture_spacing_deg=round(math.degrees(self.spacing_rad), 3))
        self.manager = CoverageManager(self.settings, policy=self.policy, record=s.append_coverage)
        kw: dict[str, Any] = {}
        box = self.orbit.object_box_m()
        if box is not None and "object_box_m" in inspect.signature(SfmPipeline).parameters:  # interface 2 (#11)
            kw["object_box_m"] = (tuple(float(v) for v in box[0]), tuple(float(v) for v in box[1]))
        self.sfm = SfmPipeline(self.config.sfm, work_dir=s.sfm_dir / "work", image_root=s.path, merges_dir=s.sfm_dir,
                               journal=s, rel_root=s.path, **kw)
        error: BaseException | None = None
        try:
            await self.sfm.start()
            if self.mocap is not None:
                await self.mocap.start()
                s.journal_event("mocap_connected", host=self.m.mocap_host, port=self.f.mocap_command_port,
                                bodies=[b.name for b in self.mocap.bodies])
            self.t0 = time.monotonic()
            async with TaskGroup() as tg:
                bg = []
                for i in range(len(self.uavs)):
                    bg.append(tg.create_task(self._pose_feed(i), name=f"pose-{i}"))
                    bg.append(tg.create_task(self.recorder.intake(i, self.streams[i]), name=f"camera-{i}"))
                    # an image's pose: from OptiTrack's own stream when it is the source (every pose the host
                    # receives, sub-mm, at its arrival), else from the drone's estimate (telemetry)
                    poses = self.mocap.bodies[i].history if self.mocap is not None else self.histories[i]
                    bg.append(tg.create_task(self.recorder.consume(i, self.pilots[i], poses), name=f"recorder-{i}"))
                    if self.mocap is not None:
                        bg.append(tg.create_task(self._mocap_forward(i), name=f"mocap-{i}"))
                for coro, name in ((_warm_up(), "warm-up"), (self._sfm_feed(), "sfm-feed"), (self._merges(), "merges"), (self._planner(), "planner"),
                                   (self._watchdog(), "watchdog"), (self._status(), "status"),
                                   (self.recorder.report_loop(), "skip-report")):
                    bg.append(tg.create_task(coro, name=name))
                flights = [tg.create_task(p.run(self.strategy), name=f"pilot-{p.index}") for p in self.pilots]
                await asyncio.gather(*flights)
                if self.outcome is None:
                    flown = any(p.state == PilotState.LANDED for p in self.pilots)
                    if self.policy == "static" and flown:
                        self.finish("orbit_flown", "the static orbit is flown")
                    else:
                        self.finish("no_uav_left", "no UAV left flying: " + "; ".join(
                            f"{p.name} {p.state.value}" + (f" ({p.reason})" if p.reason else "") for p in self.pilots))
                await self.recorder.drain()
                await self._final_merge()
                self.stopping = self.recorder.stopping = True
                for t in bg:
                    t.cancel()
        except BaseException as e:  # noqa: BLE001 - recorded, then re-raised below unless it is an ExceptionGroup we report
            error = e
        finally:
            self.recorder.report_skips()
            self.sfm_not_submitted = self._stored.qsize()
            with contextlib.suppress(Exception):  # where the SfM's time went (the loop latency's largest part)
                fs = sorted(self.sfm.frame_s)
                s.journal_event("sfm_timing", owner_s={k: round(v, 2) for k, v in self.sfm.owner_s.items()},
                                owner_max_s={k: round(v, 3) for k, v in self.sfm.owner_max_s.items()},
                                workers_s={k: round(v, 2) for k, v in self.sfm.timings.items()},
                                frame_p50_s=round(fs[len(fs) // 2], 3) if fs else None,
                                frame_p95_s=round(fs[min(len(fs) - 1, int(0.95 * len(fs)))], 3) if fs else None,
                                frames=len(fs), frame_stages_s=self.sfm.stage_summary(),
                                run_ends_predicted=self.recorder.run_ends_predicted)
            try:
                await asyncio.wait_for(self.sfm.close(), 30.0)
            except Exception as e:  # noqa: BLE001 - a merge/registration still running: do not wait for it
                self.session.journal_event("sfm_error", error=f"SfM close: {type(e).__name__}: {e}"[:160] +
                                           "; its processes were killed (the images are on disk)")
                self.sfm.terminate()
            await asyncio.gather(*(_quiet(lk.close()) for lk in self.links))
            self._telemetry.close()
            if self.mocap is not None:
                self.mocap.stop()
        return self._result(error)

    async def _final_merge(self) -> None:
        try:
            await asyncio.wait_for(self.sfm.merge_now("final"), self.f.final_merge_timeout_s)
        except (asyncio.TimeoutError, Exception) as e:  # noqa: BLE001 - the images are on disk; reconstruct can redo SfM
            self.session.journal_event("sfm_error", error=f"final merge: {type(e).__name__}: {e}"[:200])

    def _result(self, error: BaseException | None) -> MissionResult:
        summary = self.summary()
        if error is not None and not isinstance(error, (KeyboardInterrupt, asyncio.CancelledError)):
            root = _root_error(error)
            reason = f"{type(root).__name__}: {root}"[:300]
            self.session.journal_event("summary", outcome="error", reason=reason, **summary)
            self.session.journal_event("fault", kind="exception", reason=reason)
            return MissionResult("error", reason, 1, summary)
        if self.outcome == "interrupted" or error is not None:
            self.session.journal_event("summary", outcome="interrupted", reason=self.outcome_reason, **summary)
            return MissionResult("interrupted", self.outcome_reason or "interrupted", 130, summary)
        outcome = self.outcome or "no_uav_left"
        code = 0 if outcome in COMPLETED else 1
        self.session.journal_event("summary", outcome=outcome, reason=self.outcome_reason, **summary)
        return MissionResult(outcome, self.outcome_reason, code, summary)

    def summary(self) -> dict[str, Any]:
        lat = sorted(self.loop_latencies_s)

        def pct(q: float) -> float | None:
            return round(lat[min(len(lat) - 1, int(round(q * (len(lat) - 1))))], 3) if lat else None

        return {
            "elapsed_s": round(self.elapsed_s(), 2),
            "uavs": [{"name": p.name, "state": p.state.value, "reason": p.reason, "geofence_clamps": p.clamped} for p in self.pilots],
            "images": self.recorder.summary(),
            "images_stored": self.recorder.stored_total,
            "stream_problems": [dict(st.stats.problems) for st in self.streams],
            "merges": len(self.merges),
            "sfm_not_submitted": self.sfm_not_submitted,
            "registered": self.merges[-1]["num_reg"] if self.merges else 0,
            "decisions": len(self.decisions),
            "plans_kept": self.plans_kept,
            "loop_latency_p50_s": pct(0.5),
            "loop_latency_p95_s": pct(0.95),
            "mocap": None if self.mocap is None else [{"body": b.name, "forwarded": b.forwarded} for b in self.mocap.bodies],
        }


async def _warm_up() -> None:
    """Import what the first merge's hand-off needs (open3d reads the cloud: ~0.6 s, holding the GIL)
    while the UAVs connect and take off, not on the first decision's latency path (0.8–1.0 s measured)."""
    def load() -> None:
        import open3d  # noqa: F401

        import n3dr.planning.io  # noqa: F401

    with contextlib.suppress(Exception):  # a failed import shows up where the module is used
        await asyncio.to_thread(load)


def _root_error(e: BaseException) -> BaseException:
    while isinstance(e, BaseExceptionGroup) and e.exceptions:  # noqa: F821 - builtin on 3.11
        e = e.exceptions[0]
    return e


async def _quiet(aw: Any) -> None:
    with contextlib.suppress(Exception):
        await asyncio.wait_for(aw, 5.0)
