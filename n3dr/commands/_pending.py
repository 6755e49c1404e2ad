"""Shared behaviour of subcommands whose capability is not built yet."""

from __future__ import annotations

from n3dr.errors import NotBuiltError


def not_built(command: str, what: str) -> int:
    """Raise the one-line 'not built yet' error (exit code 2)."""
    raise NotBuiltError(f"`n3dr {command}` is not built yet: {what}")
