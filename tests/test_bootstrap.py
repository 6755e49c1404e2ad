"""The shared bootstrap is idempotent: a second run changes nothing and is quick."""

from __future__ import annotations

import subprocess
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def test_bootstrap_is_idempotent() -> None:
    stamp = REPO / ".venv" / ".bootstrap-stamp"
    first = subprocess.run([str(REPO / "scripts" / "bootstrap")], capture_output=True, text=True, timeout=900)
    assert first.returncode == 0, first.stderr
    before = (stamp.read_text(), stamp.stat().st_mtime_ns)
    second = subprocess.run([str(REPO / "scripts" / "bootstrap")], capture_output=True, text=True, timeout=300)
    assert second.returncode == 0, second.stderr
    assert "environment up to date" in second.stderr
    assert "installing" not in second.stderr
    assert (stamp.read_text(), stamp.stat().st_mtime_ns) == before
