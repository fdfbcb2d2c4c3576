"""core.student_t against scipy.stats, which the noise-robust rule no longer imports."""

from __future__ import annotations

import math
import subprocess
import sys

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats

from gcs_ilc.core.student_t import normal_sf, t_isf, t_pdf, t_sf

levels = st.floats(0.01, 20.0)  # z of the one-sided test; p = P(Z > z) down to 3e-89


@settings(max_examples=400, deadline=None)
@given(z=levels, dof=st.integers(1, 100))
def test_quantile_matches_scipy_for_the_rules_degrees_of_freedom(z, dof):
    """t_{dof} at the one-sided level of z, as _t_over_z asks for it: within 1e-12."""
    p = normal_sf(z)
    assert p == pytest.approx(float(stats.norm.sf(z)), rel=1e-14)
    assert t_isf(p, dof) == pytest.approx(float(stats.t.isf(p, dof)), rel=1e-12)


@settings(max_examples=100, deadline=None)
@given(z=levels, dof=st.integers(101, 100_000))
def test_quantile_matches_scipy_for_many_degrees_of_freedom(z, dof):
    """Gamma's ratio from its asymptotic series, x's logarithm by log1p: within 1e-11 up to
    10^5 (lgamma's difference alone lost digits: 1.5e-10 at dof = 80770)."""
    p = normal_sf(z)
    assert t_isf(p, dof) == pytest.approx(float(stats.t.isf(p, dof)), rel=1e-11)


@settings(max_examples=200, deadline=None)
@given(p=st.floats(1e-12, 1.0 - 1e-12), dof=st.integers(1, 60))
def test_quantile_over_the_whole_range_inverts_the_survival_function(p, dof):
    """Below and above one half (where it is -t_isf(1 - p)), against scipy and sf(t)."""
    t = t_isf(p, dof)
    assert t == pytest.approx(float(stats.t.isf(p, dof)), rel=1e-11, abs=1e-14)
    if t >= 0.0:
        assert t_sf(t, dof) == pytest.approx(p, rel=1e-11)


@settings(max_examples=200, deadline=None)
@given(t=st.floats(0.0, 1e3), dof=st.integers(1, 1000))
def test_survival_function_and_density_match_scipy(t, dof):
    assert t_sf(t, dof) == pytest.approx(float(stats.t.sf(t, dof)), rel=1e-10, abs=1e-300)
    assert t_pdf(t, dof) == pytest.approx(float(stats.t.pdf(t, dof)), rel=1e-10, abs=1e-300)


def test_closed_forms_and_the_median():
    assert t_isf(0.25, 1) == pytest.approx(1.0, rel=1e-15)  # tan(pi / 4)
    assert t_isf(0.5, 7) == 0.0
    # dof = 2: P(T > t) = (1 - t / sqrt(2 + t^2)) / 2, so t = 2 at p = (1 - 2 / sqrt(6)) / 2
    assert t_isf((1.0 - 2.0 / math.sqrt(6.0)) / 2.0, 2) == pytest.approx(2.0, rel=1e-14)


@pytest.mark.parametrize("p, dof", [(0.0, 3), (1.0, 3), (-0.1, 3), (0.1, 0), (0.1, 2.5)])
def test_bad_arguments_are_refused(p, dof):
    with pytest.raises(ValueError):
        t_isf(p, dof)


def test_the_noise_robust_rule_does_not_import_scipy():
    """What made trial 1 wait 0.75 s in every campaign: scipy.stats imported on first use."""
    code = (
        "import sys\n"
        "import numpy as np\n"
        "from gcs_ilc.core.learning import LearningLaw, effective_noise_std\n"
        "law = LearningLaw(None, None, None)\n"
        "errors = [np.full(50, 1.0), np.full(50, 1.1), np.full(50, 0.9)]\n"
        "assert effective_noise_std(law, errors) > 0.0\n"
        "print(sorted(m for m in sys.modules if m == 'scipy' or m.startswith('scipy.')))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    ).stdout
    assert out.strip() == "[]"
