"""The dashboard renders the daemon's state (checked on a daemon that has not flown: no lab needed)."""

from __future__ import annotations

import io
from pathlib import Path

from rich.console import Console

from n3dr.config import load_config
from n3dr.link.crazyflie import Telemetry
from n3dr.mission.daemon import MissionDaemon
from n3dr.mission.dashboard import PlainStatus, coverage_bars, render, top_down_map
from n3dr.planning.policies import CoverageDecision, RegionScore
from n3dr.session import Session


def _daemon(tmp_path: Path) -> MissionDaemon:
    config = load_config("sim", sets=["mission.object_size_m=[0.5, 0.2, 0.2]"])
    d = MissionDaemon(config, Session.create(tmp_path, "dash"), cache_dir=tmp_path / "cache")
    d.views[0].telemetry = Telemetry(0.0, 0, (-0.66, 0.0, 1.0), 0.0, 3.95, 80, 0, 0)
    d.views[0].state, d.views[0].tel_rate_hz = "scan", 50.0
    d.views[1].state, d.views[1].reason = "lost", "no telemetry for 1.5 s (link lost)"
    d.last_decision = CoverageDecision("algorithm1", tuple(RegionScore(k, s, s, (0, 0, 1), 40.0) for k, s in enumerate((50, 10, 40, 0))),
                                       False, (), (0.0, 0.0, 1.0))
    d.event("sim0: bootstrap → scan")
    return d


def test_dashboard_shows_uavs_coverage_map_and_events(tmp_path: Path) -> None:
    d = _daemon(tmp_path)
    con = Console(record=True, width=170, file=io.StringIO())
    con.print(render(d))
    text = con.export_text()
    for want in ("sim0", "scan", "3.95 V 80%", "50 Hz", "(-0.66, +0.00, 1.00)", "lost (no telemetry", "coverage per region",
                 "R0 [", "τ 40", "top-down", "sim0: bootstrap → scan", "images 0/250"):
        assert want in text, want
    bars = coverage_bars(d)
    assert bars[0].count("█") == 24 and bars[1].count("█") == round(24 * 10 / 40) and bars[3].count("█") == 0
    m = top_down_map(d)
    assert sum(row.count("0") for row in m) >= 2  # UAV 0 (and region 0's label)
    assert any("+" in row for row in m)  # the object centre


def test_plain_status_lines(tmp_path: Path) -> None:
    d = _daemon(tmp_path)
    out = io.StringIO()
    PlainStatus(out).update(d)
    text = out.getvalue()
    assert "event" in text and "sim0 scan" in text and "coverage: 50.00/40" in text


def test_a_region_given_up_by_the_stall_rule_is_shown(tmp_path: Path) -> None:
    d = _daemon(tmp_path)
    regions = tuple(RegionScore(k, s, s, (0, 0, 1), 40.0, covered=True, given_up=k == 3)
                    for k, s in enumerate((50, 45, 40, 12)))
    d.last_decision = CoverageDecision("algorithm1", regions, True, (), (0.0, 0.0, 1.0))
    bars = coverage_bars(d)
    assert "given up (stall rule)" in bars[3] and "given up" not in bars[0]
    assert bars[-1] == "covered: every region reached its threshold or was given up (R3)"
    out = io.StringIO()
    PlainStatus(out).update(d)
    assert "12.00/40 given up covered" in out.getvalue()
