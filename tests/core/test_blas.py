"""one_blas_thread: one BLAS thread inside the block, the previous counts restored after it
(nested blocks too), and the same numbers."""

from __future__ import annotations

import numpy as np
from threadpoolctl import threadpool_info

from gcs_ilc.core.blas import one_blas_thread


def _blas_threads() -> list[int]:
    return [lib["num_threads"] for lib in threadpool_info() if lib["user_api"] == "blas"]


def test_one_thread_inside_and_restored_after():
    before = _blas_threads()
    assert before  # numpy's BLAS is seen
    A = np.random.default_rng(0).standard_normal((120, 120))
    ref = np.sort_complex(np.linalg.eigvals(A))
    with one_blas_thread():
        assert set(_blas_threads()) == {1}
        with one_blas_thread():
            assert set(_blas_threads()) == {1}
        assert set(_blas_threads()) == {1}  # the outer block still rules
        got = np.sort_complex(np.linalg.eigvals(A))
    assert _blas_threads() == before
    np.testing.assert_allclose(got, ref, rtol=1e-10, atol=1e-12)
