"""The real MAVSDK (mavsdk 4.x, the native binding over libcmavsdk) accepts sitl-mock.

MAVSDK connects with ``udpout://127.0.0.1:PORT`` to a mock listening with ``--port`` (udpin):
MAVSDK heartbeats first, and the mock answers whoever sent to it.
"""

import time

import numpy as np
import pytest

mavsdk = pytest.importorskip("mavsdk")
from mavsdk import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.plugins.mission_raw import MissionItem, MissionRaw  # noqa: E402
from mavsdk.plugins.offboard import Offboard, OffboardError, PositionNedYaw  # noqa: E402
from mavsdk.plugins.telemetry import FlightMode, Telemetry  # noqa: E402

from sitl_mock.dynamics import Plant, simulate  # noqa: E402

pytestmark = pytest.mark.sitl


@pytest.fixture
def drone(mock_factory):
    """(mock process, MAVSDK system): a mock at 5x real time with MAVSDK connected."""
    mock = mock_factory("--speedup", "5", "--initial-heading-deg", "10")
    sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    try:
        sdk.add_any_connection(mock.url_for_mavsdk)
        system = sdk.first_autopilot(30.0)  # a hang guard: it returns at the first heartbeat
        assert system is not None, "MAVSDK found no autopilot"
        yield mock, system
    finally:
        sdk.destroy()


def wait_for(predicate, timeout_s=60.0, period_s=0.05):
    """``predicate()`` once true, polled; ``timeout_s`` is a hang guard, not a speed limit (the
    mock's 5x real time slows with a loaded machine, and MAVSDK's threads with it)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(period_s)
    return predicate()


def test_connects_as_px4_quadrotor_with_telemetry(drone):
    mock, system = drone
    assert wait_for(system.is_connected)
    assert system.has_autopilot()
    assert system.autopilot_type() == mavsdk.Autopilot.PX4
    tel = Telemetry(system)
    att = wait_for(lambda: (a := tel.attitude_euler()).timestamp_us > 0 and a)
    assert att.yaw_deg == pytest.approx(10.0, abs=1e-4)
    assert att.timestamp_us % 100_000 == 0  # time_boot_ms of a plant step, in us
    assert wait_for(lambda: tel.heading().heading_deg == pytest.approx(10.0, abs=0.01))
    assert tel.flight_mode() == FlightMode.HOLD


def test_offboard_heading_follows_pz(drone):
    mock, system = drone
    tel = Telemetry(system)
    off = Offboard(system)
    with pytest.raises(OffboardError):
        off.start()  # no setpoint yet: MAVSDK refuses, as with PX4
    off.set_position_ned(PositionNedYaw(0.0, 0.0, 0.0, 40.0))
    off.start()
    assert wait_for(lambda: tel.flight_mode() == FlightMode.OFFBOARD)
    assert wait_for(lambda: tel.attitude_euler().yaw_deg > 35.0)
    off.stop()
    assert wait_for(lambda: tel.flight_mode() == FlightMode.HOLD)
    time.sleep(0.3)
    mock.stop()
    trace = mock.trace()
    targets = np.array([row[2] for row in trace])
    headings = np.array([row[3] for row in trace])
    assert np.isclose(targets, 40.0, atol=1e-4).sum() > 20  # the setpoint stream took over
    np.testing.assert_allclose(headings, simulate(Plant(), targets, 10.0), rtol=0, atol=1e-9)
    assert mock.stats["mode_changes"] >= 2 and mock.stats["setpoints"] > 5


def test_mission_raw_upload_and_download_round_trip(drone):
    mock, system = drone
    n = 400
    headings = (np.arange(n) * 1.37) % 360.0 - 180.0  # sweeps through +-180 several times
    items = [
        MissionItem(
            k,
            2,
            115,
            int(k == 0),
            1,
            float(h % 360.0),
            0.0,
            0.0,
            0.0,
            int(round(h * 1e7)),
            0,
            0.0,
            0,
        )
        for k, h in enumerate(headings)
    ]
    mr = MissionRaw(system)
    t = time.monotonic()
    mr.upload_mission(items)
    upload_s = time.monotonic() - t
    back = mr.download_mission()
    assert len(back) == n
    for a, b in zip(items, back, strict=True):
        assert (a.seq, a.frame, a.command, a.autocontinue, a.x, a.y, a.mission_type) == (
            b.seq,
            b.frame,
            b.command,
            b.autocontinue,
            b.x,
            b.y,
            b.mission_type,
        )
        assert np.float32(a.param1) == np.float32(b.param1) and a.param4 == b.param4
    assert upload_s < 5.0
    mock.stop()
    assert mock.stats["mission_uploads_completed"] == 1 and mock.stats["mission_items"] == n
