"""Which pool images each image is matched against (``pool.match_partners``)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from n3dr.errors import InputError
from n3dr.evaluate.pool import PoolImage, PoolSpec, match_partners


def _ring(n: int, uav: int, start_deg: float) -> list[PoolImage]:
    eye = np.eye(4)
    return [PoolImage(f"uav{uav}/{k:05d}.png", uav, 0, k, math.radians((start_deg + 360.0 * k / n) % 360.0),
                      (0.0, 0.0, 1.0), 0.0, eye, eye, "") for k in range(n)]


def _offsets(images: list[PoolImage], i: int, partners: list[int], uav: int) -> list[float]:
    d = [math.degrees((images[j].azimuth_rad - images[i].azimuth_rad + math.pi) % (2 * math.pi) - math.pi)
         for j in partners if images[j].uav == uav]
    return sorted(round(x, 6) for x in d)


def test_window_matches_every_pair_up_to_the_offsets_and_offsets_only_the_nearest():
    images = _ring(100, 0, 0.0) + _ring(100, 1, 180.0)  # 3.6 deg apart, the second UAV opposite
    i = 0
    win = match_partners(images, i, PoolSpec(match_rule="window"))
    own = _offsets(images, i, win, 0)
    # own ring: every image within 35 deg + half a step (1.8): 21.6 deg and 32.4 deg included, 39.6 not
    assert own == [round(3.6 * k, 6) for k in range(-10, 11) if k != 0]
    other = _offsets(images, i, win, 1)
    assert other == [round(3.6 * k, 6) for k in range(-2, 3)]  # within 8 + 1.8 deg on the other UAV's ring
    off = match_partners(images, i, PoolSpec(match_rule="offsets"))
    own_o = _offsets(images, i, off, 0)
    # nearest image to 4, 8, 12, 18, 25, 35 deg on each side: 21.6 deg (a 30-image subsample's step) is missing
    assert own_o == sorted([round(s * x, 6) for s in (1, -1) for x in (3.6, 7.2, 10.8, 18.0, 25.2, 36.0)])
    assert set(off) < set(win)
    with pytest.raises(InputError, match="match_rule"):
        match_partners(images, i, PoolSpec(match_rule="all"))


def test_pool_key_names_the_orbit_and_keeps_old_pools():
    import hashlib
    import json

    off = PoolSpec()
    old_fields = {k: v for k, v in off.__dict__.items() if k != "top_ring"}  # a pool rendered before top_ring existed
    old_key = f"printed-{hashlib.sha1(json.dumps(old_fields, sort_keys=True).encode()).hexdigest()[:10]}"
    assert off.top_ring == "off" and off.key() == old_key  # the paper's level circles: cached pools stay valid
    assert PoolSpec(top_ring="auto").key() != off.key()  # the product's orbit is another pool
