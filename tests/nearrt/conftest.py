"""Fixtures of the near-RT SfM tests: a small simulated two-UAV capture, rendered once."""

from __future__ import annotations

from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def sim_capture(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 60-image, two-UAV, 4-section orbit of the printed scene (Loco-noise priors)."""
    from n3dr.sim.dataset import render_orbit_capture

    out = tmp_path_factory.mktemp("nearrt_sim") / "capture"
    return render_orbit_capture(out, n_images=60, n_uavs=2, positioning="loco", seed=0, sections=4)
