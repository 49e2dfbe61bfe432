"""One thread per process for the numeric libraries, set in one place (:func:`pin_threads`).

Our arrays are small (a batch of a few thousand agent rows, MLPs of two 64-128 wide layers): on
a 2-core machine a BLAS, OpenMP or torch pool costs more in hand-offs than it gains (measured for
torch's small MLPs: ~20x slower at the default thread count), and parallel work is the sweep's
processes. A variable the user has set is kept.
"""

from __future__ import annotations

import os

__all__ = ["THREAD_VARIABLES", "pin_threads"]

THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS")
"""The pools' sizes as the libraries read them (at their import: set before it)."""


def pin_threads(torch: bool = False) -> None:
    """Each of :data:`THREAD_VARIABLES` to 1 unless the user set it; with ``torch``, torch's
    intra-op pool to one thread too (imports torch)."""
    for var in THREAD_VARIABLES:
        os.environ.setdefault(var, "1")
    if torch:
        import torch as _torch

        _torch.set_num_threads(1)
