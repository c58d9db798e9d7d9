"""keygnet.jit: numba kernels compiled once, their parallel loops bound to numba.prange."""

from __future__ import annotations

import numpy as np

from keygnet import jit

_prange = range


def _row_sums(a):  # compiled below
    out = np.zeros(a.shape[0])
    for i in _prange(a.shape[0]):
        out[i] = a[i].sum()
    return out


def test_compile_kernel_compiles_once_and_runs_in_parallel():
    assert jit.available()
    k = jit.compile_kernel(_row_sums)
    assert jit.compile_kernel(_row_sums) is k
    a = np.arange(12.0).reshape(4, 3)
    np.testing.assert_array_equal(k(a), a.sum(1))
    import numba

    assert _row_sums.__globals__["_prange"] is numba.prange
