"""What the operator sees during ``n3dr fly``: plain periodic lines, or a rich ``Live`` dashboard.

Both read the daemon's state (:class:`~n3dr.mission.daemon.MissionDaemon`) from the status task;
neither ever blocks the loop (rendering errors are swallowed by the caller). The plain printer is
used when stdout is not a terminal or with ``--no-tui``.
"""

from __future__ import annotations

import math
import sys
from typing import Any, TextIO


def uav_line(d: Any, i: int) -> str:
    v = d.views[i]
    t = v.telemetry
    c = d.recorder.counts[i]
    pos = "pos ?" if t is None else "pos ({:+.2f},{:+.2f},{:.2f}) yaw {:+.0f}°".format(*t.position_m, math.degrees(t.yaw_rad))
    bat = "bat ?" if t is None or t.vbat_v is None else f"bat {t.vbat_v:.2f} V"
    region = "-" if v.region is None else f"R{v.region}"
    return (f"{v.name} {v.state:<15s} {bat} {pos} {region} img {c.received}/{c.stored}/{sum(c.dropped.values())}")


def sfm_line(d: Any) -> str:
    if not d.merges:
        sfm = "sfm: no merge yet"
    else:
        last = d.merges[-1]
        sfm = f"sfm: {last['num_reg']}/{last['num_images']} registered, {last['num_points']} points, merge {last['latency_s']:.1f} s"
    dec = d.last_decision
    if dec is None:
        cov = "coverage: -"
    else:
        cov = "coverage: " + " ".join(
            f"{r.score:.2f}" + (f"/{r.tau:.0f}" if r.tau is not None else "") + (f" {r.seen:.0%}" if r.seen is not None else "")
            + (" given up" if r.given_up else "")
            for r in dec.regions
        ) + (" covered" if dec.terminate else "")
    return f"{sfm} | {cov}"


class PlainStatus:
    """One status block every ``mission.flight.status_period_s``: a line per UAV, SfM and coverage."""

    live = False

    def __init__(self, out: TextIO | None = None) -> None:
        self.out = out or sys.stdout
        self._events_shown = 0

    def update(self, d: Any) -> None:
        w = self.out
        for n, e in list(d.events):
            if n > self._events_shown:
                print(f"event {e}", file=w)
        self._events_shown = d.n_events
        print(f"t={d.elapsed_s():6.1f}s stored {d.recorder.stored_total}/{d.m.image_budget} | {sfm_line(d)}", file=w)
        for i in range(len(d.views)):
            print("  " + uav_line(d, i), file=w)
        w.flush()

    def close(self, d: Any) -> None:
        self.update(d)


class LiveDashboard:
    """The rich ``Live`` dashboard (refreshed by the status task at ``mission.flight.dashboard_hz``)."""

    live = True

    def __init__(self) -> None:
        from rich.console import Console

        self.console = Console()
        self._live: Any = None

    def start(self) -> None:
        from rich.live import Live

        self._live = Live(console=self.console, auto_refresh=False, transient=False, vertical_overflow="crop")
        self._live.start()

    def stop(self) -> None:
        if self._live is not None:
            self._live.stop()
            self._live = None

    def update(self, d: Any) -> None:
        if self._live is not None:
            self._live.update(render(d), refresh=True)

    def close(self, d: Any) -> None:
        return None


def top_down_map(d: Any, width: int = 39, height: int = 15) -> list[str]:
    """A character map of the orbit seen from above: region numbers on the circle, ``+`` the object
    centre, ``#`` the near-RT cloud's extent, the UAVs as their index (``*`` = where it is flying to)."""
    g = d.geom
    cx, cy = g.center_m[0], g.center_m[1]
    half = g.radius_m + 0.35
    grid = [[" "] * width for _ in range(height)]

    def put(x: float, y: float, ch: str) -> None:
        c = int(round((x - cx + half) / (2 * half) * (width - 1)))
        r = int(round((cy + half - y) / (2 * half) * (height - 1)))
        if 0 <= r < height and 0 <= c < width:
            grid[r][c] = ch

    for k in range(120):
        a = 2 * math.pi * k / 120
        put(cx + g.radius_m * math.cos(a), cy + g.radius_m * math.sin(a), "·")
    ext = getattr(d, "cloud_extent", None)
    if ext is not None:
        (x0, y0), (x1, y1) = ext
        for t in range(11):
            f = t / 10
            for x, y in ((x0 + f * (x1 - x0), y0), (x0 + f * (x1 - x0), y1), (x0, y0 + f * (y1 - y0)), (x1, y0 + f * (y1 - y0))):
                put(x, y, "#")
    for k in range(g.regions):
        a = g.offset_rad + 2 * math.pi * k / g.regions  # region boundary
        for f in (1.08, 1.16):
            put(cx + f * g.radius_m * math.cos(a), cy + f * g.radius_m * math.sin(a), "|")
        a = float(g.region_center_azimuth(k))
        x, y = cx + 1.25 * g.radius_m * math.cos(a), cy + 1.25 * g.radius_m * math.sin(a)
        put(x, y, "R")
        put(x + 2 * half / (width - 1), y, str(k % 10))
    put(cx, cy, "+")
    for i, v in enumerate(d.views):
        if v.target is not None:
            put(v.target[0], v.target[1], "*")
        if v.telemetry is not None:
            put(v.telemetry.position_m[0], v.telemetry.position_m[1], str(i))
    return ["".join(row) for row in grid]


