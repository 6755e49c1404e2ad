"""Fixtures of the planning tests: config-built settings and seeded synthetic clouds."""

from __future__ import annotations

import pytest

from n3dr.config import load_config
from n3dr.planning import synthetic as syn
from n3dr.planning.policies import PlannerSettings, settings_from_config


@pytest.fixture
def make_settings():
    def _make(**overrides) -> PlannerSettings:
        cfg = load_config(overrides={k.replace("__", "."): v for k, v in overrides.items()})
        return settings_from_config(cfg)

    return _make


@pytest.fixture(scope="session")
def cylinder():
    """4000 points with exact normals on a 0.15 m x 0.4 m cylinder at the origin (seed 0)."""
    return syn.object_surface(4000, seed=0)

