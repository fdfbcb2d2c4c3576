"""MAVProxy, a real ground station, accepts sitl-mock as a PX4 vehicle.

MAVProxy is not a dependency of gcs-ilc (its full install pulls in ~1 GB of GUI and vision
libraries); `.ci/run` installs it without those (`pip install --no-deps MAVProxy`, which is
enough for its console in daemon mode). Skipped, with the reason, where it is absent.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from tests.missions import IDEAL_DEFAULT
from tests.sitl.mockproc import start_mock

pytestmark = pytest.mark.sitl

MAVPROXY = shutil.which("mavproxy.py", path=str(Path(sys.executable).parent)) or shutil.which(
    "mavproxy.py"
)
DEFAULT = IDEAL_DEFAULT  # the default mission on the ideal vehicle, upload transport


def run_mavproxy(url: str, basedir: Path, *expected: str, guard_s: float = 180.0) -> str:
    """MAVProxy in daemon mode on ``url``, running ``wp list; arm throttle``, stopped once its
    output holds every ``expected`` text (or it exited, or after ``guard_s``: a hang guard, not
    a speed limit); its whole output. Waiting for the texts rather than a fixed time: on a
    loaded machine MAVProxy's start alone can take longer than any fixed wait."""
    proc = subprocess.Popen(
        [
            MAVPROXY,
            f"--master={url}",
            "--daemon",
            "--non-interactive",
            f"--state-basedir={basedir}",
            "--cmd=wp list; arm throttle",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},  # each line as it is printed
    )
    lines: list[str] = []
    seen = threading.Event()

    def read():
        for line in proc.stdout:
            lines.append(line)
            if all(e in "".join(lines) for e in expected):
                seen.set()
        seen.set()  # exited

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    seen.wait(guard_s)
    proc.terminate()
    try:
        proc.wait(20)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
    reader.join(20)
    proc.stdout.close()
    return "".join(lines)


@pytest.mark.skipif(MAVPROXY is None, reason="MAVProxy not installed (.ci/run installs it)")
def test_mavproxy_sees_a_px4_vehicle_lists_its_mission_and_arms_it(tmp_path):
    expected = (
        "Detected vehicle 1:1",
        "online system 1",
        "Mode LOITER",  # PX4 custom_mode decoded from our HEARTBEAT
        "Requesting 0 waypoints",  # MISSION_REQUEST_LIST answered with a count
        "COMPONENT_ARM_DISARM: ACCEPTED",
        "ARMED",
    )
    with start_mock("--mission", str(DEFAULT)) as mock:
        out = run_mavproxy(mock.url_for_pymavlink, tmp_path, *expected)
        stats = mock.stop()
    for text in expected:
        assert text in out, (text, out)
    assert stats["rx_msg_MISSION_REQUEST_LIST"] >= 1
    assert (tmp_path / "mav.tlog").stat().st_size > 0
