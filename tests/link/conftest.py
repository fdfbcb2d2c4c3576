"""Fixtures for link tests that fly the real sitl-mock process."""

import numpy as np
import pytest
from scipy.signal import lfilter

from tests.sitl.mockproc import start_mock

PLANT_NUM = (0.0, 0.01241)
PLANT_DEN = (0.9829, -1.775, 0.8041)
KEY_HEX = "8f1e2d3c4b5a69788796a5b4c3d2e1f00f1e2d3c4b5a69788796a5b4c3d2e1f0"


def expected_heading(commands_deg, h0_deg):
    """The contract: heading - h0 = P{commands - h0} from zero state (continuous degrees)."""
    u = np.asarray(commands_deg, dtype=float)
    return lfilter(PLANT_NUM, PLANT_DEN, u - h0_deg) + h0_deg


def unwrap_near(wrapped_deg, near_deg):
    """Continuous degrees: each wrapped value moved by whole turns next to ``near_deg``."""
    w = np.asarray(wrapped_deg, dtype=float)
    return near_deg + (np.mod(w - near_deg + 180.0, 360.0) - 180.0)


@pytest.fixture
def mock_factory():
    """``mock_factory(*args)`` starts a sitl-mock; all are stopped and cleaned at teardown."""
    started = []

    def start(*args):
        m = start_mock(*args)
        started.append(m)
        return m

    yield start
    for m in started:
        m.cleanup()


@pytest.fixture
def key_file(tmp_path):
    p = tmp_path / "signing.key"
    p.write_text(KEY_HEX + "\n")
    return p
