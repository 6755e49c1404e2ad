"""Helpers shared by the virtual-lab tests (imported as a plain module: tests/sim is on sys.path)."""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable


@contextlib.contextmanager
def connected(uri: str, cache_dir: str):
    """A real cflib SyncCrazyflie over udp://, TOC cache in ``cache_dir``."""
    from cflib.crazyflie import Crazyflie
    from cflib.crazyflie.syncCrazyflie import SyncCrazyflie

    with SyncCrazyflie(uri, cf=Crazyflie(rw_cache=cache_dir)) as scf:
        scf.wait_for_params()
        yield scf


def wait_until(pred: Callable[[], bool], timeout_s: float, poll_s: float = 0.02) -> bool:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if pred():
            return True
        time.sleep(poll_s)
    return pred()
