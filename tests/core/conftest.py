"""Shared fixtures for the ILC core tests: the paper's plant (eq. (20)), its sample time,
reference #1 on the 0.1 s grid, the Butterworth Q (zero-phase and causal) and L = P^-1."""

from __future__ import annotations

import numpy as np
import pytest

from gcs_ilc.core.design import butterworth_q, inverse_l
from gcs_ilc.core.filters import TransferFunction

TS = 0.1
B1 = 0.01241
DEN_P = (0.9829, -1.775, 0.8041)
REF1_WAYPOINTS = ((0.0, 0.0), (5.0, 30.0), (10.0, 30.0), (15.0, -20.0), (25.0, 0.0))


def paper_plant() -> TransferFunction:
    """Eq. (20): P(z) = 0.01241 z^-1 / (0.9829 - 1.775 z^-1 + 0.8041 z^-2)."""
    return TransferFunction([0.0, B1], list(DEN_P))


def reference_1() -> np.ndarray:
    wp = np.asarray(REF1_WAYPOINTS)
    t = np.round(np.arange(0.0, wp[-1, 0] + TS / 2, TS), 10)
    return np.interp(t, wp[:, 0], wp[:, 1])


def rel(a, b) -> float:
    """||a - b|| / ||b|| (Frobenius for matrices)."""
    return float(np.linalg.norm(np.asarray(a) - np.asarray(b)) / np.linalg.norm(b))


@pytest.fixture(scope="session")
def Ts() -> float:
    return TS


@pytest.fixture(scope="session")
def P() -> TransferFunction:
    return paper_plant()


@pytest.fixture(scope="session")
def r1() -> np.ndarray:
    r = reference_1()
    assert r.shape == (251,)
    return r


@pytest.fixture(scope="session")
def N(r1) -> int:
    return r1.size


@pytest.fixture(scope="session")
def e0(P, r1) -> np.ndarray:
    """Trial 0's error e_0 = r - P{r} (s_0 = 0)."""
    return r1 - P.apply(r1)


@pytest.fixture(scope="session")
def Q_zp():
    return butterworth_q(0.6, 2, TS, zero_phase=True)


@pytest.fixture(scope="session")
def Q_causal():
    return butterworth_q(0.6, 2, TS, zero_phase=False)


@pytest.fixture(scope="session")
def L(P):
    """Exact inverse of eq. (20): z A(z^-1) / 0.01241 (one-step lead)."""
    return inverse_l(P)


@pytest.fixture(scope="session")
def L_causal():
    """A causal learning filter: L = A / b1 with lead 0, so P L = z^-1."""
    return TransferFunction(list(DEN_P), [B1])
