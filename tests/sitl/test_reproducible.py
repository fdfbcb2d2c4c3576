"""Reproducible decisions (eq. (6) and the noise-robust rules must not be decided by rounding):
``simulate`` and ``fly`` make the same decisions under the noise-robust rules. (Two lockstep
``fly`` runs are not yet sample-identical: the vehicle's state at rest differs by ~1e-11 deg
between runs, and seeded mock noise differs; that is the link's and the mock's to fix.)"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from gcs_ilc.cli import main
from gcs_ilc.runs import RunFolder

pytestmark = pytest.mark.sitl

SHORT = Path(__file__).resolve().parents[1] / "data" / "short.yaml"
# Five trials: the averaged rule decides at trial 4 (its Δ term refused by the bounds, the law
# frozen; `gcs-ilc simulate` of these settings); later trials only repeat "converged".
ROBUST = [
    "--set",
    "ilc.compensator.design=2",
    "--set",
    "ilc.noise_robust=true",
    "--set",
    "ilc.trials=5",
    "--set",
    "vehicle.lockstep=true",
]


def _run(command, out, *extra):
    assert main([command, str(SHORT), "--out", str(out), "--quiet", *ROBUST, *extra]) == 0
    return [t for t in RunFolder.open(out).trials() if t.valid]


def _decisions(trials):
    return [(t.converged, t.law_updated, t.notes) for t in trials]


def test_simulate_and_fly_decide_alike_under_the_noise_robust_rules(tmp_path):
    """Noise-free (the wire's float32 rounding only): the averaged rule and the bounds' refusal
    of the Δ term decide at the same trials in fly and simulate."""
    flown = _run("fly", tmp_path / "fly")
    sim = _run("simulate", tmp_path / "sim")
    assert _decisions(flown) == _decisions(sim)
    assert sim[-1].converged  # decided (the default bounds then refuse the term)
    for f, s in zip(flown, sim, strict=True):
        np.testing.assert_allclose(f.response_deg, s.response_deg, rtol=0, atol=1e-6)
