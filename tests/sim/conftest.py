"""Fixtures of the virtual-lab tests: labs on free loopback ports, cflib with a temp TOC cache."""

from __future__ import annotations

from collections.abc import Callable, Iterator

import pytest

from n3dr.sim.config import FaultsConfig, SimConfig
from n3dr.sim.lab import VirtualLab


@pytest.fixture(scope="session", autouse=True)
def _cflib_drivers() -> None:
    import cflib.crtp

    cflib.crtp.init_drivers()


@pytest.fixture()
def make_lab() -> Iterator[Callable[..., VirtualLab]]:
    """``make_lab(n_uavs=1, rtf=4.0, faults=None, ..., **sim_fields)`` → a started lab on free ports,
    stopped at the end of the test."""
    labs: list[VirtualLab] = []

    def make(n_uavs: int = 1, rtf: float = 4.0, faults: dict | None = None, positioning: str = "loco",
             cameras: bool = True, truth_dir=None, camera=None, **sim_fields) -> VirtualLab:
        sim = SimConfig(real_time_factor=rtf, faults=FaultsConfig(**(faults or {})), **sim_fields)
        lab = VirtualLab(sim, n_uavs=n_uavs, positioning=positioning, crtp_ports=[0] * n_uavs,
                         cpx_ports=[0] * n_uavs, cameras=cameras, truth_dir=truth_dir, camera=camera)
        lab.start()
        labs.append(lab)
        return lab

    yield make
    for lab in labs:
        lab.stop()
