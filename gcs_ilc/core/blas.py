"""One BLAS thread for the analysis' small dense problems.

The finite-trial analysis solves dense problems of a few hundred unknowns (eigenvalues of the
300- and 600-sample trials, LU of the lifted maps in ``compensator: auto``). At that size a
second OpenBLAS thread gains nothing on an idle machine, and on a loaded one its threads spin
waiting for each other: measured on the shared 2-core machine at load 6, a 300 x 300
eigenproblem took 0.9-1.9 s with two threads and 0.16 s with one, and the cluster's spectral
radius of a 251-sample trial 0.9 s of CPU against 0.19 s. :func:`one_blas_thread` limits the
BLAS libraries numpy and scipy load (through threadpoolctl, which finds them in the process
whatever their build) and restores them afterwards.
"""

from __future__ import annotations

import functools
import threading
from contextlib import contextmanager

from threadpoolctl import threadpool_limits

__all__ = ["one_blas_thread", "single_threaded"]

_LOCK = threading.RLock()
_DEPTH = 0


@contextmanager
def one_blas_thread():
    """Within the block, numpy's and scipy's BLAS use one thread (nested blocks: the outer one
    restores)."""
    global _DEPTH
    with _LOCK:
        _DEPTH += 1
        outer = _DEPTH == 1
    limiter = threadpool_limits(limits=1, user_api="blas") if outer else None
    try:
        yield
    finally:
        if limiter is not None:
            limiter.restore_original_limits()
        with _LOCK:
            _DEPTH -= 1


def single_threaded(fn):
    """Decorator: ``fn`` runs inside :func:`one_blas_thread`."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with one_blas_thread():
            return fn(*args, **kwargs)

    return wrapper
