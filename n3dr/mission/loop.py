"""The closed loop of the mission daemon (paper Fig. 2): stored images → SfM → coverage decision → plans.

:class:`ClosedLoop` holds the daemon's tasks between the recorder and the pilots: the SfM feed
(``SfmPipeline.submit`` for every stored image, the ``last_image`` and ``run_end`` merge
triggers), the merge task (each merge's cloud → the planner's one-slot queue, latest wins) and the
planner task (``CoverageManager.decide_now`` → each ``UavPlan`` to its pilot through
``DynamicScan``, the covered cells the recorder skips, the loop latency last-image-in →
decision-out); a mixin of :class:`~n3dr.mission.daemon.MissionDaemon`, whose state it uses.
"""

from __future__ import annotations

import asyncio
import contextlib
import inspect
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

from n3dr.mission.geometry import as_points, cloud_extent_xy
from n3dr.mission.pilot import PilotState
from n3dr.mission.recorder import StoredFrame


class ClosedLoop:
    """The SfM feed, merge and planner tasks of :class:`~n3dr.mission.daemon.MissionDaemon` (module docstring)."""

    def _in_covered_region(self, position_m: tuple[float, float, float]) -> bool:
        """Skip a scan frame here (``mission.flight.capture_in_covered_regions`` off): its region is covered
        — unless no UAV stored an image for 3 s (every UAV waiting in a covered region: without new
        images no merge, so no new plan, would come)."""
        if not self.covered_cells or (self.region_of(position_m), self.ring_of(position_m)) not in self.covered_cells:
            return False
        return not self.recorder.stalled()

    def _in_open_cell(self, uav: int, position_m: tuple[float, float, float]) -> bool:
        """The (region, ring) cell at ``position_m`` is one the latest decision still wants photographed
        (the recorder's own stall valve for ``uav``, :meth:`~n3dr.mission.recorder.FrameRecorder.valve_open`)."""
        if self.last_decision is None or self.last_decision.terminate:
            return False
        return (self.region_of(position_m), self.ring_of(position_m)) not in self.covered_cells

    def _on_stored(self, fr: StoredFrame) -> None:
        self.capture_positions.append(tuple(float(v) for v in fr.prior_m))
        self.capture_uavs.append(int(fr.uav))
        try:
            self._stored.put_nowait(fr)
        except asyncio.QueueFull:  # cannot happen: the queue holds the whole budget
            self.session.journal_event("sfm_skip", file=fr.key, what="image", reason="SfM feed queue full")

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
            for g in self.manager.newly_given_up:  # the stall rule (n3dr/planning/stall.py)
                self.session.journal_event("cell_given_up", **g.to_record())
                self.event(f"stall rule: {g.describe()}")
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
                gone = sorted(self.manager.stall.cells())
                self.finish("covered", f"every region covered (S_k ≥ τ_k and its hull seen) at merge {d.iteration}"
                            + (f"; given up by the stall rule: {', '.join(f'region {k} ring {j}' for k, j in gone)}" if gone else ""))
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

    async def _final_merge(self) -> None:
        try:
            await asyncio.wait_for(self.sfm.merge_now("final"), self.f.final_merge_timeout_s)
        except (asyncio.TimeoutError, Exception) as e:  # noqa: BLE001 - the images are on disk; reconstruct can redo SfM
            self.session.journal_event("sfm_error", error=f"final merge: {type(e).__name__}: {e}"[:200])


async def _warm_up() -> None:
    """Import what the first merge's hand-off needs (open3d reads the cloud: ~0.6 s, holding the GIL)
    while the UAVs connect and take off, not on the first decision's latency path (0.8–1.0 s measured)."""
    def load() -> None:
        import open3d  # noqa: F401

        import n3dr.planning.io  # noqa: F401

    with contextlib.suppress(Exception):  # a failed import shows up where the module is used
        await asyncio.to_thread(load)
