"""MAVProxy, a real ground station, accepts both real-autopilot personalities: it detects the
vehicle, decodes the mode with the right autopilot's table, lists the mission (ArduPilot's holds
home at seq 0) and arms it. Skipped where MAVProxy is absent (see tests/sitl/test_mavproxy.py)."""

from __future__ import annotations

import subprocess
import time

import pytest

from tests.sitl.mockproc import start_mock
from tests.sitl.test_mavproxy import MAVPROXY

pytestmark = pytest.mark.sitl


@pytest.mark.skipif(MAVPROXY is None, reason="MAVProxy not installed (.ci/run installs it)")
@pytest.mark.parametrize(
    "autopilot,mode,waypoints",
    [("px4", "Mode LOITER", "Requesting 0 waypoints"), ("ardupilot", "STABILIZE", "Requesting 1")],
)
def test_mavproxy_accepts_the_personality(tmp_path, autopilot, mode, waypoints):
    with start_mock("--autopilot", autopilot, "--speedup", "2") as mock:
        proc = subprocess.Popen(
            [
                MAVPROXY,
                f"--master={mock.url_for_pymavlink}",
                "--daemon",
                "--non-interactive",
                f"--state-basedir={tmp_path}",
                "--cmd=wp list; arm throttle",
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        time.sleep(8)
        proc.terminate()
        out = proc.communicate(timeout=20)[0]
        stats = mock.stop()
    assert "Detected vehicle 1:1" in out, out
    assert mode in out, out
    assert waypoints in out, out
    assert "COMPONENT_ARM_DISARM: ACCEPTED" in out, out
    assert stats["arms"] == 1 and stats["rx_msg_MISSION_REQUEST_LIST"] >= 1
