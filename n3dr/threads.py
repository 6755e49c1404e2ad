"""Thread pools of the numeric libraries in n3dr's event-loop processes.

OpenBLAS (numpy's BLAS here) starts one thread per core when numpy is imported and, after each
call large enough to be split, keeps them spinning for a while before they sleep. A process that
does a few mid-sized matrix products per frame — the virtual lab's renderer (a (H·W, 3) × (3, 3)
product per view), the daemon's geometry — so keeps a second core busy doing nothing. Measured
(2 cores, the lab with both cameras streaming at 5 fps, no other load): 0.97 cores with the
default pool, 0.47 with one BLAS thread; the renderer's own time per frame is the same (35 ms).
On 2 cores that half core is what the live SfM's workers wait for.
"""

from __future__ import annotations

import os
import sys

BLAS_THREAD_ENV = ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
"""BLAS pool sizes pinned by :func:`pin_blas_threads` (not ``OMP_NUM_THREADS``: torch and
COLMAP size their own pools from it)."""

ALL_THREAD_ENV = ("OMP_NUM_THREADS", *BLAS_THREAD_ENV, "NUMEXPR_NUM_THREADS")
"""Every pool size :func:`single_thread_env` pins (the SfM pool's worker processes)."""


def pin_blas_threads() -> bool:
    """One BLAS thread in this process and its children, unless the environment already sets one.

    Must run before numpy is first imported (OpenBLAS reads it when it loads). Returns whether it
    was in time.
    """
    for k in BLAS_THREAD_ENV:
        os.environ.setdefault(k, "1")
    return "numpy" not in sys.modules


def single_thread_env() -> None:
    """Every numeric library of this process on one thread (call before importing them)."""
    for k in ALL_THREAD_ENV:
        os.environ[k] = "1"
