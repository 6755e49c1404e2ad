"""Firmware log timestamps → host time (``FirmwareClock``): transport jitter and bursts removed."""

from __future__ import annotations

import numpy as np
import pytest

from n3dr.link.crazyflie import FirmwareClock


def test_jittered_and_bunched_arrivals_keep_their_true_place_in_time() -> None:
    rng = np.random.default_rng(0)
    clock = FirmwareClock()
    offset_s = 1234.5  # host monotonic minus firmware clock
    errs = []
    for k in range(1000):  # 50 Hz for 20 s
        ts_ms = 20 * k
        delay = 0.002 + rng.exponential(0.004)  # radio + host scheduling: 2 ms at best, a tail of late ones
        if 500 <= k < 510:
            delay += 0.2 - 0.02 * (k - 500)  # a 0.2 s stall: ten samples arrive together at its end
        t_host = clock.host_time(offset_s + ts_ms / 1000 + delay, ts_ms)
        if k >= 50:  # after the first second the window holds a near-minimal delay
            errs.append(t_host - (offset_s + ts_ms / 1000))
    errs = np.array(errs)
    # every sample lands within the least transport delay (2 ms) plus a little of the tail, the
    # bunched ones included (stamped at arrival they would be off by up to 0.2 s)
    assert np.all(errs >= 0.0) and np.all(errs < 0.004), (errs.min(), errs.max())


def test_24_bit_wrap_and_firmware_reboot() -> None:
    clock = FirmwareClock()
    wrap = FirmwareClock.WRAP_MS
    t0 = 100.0
    ts = wrap - 40
    assert clock.host_time(t0, ts) == pytest.approx(t0)
    assert clock.host_time(t0 + 0.02, ts + 20) == pytest.approx(t0 + 0.02)
    assert clock.host_time(t0 + 0.04, (ts + 40) % wrap) == pytest.approx(t0 + 0.04)  # wrapped to 0: no jump
    assert clock.host_time(t0 + 0.06, (ts + 60) % wrap) == pytest.approx(t0 + 0.06)
    # a reboot: the firmware clock restarts at 0 — the old offset no longer applies
    assert clock.host_time(t0 + 5.0, 0) == pytest.approx(t0 + 5.0)
    assert clock.host_time(t0 + 5.02, 20) == pytest.approx(t0 + 5.02)
