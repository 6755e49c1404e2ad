"""Per-UAV tasks of the mission daemon: pilot callbacks, the pose feed and the OptiTrack forwarder.

:class:`UavTasks` is the UAV side of :class:`~n3dr.mission.daemon.MissionDaemon` (a mixin, using
its state): the pilot's callbacks (state changes, capture requests, the pre-flight check —
estimator converged, battery above the take-off threshold, camera streaming and seeing something,
the OptiTrack body forwarded), the **pose feed** (telemetry → pose history, section triggers,
the recorder's run-end watch, the planner's UAV state, battery/crash/telemetry-timeout watch,
``telemetry.jsonl`` at a reduced rate) and the OptiTrack forwarder with its stale-stream check.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections import deque
from typing import Any

from n3dr.link.crazyflie import SUPERVISOR_IS_CRASHED, SUPERVISOR_IS_TUMBLED
from n3dr.mission.pilot import CAPTURING, Pilot, PilotState
from n3dr.mission.recorder import cancel_requested


class UavTasks:
    """Pilot callbacks, pose feed and OptiTrack forwarding of :class:`~n3dr.mission.daemon.MissionDaemon` (module docstring)."""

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


async def _quiet(aw: Any) -> None:
    """Await ``aw`` for at most 5 s, ignoring its errors (landing, closing: best effort)."""
    with contextlib.suppress(Exception):
        await asyncio.wait_for(aw, 5.0)
