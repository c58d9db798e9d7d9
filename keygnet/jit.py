"""numba kernels compiled on first use (cached on disk), with the numba import kept out of `import keygnet`."""

from __future__ import annotations

import functools
import importlib.util
from typing import Callable


@functools.cache
def available() -> bool:
    """Whether numba is installed (the callers of compiled kernels fall back to numpy or scipy without it)."""
    return importlib.util.find_spec("numba") is not None


@functools.cache
def compile_kernel(fn: Callable) -> Callable:
    """fn compiled by numba (nopython, parallel, cached beside its module; a few seconds the first time).

    fn writes its parallel loops as `for ... in _prange(...)`, `_prange` a global of its module bound to `range`:
    it is rebound to numba.prange here, before compiling.
    """
    import numba

    fn.__globals__["_prange"] = numba.prange
    return numba.njit(cache=True, parallel=True, nogil=True)(fn)
