"""Sparse times dense products on the CPU: ``A x`` for a scipy CSR ``A`` ``(n, m)`` and a
C-contiguous ``x`` ``(m, k)``, the part VAE's operators over ``k = parts x channels`` columns.

scipy's CSR kernel runs on one thread and, built for the baseline x86-64, without wide
vector instructions; the part VAE's products (templates' 5402 vertices, a batch's
2000-4000 columns) are a quarter of a training step. With numba (the ``torch`` extra) the
same loop runs compiled for this CPU, rows split over torch's threads: 2.5-4x faster on 2
cores, and **bit-identical** to scipy (each row sums its entries in the same order; no
fast-math). Without numba, scipy.
"""

import contextlib

import numpy as np
import torch

try:
    import numba
except ImportError:  # the torch extra installs it; scipy is the fallback
    numba = None

__all__ = ["csr_matmul", "compiled", "scipy_only"]

_use_compiled = True


def compiled():
    """True when products run in the compiled kernel (numba importable, not :func:`scipy_only`)."""
    return numba is not None and _use_compiled


@contextlib.contextmanager
def scipy_only():
    """Products in scipy inside the block (the benchmarks and tests compare the two)."""
    global _use_compiled
    before, _use_compiled = _use_compiled, False
    try:
        yield
    finally:
        _use_compiled = before


if numba is not None:

    @numba.njit(parallel=True, cache=True, nogil=True)
    def _csr_matmul_into(indptr, indices, data, x, out):
        for i in numba.prange(len(indptr) - 1):
            row = out[i]
            row[:] = 0
            for p in range(indptr[i], indptr[i + 1]):
                a, src = data[p], x[indices[p]]
                for c in range(row.shape[0]):
                    row[c] += a * src[c]


def csr_matmul(A, x):
    """``A @ x`` as a new C-contiguous array ``(n, k)`` of ``x``'s dtype (``A`` must share it).

    Parameters
    ----------
    A : scipy.sparse.csr_matrix (n, m)
    x : (m, k) ndarray, C-contiguous
    """
    if x.shape[0] != A.shape[1]:
        raise ValueError(f"cannot multiply a matrix of {A.shape[1]} columns by {x.shape[0]} rows")
    if not compiled() or x.ndim != 2 or x.shape[1] < 16 or A.dtype != x.dtype:
        return A @ x
    out = np.empty((A.shape[0], x.shape[1]), dtype=x.dtype)
    numba.set_num_threads(max(1, min(torch.get_num_threads(), numba.config.NUMBA_NUM_THREADS)))
    _csr_matmul_into(A.indptr, A.indices, A.data, x, out)
    return out
