"""MAVProxy, a real ground station, accepts sitl-mock as a PX4 vehicle.

MAVProxy is not a dependency of gcs-ilc (its full install pulls in ~1 GB of GUI and vision
libraries); `.ci/run` installs it without those (`pip install --no-deps MAVProxy`, which is
enough for its console in daemon mode). Skipped, with the reason, where it is absent.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.missions import IDEAL_DEFAULT
from tests.sitl.mockproc import start_mock

pytestmark = pytest.mark.sitl

MAVPROXY = shutil.which("mavproxy.py", path=str(Path(sys.executable).parent)) or shutil.which(
    "mavproxy.py"
)
DEFAULT = IDEAL_DEFAULT  # the default mission on the ideal vehicle, upload transport


@pytest.mark.skipif(MAVPROXY is None, reason="MAVProxy not installed (.ci/run installs it)")
def test_mavproxy_sees_a_px4_vehicle_lists_its_mission_and_arms_it(tmp_path):
    with start_mock("--mission", str(DEFAULT)) as mock:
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
    assert "online system 1" in out
    assert "Mode LOITER" in out  # PX4 custom_mode decoded from our HEARTBEAT
    assert "Requesting 0 waypoints" in out  # MISSION_REQUEST_LIST answered with a count
    assert "COMPONENT_ARM_DISARM: ACCEPTED" in out and "ARMED" in out
    assert stats["rx_msg_MISSION_REQUEST_LIST"] >= 1
    assert (tmp_path / "mav.tlog").stat().st_size > 0
