"""Typed errors of the virtual lab."""

from __future__ import annotations

from n3dr.errors import N3drError


class SimError(N3drError):
    """The virtual lab cannot do what was asked (bad scene, port in use, bad fault spec...)."""
