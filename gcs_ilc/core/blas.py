"""One BLAS thread for the analysis' small dense problems.

The finite-trial analysis solves dense problems of a few hundred unknowns (eigenvalues of the
300- and 600-sample trials, LU of the lifted maps in ``compensator: auto``). At that size a
second OpenBLAS thread gains nothing on an idle machine, and on a loaded one its threads spin
waiting for each other: measured on the shared 2-core machine at load 6, a 300 x 300
eigenproblem took 0.9-1.9 s with two threads and 0.16 s with one, and the cluster's spectral
radius of a 251-sample trial 0.9 s of CPU against 0.19 s. :func:`one_blas_thread` limits the
OpenBLAS libraries numpy and scipy load (through threadpoolctl when it is installed, else by
the libraries' own ``*_set_num_threads`` entry points) and restores them afterwards; where
neither is found it does nothing.
"""

from __future__ import annotations

import ctypes
import functools
import glob
import os
import threading
from contextlib import contextmanager

__all__ = ["one_blas_thread", "single_threaded"]

_LOCK = threading.RLock()
_DEPTH = 0


@functools.cache
def _openblas_handles() -> tuple:
    """(get, set) pairs of the OpenBLAS builds bundled with numpy and scipy."""
    import numpy
    import scipy

    out = []
    for pkg in (numpy, scipy):
        libs = os.path.join(os.path.dirname(os.path.dirname(pkg.__file__)), f"{pkg.__name__}.libs")
        for path in sorted(glob.glob(os.path.join(libs, "*openblas*.so*"))):
            try:
                lib = ctypes.CDLL(path, mode=ctypes.RTLD_GLOBAL)
            except OSError:
                continue
            for suffix in ("64_", "", "_64_"):
                get = getattr(lib, f"scipy_openblas_get_num_threads{suffix}", None)
                put = getattr(lib, f"scipy_openblas_set_num_threads{suffix}", None)
                if get is not None and put is not None:
                    get.restype = ctypes.c_int
                    put.argtypes = [ctypes.c_int]
                    out.append((get, put))
                    break
    return tuple(out)


@contextmanager
def one_blas_thread():
    """Within the block, numpy's and scipy's BLAS use one thread (nested blocks: the outer one
    restores)."""
    global _DEPTH
    with _LOCK:
        _DEPTH += 1
        outer = _DEPTH == 1
    limiter = None
    saved = []
    try:
        if outer:
            try:
                from threadpoolctl import threadpool_limits

                limiter = threadpool_limits(limits=1, user_api="blas")
            except ImportError:
                for get, put in _openblas_handles():
                    saved.append((put, int(get())))
                    put(1)
        yield
    finally:
        if limiter is not None:
            limiter.restore_original_limits()
        for put, n in saved:
            put(n)
        with _LOCK:
            _DEPTH -= 1


def single_threaded(fn):
    """Decorator: ``fn`` runs inside :func:`one_blas_thread`."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with one_blas_thread():
            return fn(*args, **kwargs)

    return wrapper
