"""one_blas_thread: one BLAS thread inside the block, the previous counts restored after it
(nested blocks too), and the same numbers."""

from __future__ import annotations

import numpy as np

from gcs_ilc.core.blas import _openblas_handles, one_blas_thread


def test_one_thread_inside_and_restored_after():
    before = [get() for get, _ in _openblas_handles()]
    A = np.random.default_rng(0).standard_normal((120, 120))
    ref = np.sort_complex(np.linalg.eigvals(A))
    with one_blas_thread():
        assert all(get() == 1 for get, _ in _openblas_handles())
        with one_blas_thread():
            assert all(get() == 1 for get, _ in _openblas_handles())
        assert all(get() == 1 for get, _ in _openblas_handles())  # the outer block still rules
        got = np.sort_complex(np.linalg.eigvals(A))
    assert [get() for get, _ in _openblas_handles()] == before
    np.testing.assert_allclose(got, ref, rtol=1e-10, atol=1e-12)
