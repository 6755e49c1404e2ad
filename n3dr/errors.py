"""Typed errors. Every error the user can cause derives from :class:`N3drError`.

The CLI turns an ``N3drError`` into one line on stderr (``error: <message>``) and
exit code 2, never a traceback. Messages say what is wrong and what to do.
"""

from __future__ import annotations


class N3drError(Exception):
    """Base class of every error n3dr raises on purpose."""

    exit_code: int = 2

    def __init__(self, message: str, *, hint: str | None = None) -> None:
        super().__init__(message)
        self.message = message
        self.hint = hint

    def one_line(self) -> str:
        text = self.message.replace("\n", " ")
        return f"{text} ({self.hint})" if self.hint else text


class ConfigError(N3drError):
    """A configuration file, ``--set`` override or flag is invalid."""


class SessionError(N3drError):
    """A session folder is missing, malformed, or a record points outside it."""


class InputError(N3drError):
    """An input file (image, model, point cloud, dataset) is missing or unusable."""


class NotBuiltError(N3drError):
    """A capability that the CLI names but that is not implemented yet."""
