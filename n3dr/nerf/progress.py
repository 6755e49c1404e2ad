"""Plain progress lines for the phases after training (held-out evaluation, video, cloud, mesh).

A phase says what it starts (``held-out: 16 views, pose refinement 300 iters, LPIPS alex``), then,
while it runs, one line every :data:`EVERY_S` seconds (``held-out: 7/16 views, 21 s``) and a last
line with its time. The lines go to a ``progress`` callable (``console.print``, the session's
timestamped log); they are plain text, so logs and pipes see them as a terminal does.
"""

from __future__ import annotations

import time
from collections.abc import Callable

ProgressFn = Callable[[str], None]
"""Where progress lines go: one call per line."""

EVERY_S = 12.0
"""Seconds between a running phase's periodic lines (read when a :class:`PhaseProgress` is made)."""


class PhaseProgress:
    """Progress of one phase: ``label: k/total unit, t s`` every ``every_s`` seconds, then a done line.

    ``progress`` None makes every call a no-op (the functions that take one stay quiet by default).
    """

    def __init__(self, progress: ProgressFn | None, label: str, total: int, unit: str,
                 every_s: float | None = None) -> None:
        self.progress = progress
        self.label = label
        self.total = int(total)
        self.unit = unit
        self.every_s = EVERY_S if every_s is None else float(every_s)
        self.t0_s = time.perf_counter()
        self._next_s = self.t0_s + self.every_s

    @property
    def elapsed_s(self) -> float:
        """Seconds since the phase started."""
        return time.perf_counter() - self.t0_s

    def start(self, detail: str = "") -> PhaseProgress:
        """The start line: ``label: total unit[, detail]``; restarts the clock."""
        self.t0_s = time.perf_counter()
        self._next_s = self.t0_s + self.every_s
        self.say(f"{self.total} {self.unit}" + (f", {detail}" if detail else ""))
        return self

    def step(self, done: int, what: str | None = None, total: int | None = None) -> None:
        """``done`` of ``total`` (default the phase's) ``what`` (default its unit) are done; a line when one is due."""
        now = time.perf_counter()
        if self.progress is None or now < self._next_s:
            return
        self._next_s = now + self.every_s
        self.say(f"{done}/{self.total if total is None else total} {what or self.unit}, {now - self.t0_s:.0f} s")

    def done(self, detail: str = "") -> float:
        """The last line: ``label: done in t s[, detail]``; returns the phase's seconds."""
        t = self.elapsed_s
        self.say(f"done in {t:.1f} s" + (f", {detail}" if detail else ""))
        return t

    def say(self, msg: str) -> None:
        """One line ``label: msg`` (nothing without a ``progress`` callable)."""
        if self.progress is not None:
            self.progress(f"{self.label}: {msg}")


def quiet(label: str = "", total: int = 0, unit: str = "") -> PhaseProgress:
    """A :class:`PhaseProgress` that says nothing (the default of the functions that take one)."""
    return PhaseProgress(None, label, total, unit)
