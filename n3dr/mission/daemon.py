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

Where the tasks live: the per-UAV side (pilot callbacks, pre-flight check, pose feed, OptiTrack
forwarder) in :class:`~n3dr.mission.uav_tasks.UavTasks`, the closed loop (SfM feed, merges,
planner, the covered-cell capture skip) in :class:`~n3dr.mission.loop.ClosedLoop`; this module
composes them (both are mixins of :class:`MissionDaemon`) with the watchdog, the status task, the
TaskGroup and the mission's outcome and summary.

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
from pathlib import Path
from typing import Any

from n3dr.config import N3drConfig
from n3dr.link.aideck import ImageStream
from n3dr.link.crazyflie import UavLink
from n3dr.link.hub import PoseHistory
from n3dr.mission.geometry import (
    section_of,
    start_azimuth,
    static_spacing_rad,
)
from n3dr.mission.loop import ClosedLoop, _warm_up
from n3dr.mission.pilot import Pilot, PilotSettings, PilotState
from n3dr.mission.recorder import FrameRecorder, StoredFrame
from n3dr.mission.results import COMPLETED, MissionResult, UavView
from n3dr.mission.strategies import DynamicScan, StaticOrbit
from n3dr.mission.uav_tasks import UavTasks, _quiet
from n3dr.session import JsonlWriter, Session

if sys.version_info >= (3, 11):
    from asyncio import TaskGroup
else:  # pragma: no cover
    from taskgroup import TaskGroup

RING_CHANGE_TOLERANCE_M = 0.05
"""Dynamic policies with several rings: frames farther than this below or above the set-point are
taken on the way to another ring and skipped (``FrameRecorder.ring_change_tolerance_m``)."""


class MissionDaemon(ClosedLoop, UavTasks):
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
            lowest_ring_m=[min(self.orbit.altitude_m(i, r) for r in range(self.orbit.n_rings)) for i in range(n)],
            lowest_ring_spacing_rad=None if f.lowest_ring_capture_spacing_deg is None
            else math.radians(f.lowest_ring_capture_spacing_deg),
            top_ring_m=[self.orbit.altitude_m(i, self.orbit.n_rings - 1) for i in range(n)] if self.orbit.top_ring else None,
            top_ring_spacing_rad=None if f.top_ring_capture_spacing_deg is None
            else math.radians(f.top_ring_capture_spacing_deg),
            open_cell=self._in_open_cell if self.policy != "static" and f.stall_valve_per_uav else None,
            in_transit=self.strategy.in_transit if isinstance(self.strategy, DynamicScan) else None,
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
            "given_up": [g.to_record() for g in self.manager.stall.given_up.values()] if self.manager is not None else [],
            "loop_latency_p50_s": pct(0.5),
            "loop_latency_p95_s": pct(0.95),
            "mocap": None if self.mocap is None else [{"body": b.name, "forwarded": b.forwarded} for b in self.mocap.bodies],
        }


def _root_error(e: BaseException) -> BaseException:
    while isinstance(e, BaseExceptionGroup) and e.exceptions:  # noqa: F821 - builtin on 3.11
        e = e.exceptions[0]
    return e
