"""Base class of every configuration section (kept import-light: pydantic only)."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict


class Section(BaseModel):
    """A config section: unknown keys are errors, assignments are validated, every field has a description."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True, frozen=False)
