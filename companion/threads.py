"""One numerical thread per process: ``single_threaded_numerics()`` before numpy is imported.

numpy and scipy link OpenBLAS, which starts a worker thread per core and lets the workers spin on the other
core for a while after every threaded BLAS/LAPACK call. A companion (and a benchmark beside it) does small
linear algebra between single-threaded NLP solves, so a spinning worker only takes CPU from the other
processes on the machine (and, measured per process, makes the CPU time exceed the wall time). The entry
points (``python -m companion``, ``scripts/bench.py``) call this first; a value already set in the
environment (e.g. ``OPENBLAS_NUM_THREADS=2``) is kept. It must run before numpy loads: afterwards the
thread pools exist and these variables have no effect.
"""
from __future__ import annotations

import os

THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def single_threaded_numerics(environ=os.environ) -> dict[str, str]:
    """Set each of ``THREAD_VARIABLES`` to ``"1"`` in ``environ`` unless it is already set; returns them."""
    for name in THREAD_VARIABLES:
        environ.setdefault(name, "1")
    return {name: environ[name] for name in THREAD_VARIABLES}