def coverage_bars(d: Any, width: int = 24) -> list[str]:
    dec = d.last_decision
    if dec is None:
        return ["no coverage decision yet"]
    out = []
    for r in dec.regions:
        thr = r.tau if r.tau is not None else (dec.threshold or 1.0)
        frac = min(1.0, r.score / thr) if thr else 0.0
        n = int(round(frac * width))
        out.append(f"R{r.index} [{'█' * n}{'·' * (width - n)}] {r.score:.2f}" + (f" / τ {thr:.0f}" if r.tau is not None else f" / {thr:.2f}")
                   + (f", seen {r.seen:.0%}" if r.seen is not None else "") + (", given up (stall rule)" if r.given_up else ""))
    if dec.terminate:
        gone = [r.index for r in dec.regions if r.given_up]
        out.append("covered: every region reached its threshold" if not gone else
                   f"covered: every region reached its threshold or was given up ({', '.join(f'R{k}' for k in gone)})")
    return out


def render(d: Any) -> Any:
    from rich.columns import Columns
    from rich.console import Group
    from rich.panel import Panel
    from rich.table import Table

    t = Table(title=f"n3dr fly — {d.policy} — t = {d.elapsed_s():.0f} s / {d.m.time_limit_s:.0f} s — "
                    f"images {d.recorder.stored_total}/{d.m.image_budget}", expand=False)
    for col in ("UAV", "state", "battery", "link", "position / yaw", "images rx/stored/dropped", "region → next"):
        t.add_column(col)
    for i, v in enumerate(d.views):
        tl = v.telemetry
        c = d.recorder.counts[i]
        bat = "?" if tl is None or tl.vbat_v is None else f"{tl.vbat_v:.2f} V" + (f" {tl.battery_level_pct}%" if tl.battery_level_pct is not None else "")
        link = f"{v.tel_rate_hz:.0f} Hz"
        if d.mocap is not None:
            link += f", mocap {d.mocap.bodies[i].rate_hz:.0f} Hz"
        pos = "?" if tl is None else "({:+.2f}, {:+.2f}, {:.2f}) {:+.0f}°".format(*tl.position_m, math.degrees(tl.yaw_rad))
        nxt = "-" if v.target is None else "({:+.2f}, {:+.2f}, {:.2f})".format(*v.target[:3])
        plan = d.strategy.current[i] if hasattr(d.strategy, "current") else None
        reg = ("-" if v.region is None else f"R{v.region}") + (f" → R{plan.region}" if plan is not None else "") + f" {nxt}"
        why = v.reason if len(v.reason) <= 28 else v.reason[:27] + "…"
        state = v.state + (f" ({why})" if v.reason and v.state in ("lost", "crashed", "grounded", "aborted", "return") else "")
        t.add_row(v.name, state, bat, link, pos, f"{c.received}/{c.stored}/{sum(c.dropped.values())}", reg)
    if d.merges:
        last = d.merges[-1]
        sfm = (f"SfM: {last['num_reg']}/{last['num_images']} registered, {last['num_points']} points, "
               f"last merge {last['latency_s']:.1f} s ({last['trigger']}), {len(d.merges)} merges")
    else:
        sfm = "SfM: waiting for the first merge"
    lat = d.loop_latencies_s
    loop = f"loop latency (last image in → decision): last {lat[-1]:.2f} s" if lat else "loop latency: -"
    cov = Panel("\n".join(coverage_bars(d)), title="coverage per region", expand=False)
    mp = Panel("\n".join(top_down_map(d)), title="top-down: 0/1 UAVs, * next, # cloud, Rk regions", expand=False)
    log = Panel("\n".join(e for _, e in d.events[-7:]) or "-", title="events", expand=True)
    return Group(t, f"{sfm} | {loop}", Columns([mp, cov]), log)
