"""numba kernels compiled on first use (cached on disk), with the numba import kept out of `import keygnet`."""

from __future__ import annotations

import functools
import importlib.util
import sys
from typing import Callable


@functools.cache
def available() -> bool:
    """Whether numba is installed (the callers of compiled kernels fall back to numpy or scipy without it)."""
    return importlib.util.find_spec("numba") is not None


@functools.cache
def compile_kernel(fn: Callable, parallel: bool = True) -> Callable:
    """fn compiled by numba (nopython, parallel unless `parallel` is False, cached beside its module; a few seconds
    the first time).

    fn writes its parallel loops as `for ... in _prange(...)`, `_prange` a global of its module bound to `range`:
    it is rebound to numba.prange here, before compiling (a serial kernel, parallel False, runs them as ranges: for
    loops of many short tasks, where starting threads costs more than it saves).

    Each call runs on torch's thread count (when torch is loaded), and leaves torch's count as it found it: numba's
    OpenMP layer would otherwise run on all cores and set the process's OpenMP count, so torch's too, to that.
    """
    import numba

    fn.__globals__["_prange"] = numba.prange
    kernel = numba.njit(cache=True, parallel=parallel, nogil=True)(fn)

    @functools.wraps(fn)
    def call(*args):
        torch = sys.modules.get("torch")
        if torch is None:
            return kernel(*args)
        n = torch.get_num_threads()
        numba.set_num_threads(max(1, min(n, numba.config.NUMBA_NUM_THREADS)))
        try:
            return kernel(*args)
        finally:
            if torch.get_num_threads() != n:
                torch.set_num_threads(n)

    call.kernel = kernel  # type: ignore[attr-defined]
    return call


def set_threads(n: int) -> None:
    """Use n threads (>= 1) for torch's intra-op work and for the numba kernels alike."""
    import torch

    if n < 1:
        raise ValueError(f"the thread count must be >= 1, got {n}")
    if available():  # numba first: starting its OpenMP layer sets the process's (so torch's) count to all cores
        import numba

        numba.set_num_threads(max(1, min(int(n), numba.config.NUMBA_NUM_THREADS)))
    torch.set_num_threads(int(n))
