"""MAVProxy, a real ground station, accepts both real-autopilot personalities: it detects the
vehicle, decodes the mode with the right autopilot's table, lists the mission (ArduPilot's holds
home at seq 0) and arms it. Skipped where MAVProxy is absent (see tests/sitl/test_mavproxy.py)."""

from __future__ import annotations

import pytest

from tests.sitl.mockproc import start_mock
from tests.sitl.test_mavproxy import MAVPROXY, run_mavproxy

pytestmark = pytest.mark.sitl


@pytest.mark.skipif(MAVPROXY is None, reason="MAVProxy not installed (.ci/run installs it)")
@pytest.mark.parametrize(
    "autopilot,mode,waypoints",
    [("px4", "Mode LOITER", "Requesting 0 waypoints"), ("ardupilot", "STABILIZE", "Requesting 1")],
)
def test_mavproxy_accepts_the_personality(tmp_path, autopilot, mode, waypoints):
    expected = ("Detected vehicle 1:1", mode, waypoints, "COMPONENT_ARM_DISARM: ACCEPTED")
    with start_mock("--autopilot", autopilot, "--speedup", "2") as mock:
        out = run_mavproxy(mock.url_for_pymavlink, tmp_path, *expected)
        stats = mock.stop()
    for text in expected:
        assert text in out, (text, out)
    assert stats["arms"] == 1 and stats["rx_msg_MISSION_REQUEST_LIST"] >= 1
