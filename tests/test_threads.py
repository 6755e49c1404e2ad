"""One BLAS thread in the event-loop processes (n3dr.threads): the lab and the daemon."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

# a numpy product large enough for OpenBLAS to split it over its pool, then the process's threads
_PROBE = (
    "import os, sys; {pin}"
    "import numpy as np; a = np.ones((80000, 3)); b = a @ np.eye(3); "
    "print(len(os.listdir('/proc/self/task')))"
)


def _threads(pin: str) -> int:
    env = {k: v for k, v in os.environ.items() if k not in ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "OMP_NUM_THREADS")}
    r = subprocess.run([sys.executable, "-c", _PROBE.format(pin=pin)], capture_output=True, text=True, env=env, timeout=60)
    assert r.returncode == 0, r.stderr
    return int(r.stdout.strip())


def test_pinning_before_numpy_leaves_a_single_thread() -> None:
    # pinned: the interpreter's own thread only; unpinned OpenBLAS starts one per core (at least as many)
    pinned = _threads("from n3dr.threads import pin_blas_threads; assert pin_blas_threads(); ")
    assert pinned == 1
    assert _threads("") >= pinned


def test_pinning_after_numpy_says_it_is_too_late() -> None:
    r = subprocess.run([sys.executable, "-c", "import numpy; from n3dr.threads import pin_blas_threads; print(pin_blas_threads())"],
                       capture_output=True, text=True, timeout=60)
    assert r.stdout.strip() == "False", r.stderr


@pytest.mark.parametrize(("command", "pinned"), [("sim", True), ("fly", True), ("plan", False)])
def test_the_cli_pins_the_event_loop_commands_before_numpy_loads(command: str, pinned: bool) -> None:
    # the command's run() is replaced by a probe: what does it find when it starts?
    probe = (
        "import importlib, os, sys; from n3dr import cli; "
        f"m = importlib.import_module(cli.COMMANDS[{command!r}]); "
        "m.run = lambda a, c: print(os.environ.get('OPENBLAS_NUM_THREADS'), 'numpy' in sys.modules) or 0; "
        f"sys.exit(cli.main([{command!r}] + ({command!r} == 'plan') * ['--cloud', 'x.ply']))"
    )
    env = {k: v for k, v in os.environ.items() if k not in ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")}
    r = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, env=env, timeout=60)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == (["1", "False"] if pinned else ["None", "False"])
