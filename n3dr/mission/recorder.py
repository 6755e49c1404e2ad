"""Images → session → SfM: the capture rule and the image accounting of the daemon.

Per camera, :meth:`FrameRecorder.intake` reads the CPX stream into a bounded queue; a frame that
arrives at a full queue is *dropped*: counted and journaled (``frame_dropped``) with its reason.
:meth:`FrameRecorder.consume` applies the capture rule to each queued frame: it is *stored* (image
file, then its ``frames.jsonl`` record with the body pose interpolated at the header's arrival,
then handed to SfM) or *skipped* for a counted reason (``not_capturing``, ``spacing``, ``budget``,
``no_pose``, ``covered_region``, ``revisit``, ``between_rings``), journaled as counts (``frames_skipped``) every few seconds and at the end. So every
image received is either journaled or counted and journaled with its reason.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from n3dr.geometry import CameraIntrinsics, R_to_quat_xyzw, body_to_camera_mount, make_T, rpy_to_R
from n3dr.link.aideck import CameraFrame, ImageStream
from n3dr.link.hub import PoseHistory
from n3dr.mission.geometry import moved_enough, next_capture_position, revisits, run_ends
from n3dr.mission.pilot import CAPTURING, Pilot, PilotState
from n3dr.session import FramePose, Session


@dataclass
class CameraCounts:
    received: int = 0
    stored: int = 0
    dropped: Counter = field(default_factory=Counter)
    skipped: Counter = field(default_factory=Counter)
    last_stored_mono: float | None = None
    std_last: float | None = None
    """Pixel standard deviation of the last frame received (pre-flight: does the camera see something)."""
    t_last_frame_mono: float | None = None
    frame_interval_s: float | None = None
    """Running mean (EMA) of the time between two frames received (the capture prediction's frame step)."""


@dataclass(frozen=True)
class StoredFrame:
    uav: int
    key: str
    path: str
    section: int | None
    camera: CameraIntrinsics
    prior_m: tuple[float, float, float]
    prior_T_world_cam: np.ndarray
    t_in_mono: float
    prior_source: str | None = None
    last_of_section: bool = False
    """The capture rule puts this UAV's next image beyond its section's boundary: the section's last image."""


STALL_S = 3.0
"""Seconds without any stored image after which the dynamic skips (covered region, revisit) are lifted."""


class FrameRecorder:
    """See the module docstring. ``section_of(position) -> int`` gives a frame's section."""

    def __init__(self, session: Session, *, n_uavs: int, camera: CameraIntrinsics, mount_pitch_down_rad: float,
                 source: str, image_budget: int, queue_size: int, spacing_rad: float, radius_m: float,
                 section_of: Callable[[tuple[float, float, float]], int],
                 on_stored: Callable[[StoredFrame], None], capture_latency_s: float = 0.0,
                 center_m: tuple[float, float, float] | None = None, motion_window_s: float = 0.25,
                 covered: Callable[[tuple[float, float, float]], bool] | None = None, novel_only: bool = False,
                 on_run_end: Callable[[int], None] | None = None, ring_change_tolerance_m: float | None = None,
                 lowest_ring_m: list[float] | None = None, lowest_ring_spacing_rad: float | None = None,
                 top_ring_m: list[float] | None = None, top_ring_spacing_rad: float | None = None,
                 open_cell: Callable[[int, tuple[float, float, float]], bool] | None = None,
                 in_transit: Callable[[int], bool] | None = None) -> None:
        self.session = session
        self.in_transit = in_transit
        """Dynamic policies: ``in_transit(uav)`` is true while the UAV flies the path of a plan to its
        goal (not yet holding there). Its valve stays shut (:meth:`valve_open`): the stall the valve
        cures is a UAV *held* in a hole; on its way a UAV is going where the planner sent it, and
        valve images there land between images it has (session 29: 3 of 59 images of a mission were
        stored in transit at half the spacing, 4-9° from their neighbours). None: no such gate."""
        self.open_cell = open_cell
        """Dynamic policies: ``open_cell(uav, position)`` is true where the latest coverage decision
        still wants the UAV's (region, ring) cell photographed. A UAV there that stored nothing for
        ``STALL_S`` gets the stall valve on its own (:meth:`valve_open`), whatever the other UAV
        stores. None: the valve opens only when no UAV stored an image (the rule before session 28)."""
        self.top_ring_m = top_ring_m
        self.top_ring_spacing_rad = top_ring_spacing_rad
        """Dynamic policies on an orbit plan with a top ring: the capture spacing of frames taken
        within ``ring_change_tolerance_m`` of UAV ``i``'s top ring altitude ``top_ring_m[i]`` (None:
        ``spacing_rad``)."""
        self.lowest_ring_m = lowest_ring_m
        self.lowest_ring_spacing_rad = lowest_ring_spacing_rad
        """Dynamic policies on an orbit plan with several rings: the capture spacing of frames taken
        within ``ring_change_tolerance_m`` of UAV ``i``'s lowest ring altitude ``lowest_ring_m[i]``
        (None: ``spacing_rad`` everywhere). The object's lowest parts and its down-facing relief are
        seen from there only."""
        self.ring_change_tolerance_m = ring_change_tolerance_m
        """Dynamic policies on an orbit plan with several rings: a scan frame taken while the UAV's
        height is farther than this from its set-point's (it climbs or descends to another ring) is
        skipped (``between_rings``): the planner's rings have no place for it (session 23, tall: 9 of
        65 images were taken on the way between rings). None: off (one ring, the static orbit)."""
        self.on_run_end = on_run_end
        """Called with the UAV when its run of new images ends: no new image is coming from it for
        now, so its images can merge at once instead of after ``sfm.idle_merge_s`` (measured: an
        idle merge 5.1 s after its last image was a mission's worst loop latency). The end is
        *predicted* (:func:`~n3dr.mission.geometry.run_ends`: the UAV's next capture, if it goes on as
        it moves, would be skipped as ``covered_region`` or ``revisit``, or it hardly moves along the
        orbit) when an image is stored and, from the pose feed, by :meth:`watch_run`; the first
        ``covered_region``/``revisit`` skip after a stored image is the fallback (session 21: seen
        there only, 1.6–2.6 s after the run's last image)."""
        self._run_open = [False] * n_uavs
        self._run_checked_mono = [0.0] * n_uavs
        self.run_ends_predicted = 0
        """Run ends found by the prediction (at store time or from the pose feed), not by a skip."""
        self.novel_only = novel_only
        """Dynamic policies: a scan frame closer than ``radius·spacing`` (3D) to an image its UAV
        already stored is skipped (``revisit``): a slow orbit's way back over its arc adds no new
        viewpoint. Only the UAV's own images count: the other UAV flies another altitude (ring),
        whose views the planner's arc rule asks for as well. Lifted
        while no UAV stored an image for ``STALL_S`` (the live SfM merges on new images: without
        them no new plan would come)."""
        self._stored_m: list[list[tuple[float, float, float]]] = [[] for _ in range(n_uavs)]
        """Where each UAV's images were stored (the novel-view rule compares a UAV with its own ring)."""
        self.covered = covered
        """Dynamic policies: ``covered(position)`` is true where the latest coverage decision has the
        region covered; scan frames there are skipped (``covered_region``)."""
        self.center_m = center_m
        """Orbit centre of the sections: with it a scan image is flagged ``last_of_section`` when the
        UAV's next capture (:func:`next_capture_position`, its motion over ``motion_window_s``) lies in
        another section."""
        self.motion_window_s = motion_window_s
        self.capture_latency_s = capture_latency_s
        """Exposure-to-header delay of the camera link: a frame's pose is the UAV's at header arrival minus this."""
        self.camera = camera
        self.T_body_cam = body_to_camera_mount(mount_pitch_down_rad)
        self.source = source
        self.image_budget = image_budget
        self.spacing_rad = spacing_rad
        self.radius_m = radius_m
        self.section_of = section_of
        self.on_stored = on_stored
        self.counts = [CameraCounts() for _ in range(n_uavs)]
        self.queues: list[asyncio.Queue[CameraFrame]] = [asyncio.Queue(maxsize=queue_size) for _ in range(n_uavs)]
        self._last: list[tuple[tuple[float, float, float], float] | None] = [None] * n_uavs
        self._requests: list[tuple[float, str, asyncio.Future[bool]] | None] = [None] * n_uavs
        self._reported: list[Counter] = [Counter() for _ in range(n_uavs)]
        self.reserved = 0
        self.budget_reached = asyncio.Event()
        self.stopping = False
        """Set at the end of the mission: frames arriving after it are ignored (the intake tasks are then cancelled)."""

    def stalled(self) -> bool:
        """No UAV stored an image for ``STALL_S`` (since the first one)."""
        last = max((c.last_stored_mono or 0.0) for c in self.counts)
        return last > 0.0 and time.monotonic() - last >= STALL_S

    def valve(self, uav: int, pos: tuple[float, float, float]) -> Literal["shared", "own"] | None:
        """The stall valve for a scan frame of ``uav`` at ``pos``: ``"shared"``, ``"own"`` or None (shut).

        Both halve the capture spacing. ``"shared"``: no UAV stored an image for ``STALL_S``
        (:meth:`stalled`); without images no merge, so no new decision, would come, so the revisit
        rule is lifted too (measured, session 29: with it kept, gain's two UAVs slow-orbited regions
        whose every spot lay within half the spacing of an image, stored nothing for 115 s and ran to
        the time limit with 14 images). ``"own"``: this UAV stored none for that long in a cell the
        planner still wants photographed (``open_cell``) while the other UAV stores: a hole in an arc
        narrower than twice the capture spacing, where no frame is a capture spacing from the UAV's
        last image *and* from every image it stored, while the other UAV's images kept the shared
        valve shut (session 28: tall, seed 1, a 30.5° hole on ring 1 held for 27 s until the stall
        rule gave the cell up). The revisit rule keeps the halved spacing there: a hole wider than
        the spacing has its middle more than half of it from both ends (session 29: without it, a UAV
        held by a 26° hole stored its valve images back at 18-29°, within 1° of images it had).
        Both stay shut while the UAV is in transit to a plan's goal (``in_transit``)."""
        if self.in_transit is not None and self.in_transit(uav):
            return None
        if self.stalled():
            return "shared"
        if self.open_cell is None:
            return None
        last = self.counts[uav].last_stored_mono
        if last is not None and time.monotonic() - last >= STALL_S and self.open_cell(uav, pos):
            return "own"
        return None

    def valve_open(self, uav: int, pos: tuple[float, float, float]) -> bool:
        """Whether either stall valve (:meth:`valve`) is open for a scan frame of ``uav`` at ``pos``."""
        return self.valve(uav, pos) is not None

    @property
    def stored_total(self) -> int:
        return sum(c.stored for c in self.counts)

    # -- intake: never blocks the socket; a full queue is a counted, journaled drop
    async def intake(self, uav: int, stream: ImageStream) -> None:
        """Feed camera ``uav``'s frames into its bounded queue until cancelled. The stream's reader
        thread stamps each frame at its header's ``recv`` and hands it to the loop (``ImageStream.pump``)."""
        q, c = self.queues[uav], self.counts[uav]

        def on_frame(frame: CameraFrame) -> None:  # on the loop, never blocks
            if self.stopping:  # the mission is over: frames still arriving are not counted
                return
            c.received += 1
            if c.t_last_frame_mono is not None and 0.0 < frame.t_complete_mono - c.t_last_frame_mono < 2.0:
                dt = frame.t_complete_mono - c.t_last_frame_mono
                c.frame_interval_s = dt if c.frame_interval_s is None else 0.8 * c.frame_interval_s + 0.2 * dt
            c.t_last_frame_mono = frame.t_complete_mono
            c.std_last = float(np.asarray(frame.image, dtype=np.float32)[::4, ::4].std())
            try:
                q.put_nowait(frame)
            except asyncio.QueueFull:
                c.dropped["queue_full"] += 1
                self.session.journal_event("frame_dropped", uav=uav, reason="queue_full", t_wall=frame.t_wall)

        await stream.pump(on_frame)

    def request(self, uav: int, kind: str) -> asyncio.Future[bool]:
        """Store the next frame exposed after now, whatever the spacing (bootstrap images)."""
        fut: asyncio.Future[bool] = asyncio.get_running_loop().create_future()
        old = self._requests[uav]
        if old is not None and not old[2].done():
            old[2].set_result(False)
        self._requests[uav] = (time.monotonic(), kind, fut)
        return fut

    def _skip(self, uav: int, reason: str) -> None:
        self.counts[uav].skipped[reason] += 1

    def _skip_run(self, uav: int, reason: str) -> None:
        """A skip that ends the UAV's run of new images (:attr:`on_run_end`)."""
        self._skip(uav, reason)
        self._end_run(uav)

    def _end_run(self, uav: int, predicted: bool = False) -> None:
        if self._run_open[uav]:
            self._run_open[uav] = False
            self.run_ends_predicted += predicted
            if self.on_run_end is not None:
                self.on_run_end(uav)

    def spacing_at(self, uav: int, pos: tuple[float, float, float]) -> float:
        """The capture spacing (rad) of a frame of ``uav`` taken at ``pos``: the lowest ring's, the top
        ring's or ``spacing_rad``."""
        tol = self.ring_change_tolerance_m
        if tol is None:
            return self.spacing_rad
        if self.lowest_ring_spacing_rad is not None and self.lowest_ring_m is not None \
                and abs(pos[2] - self.lowest_ring_m[uav]) <= tol:
            return self.lowest_ring_spacing_rad
        if self.top_ring_spacing_rad is not None and self.top_ring_m is not None \
                and abs(pos[2] - self.top_ring_m[uav]) <= tol:
            return self.top_ring_spacing_rad
        return self.spacing_rad

    @property
    def dynamic(self) -> bool:
        """The dynamic skips (covered region, revisit) are on: a UAV's run of new images can end."""
        return self.covered is not None or self.novel_only

    def _run_ends(self, uav: int, pos: tuple[float, float, float], t_mono: float, history: PoseHistory) -> bool:
        """:func:`~n3dr.mission.geometry.run_ends` for ``uav`` at ``pos`` (its motion over ``motion_window_s``)."""
        if self.center_m is None:
            return False
        earlier = history.at(t_mono - self.motion_window_s)
        stored = self._stored_m[uav][:-1]  # the last image is the one the next capture is spaced from
        return run_ends(pos, None if earlier is None else earlier[0], self.center_m, self.radius_m, self.spacing_at(uav, pos),
                        stored_m=stored if self.novel_only and not self.stalled() else None, covered=self.covered,
                        earlier_s=self.motion_window_s, frame_interval_s=self.counts[uav].frame_interval_s)

    def watch_run(self, uav: int, state: PilotState, pos: tuple[float, float, float], t_mono: float,
                  history: PoseHistory, period_s: float = 0.05) -> None:
        """From the pose feed (every ``period_s`` at most): end ``uav``'s open run of new images when
        its next capture, as it moves now, would be skipped (it turned back over its images, or
        heads into a covered region), instead of at the skip itself."""
        if not self._run_open[uav] or state != PilotState.SCAN or not self.dynamic or t_mono < self._run_checked_mono[uav]:
            return
        self._run_checked_mono[uav] = t_mono + period_s
        if self._run_ends(uav, pos, t_mono, history):
            self._end_run(uav, predicted=True)

    async def consume(self, uav: int, pilot: Pilot, history: PoseHistory) -> None:
        q = self.queues[uav]
        while True:
            frame = await q.get()
            try:
                await self._handle(uav, frame, pilot, history)
            finally:
                q.task_done()

    async def _handle(self, uav: int, frame: CameraFrame, pilot: Pilot, history: PoseHistory) -> None:
        req = self._requests[uav]
        forced = req is not None and frame.t_header_mono - self.capture_latency_s >= req[0] and not req[2].done()
        if pilot.state not in CAPTURING:
            return self._skip(uav, "not_capturing")
        if pilot.state == PilotState.BOOTSTRAP and not forced:
            return self._skip(uav, "not_capturing")
        t_exposure_mono = frame.t_header_mono - self.capture_latency_s
        att = history.attitude_at(t_exposure_mono)
        if att is None:
            return self._skip(uav, "no_pose")
        pos, roll, pitch, yaw = att
        if not forced and self.covered is not None and pilot.state == PilotState.SCAN and self.covered(pos):
            return self._skip_run(uav, "covered_region")
        if not forced and self.ring_change_tolerance_m is not None and pilot.state == PilotState.SCAN \
                and pilot.target is not None and abs(pos[2] - pilot.target[2]) > self.ring_change_tolerance_m:
            return self._skip_run(uav, "between_rings")
        # stall valve (dynamic policies): with no image stored for STALL_S the spacing halves, so a UAV
        # held in an arc hole narrower than twice the spacing from its last image can fill it (measured:
        # a 29.7° hole on printed's side ring, the UAV's last image 14.6° from where its slow orbit
        # turned, 16° spacing: nothing stored for 70 s, the mission ended on its time limit)
        base = self.spacing_at(uav, pos)
        valve = self.valve(uav, pos) if self.novel_only and pilot.state == PilotState.SCAN else None
        spacing = 0.5 * base if valve else base
        if not forced and not moved_enough(self._last[uav], (pos, yaw), self.radius_m, spacing):
            return self._skip(uav, "spacing")
        # the revisit rule: lifted by the shared valve (the loop needs an image), at the halved
        # spacing under a UAV's own valve (its hole's middle, not back at its images; :meth:`valve`)
        if not forced and self.novel_only and pilot.state == PilotState.SCAN and valve != "shared" \
                and revisits(self._stored_m[uav], pos, self.radius_m, spacing):
            return self._skip_run(uav, "revisit")
        if self.reserved >= self.image_budget:
            self.budget_reached.set()
            if forced:
                req[2].set_result(False)  # type: ignore[index]
            return self._skip(uav, "budget")
        self.reserved += 1
        R = rpy_to_R(roll, pitch, yaw)
        quat = tuple(float(v) for v in R_to_quat_xyzw(R))
        pose = FramePose(tuple(float(v) for v in pos), float(yaw), self.source, quat)  # type: ignore[arg-type]
        section = self.section_of(pos)
        extra: dict[str, Any] = {"state": pilot.state.value, "t_header_mono": round(frame.t_header_mono, 4),
                                 "capture_latency_s": self.capture_latency_s}
        if forced:
            extra["bootstrap"] = req[1]  # type: ignore[index]
        last = not forced and pilot.state == PilotState.SCAN and self._last_of_section(uav, pos, section, t_exposure_mono, history)
        if last:
            extra["last_of_section"] = True
        try:
            rec = await asyncio.to_thread(self.session.add_frame, uav=uav, image=frame.image,
                                          t_capture=frame.t_wall - self.capture_latency_s,
                                          camera=self.camera, pose=pose, section=section, **extra)
        except Exception as e:  # disk full, encoder failure: counted and journaled, never silent
            self.reserved -= 1
            self.counts[uav].dropped["write_failed"] += 1
            self.session.journal_event("frame_dropped", uav=uav, reason="write_failed", error=f"{type(e).__name__}: {e}"[:200])
            return None
        c = self.counts[uav]
        c.stored += 1
        c.last_stored_mono = time.monotonic()
        self._last[uav] = (pos, yaw)
        self._stored_m[uav].append(tuple(float(v) for v in pos))
        self._run_open[uav] = not forced
        if forced:
            req[2].set_result(True)  # type: ignore[index]
        if self.reserved >= self.image_budget:
            self.budget_reached.set()
        T = make_T(R, np.asarray(pos, float)) @ self.T_body_cam
        self.on_stored(StoredFrame(uav, rec.file, str(self.session.resolve(rec.file)), section, self.camera,
                                   tuple(float(v) for v in pos), T, frame.t_header_mono, self.source, last))  # type: ignore[arg-type]
        if self._run_open[uav] and pilot.state == PilotState.SCAN and self.dynamic \
                and self._run_ends(uav, pos, t_exposure_mono, history):
            self._end_run(uav, predicted=True)  # after on_stored: the merge takes this image
        return None

    def _last_of_section(self, uav: int, pos: tuple[float, float, float], section: int, t_exposure_mono: float,
                         history: PoseHistory) -> bool:
        """True when the UAV's next capture, if it goes on as it moved, lies in another section."""
        if self.center_m is None:
            return False
        earlier = history.at(t_exposure_mono - self.motion_window_s)
        if earlier is None:
            return False
        nxt = next_capture_position(pos, earlier[0], self.center_m, self.radius_m, self.spacing_at(uav, pos),
                                    earlier_s=self.motion_window_s, frame_interval_s=self.counts[uav].frame_interval_s)
        return nxt is not None and self.section_of(nxt) != section

    def report_skips(self) -> None:
        """Journal the skip counts since the last report (``frames_skipped``, one event per UAV with news)."""
        for uav, c in enumerate(self.counts):
            delta = c.skipped - self._reported[uav]
            if delta:
                self.session.journal_event("frames_skipped", uav=uav, reasons=dict(delta), total=dict(c.skipped))
                self._reported[uav] = Counter(c.skipped)

    async def report_loop(self, period_s: float = 5.0) -> None:
        while True:
            await asyncio.sleep(period_s)
            self.report_skips()

    async def drain(self, timeout_s: float = 10.0) -> None:
        """Wait until every queued frame was handled (end of mission)."""
        with contextlib.suppress(asyncio.TimeoutError):
            await asyncio.wait_for(asyncio.gather(*(q.join() for q in self.queues)), timeout_s)

    def summary(self) -> list[dict[str, Any]]:
        return [{"uav": i, "received": c.received, "stored": c.stored, "dropped": dict(c.dropped),
                 "skipped": dict(c.skipped)} for i, c in enumerate(self.counts)]


def cancel_requested() -> bool:
    """True when the running task was asked to cancel (``Task.cancelling()``), even if the
    ``CancelledError`` got lost on the way (Python 3.11's ``asyncio.wait_for`` can drop one when its
    inner future completes at the same moment)."""
    t = asyncio.current_task()
    return t is not None and hasattr(t, "cancelling") and t.cancelling() > 0
