"""The hash encoding's CPU kernel (``hashgrid_cpu.cpp``), built on first use with torch's JIT loader.

The kernel does what :class:`~n3dr.nerf.encodings.HashEncoding` does in pure torch — same
indices, weights and level masking — in one pass per point and level (forward) and one
scatter per level (backward, with the position gradient the camera optimiser needs), instead
of ~20 tensor-wide passes over (N, L, 8) intermediates. Built once into torch's extension
cache (``TORCH_EXTENSIONS_DIR``, default ``~/.cache/torch_extensions``; ``scripts/bootstrap``
builds it) with the system C++ compiler; where no compiler is available, or with
``N3DR_NERF_KERNELS=torch``, the pure-torch path is used and a one-line notice says so.

    python -m n3dr.nerf.cpu_kernels      # build (or load) the kernel and check it against torch
"""

from __future__ import annotations

import os
import sys
import threading
import time
from pathlib import Path

import torch
from torch import Tensor

_SOURCE = Path(__file__).with_name("hashgrid_cpu.cpp")
_lock = threading.Lock()
_state: dict = {"ext": None, "tried": False, "error": None}


def kernels_enabled() -> bool:
    """False when ``N3DR_NERF_KERNELS=torch`` asks for the pure-torch encoding."""
    return os.environ.get("N3DR_NERF_KERNELS", "auto").lower() not in ("torch", "off", "0", "no")


def hashgrid_ext(verbose: bool = False):
    """The compiled extension module, or None (disabled, or the build failed: see :func:`build_error`)."""
    if not kernels_enabled():
        return None
    with _lock:
        if _state["tried"]:
            return _state["ext"]
        _state["tried"] = True
        try:
            from torch.utils.cpp_extension import load

            flags = ["-O3", "-fopenmp"]
            t0 = time.perf_counter()
            _state["ext"] = load(name="n3dr_hashgrid_cpu", sources=[str(_SOURCE)], extra_cflags=flags,
                                 extra_ldflags=["-fopenmp"], verbose=verbose)
            if time.perf_counter() - t0 > 5.0:
                print(f"n3dr: built the CPU hash-grid kernel in {time.perf_counter() - t0:.0f} s "
                      "(cached for later runs)", file=sys.stderr)
        except Exception as e:  # no compiler / headers: fall back to pure torch, say so once
            _state["error"] = f"{type(e).__name__}: {str(e).strip().splitlines()[-1] if str(e).strip() else ''}"
            print(f"n3dr: the CPU hash-grid kernel is unavailable ({_state['error']}); using the pure-torch "
                  "encoding (slower)", file=sys.stderr)
        return _state["ext"]


def build_error() -> str | None:
    return _state["error"]


class HashEncodeCPU(torch.autograd.Function):
    """Autograd wrapper: x (N, 3) in [0, 1], table (L T, 2) → features (N, 2 L)."""

    @staticmethod
    def forward(ctx, x: Tensor, table: Tensor, res: Tensor, level_weights: Tensor, n_dense: int,
                table_size: int) -> Tensor:  # type: ignore[override]
        ext = hashgrid_ext()
        x = x.contiguous()
        lw = level_weights.contiguous()
        ctx.save_for_backward(x, table, res, lw)
        ctx.n_dense, ctx.table_size = n_dense, table_size
        return ext.forward(x, table.detach(), res, lw, n_dense, table_size)

    @staticmethod
    def backward(ctx, grad: Tensor):  # type: ignore[override]
        x, table, res, lw = ctx.saved_tensors
        need_x = bool(ctx.needs_input_grad[0])
        g_table, g_x = hashgrid_ext().backward(grad.contiguous().float(), x, table.detach(), res, lw,
                                               ctx.n_dense, ctx.table_size, need_x)
        return (g_x if need_x else None), g_table, None, None, None, None


def main() -> int:
    from n3dr.nerf.encodings import HashEncoding

    t = time.perf_counter()
    ext = hashgrid_ext(verbose="-v" in sys.argv)
    if ext is None:
        print(f"kernel unavailable: {build_error() or 'disabled by N3DR_NERF_KERNELS'}")
        return 1
    print(f"kernel ready in {time.perf_counter() - t:.1f} s")
    torch.manual_seed(0)
    enc = HashEncoding(12, 2, 15, 16, 512, init_scale=0.5)
    x = torch.rand(4096, 3)
    with torch.no_grad():
        a = enc(x, use_kernel=True)
        b = enc(x, use_kernel=False)
    err = float((a - b).abs().max())
    print(f"max |kernel - torch| = {err:.2e}")
    return 0 if err < 1e-4 else 1


if __name__ == "__main__":
    sys.exit(main())
