"""Typed errors of the coverage manager."""

from __future__ import annotations

from n3dr.errors import N3drError


class PlanningError(N3drError):
    """No safe, feasible plan exists for the given orbit, UAVs and limits (or the inputs contradict each other)."""
