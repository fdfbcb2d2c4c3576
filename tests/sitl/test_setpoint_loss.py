"""The setpoint stream stops mid-trial, end to end (the link against sitl-mock's px4 and
ardupilot personalities, lockstep): each firmware's rule, and the link's reading of it.

The stall is the ground station's own: in the trial's progress callback the link keeps the
vehicle's clock running with TIMESYNC requests (what it does while waiting on the vehicle) but
sends no setpoint, as a ground station that hung for that long would.

* PX4: after COM_OF_LOSS_T (1 s) without offboard setpoints the vehicle leaves OFFBOARD for
  the mode COM_OBL_RC_ACT selects (0, Position mode, falls back to Hold without RC; 4: Land).
  The link reads the firmware's failsafe, not a pilot: the trial is invalid with a reason that
  says so, and a rest re-primes OFFBOARD and flies again.
* ArduCopter: GUIDED position targets never time out: the vehicle stays in GUIDED on its
  hover point; the trial is invalid because the vehicle's clock ran without setpoints."""

from __future__ import annotations

import numpy as np
import pytest

from gcs_ilc.link import open_link
from tests.sitl.mockproc import start_mock

pytestmark = pytest.mark.sitl

TS = 0.1
COMMANDS = 10.0 * np.sin(np.linspace(0.0, np.pi, 40))  # 4 s of heading


def _link(mock):
    link = open_link(mock.url_for_pymavlink, transport="stream", lockstep=True, sample_time_s=TS)
    link.connect(10.0)
    return link


def _stall_at(link, k_stall: int, steps: int):
    """A progress callback (called after sample 0, every 50th and the last) that, after sample
    ``k_stall``, lets ``steps`` of vehicle time pass
    without a setpoint (one TIMESYNC request each)."""

    def progress(done, total, heading_deg=None):
        if done == k_stall + 1:
            with link._subscribe("TIMESYNC") as q:
                for _ in range(steps):
                    link._timesync(q, tries=1)

    return progress


@pytest.mark.parametrize("action,mode", [(None, "AUTO.LOITER"), (4, "AUTO.LAND")])
def test_px4_offboard_loss_is_read_as_the_failsafe(action, mode):
    with start_mock("--lockstep", "--autopilot", "px4", trace=False) as mock:
        link = _link(mock)
        try:
            if action is not None:
                # COM_OBL_RC_ACT is INT32: PX4 takes it bytewise
                raw = np.array([action], dtype="<i4").view("<f4")[0]
                link._send("param_set", 1, 1, b"COM_OBL_RC_ACT", float(raw), 6)
            said = link.prepare("takeoff", 3.0, TS)
            assert said.startswith("took off to 3 m")
            assert link.failsafe_param_value == (0 if action is None else action)
            link.rest_at(0.0, 0.05, 10, 30.0)
            record = link.fly_trial(COMMANDS, TS, _stall_at(link, 0, 15))  # 1.5 s > 1.0 s
            assert not record.valid
            assert f"link lost: vehicle switched to {mode}, its offboard-loss failsafe" in (
                record.reason
            ), record.reason
            assert "COM_OBL_RC_ACT" in record.reason and "pilot" not in record.reason
            assert not record.stats["pilot_took_over"]
            if action is None:  # Hold: prime again, OFFBOARD again, fly again
                link.rest_at(0.0, 0.05, 10, 30.0)
                again = link.fly_trial(COMMANDS, TS)
                assert again.valid, again.reason
        finally:
            link.close()
        stats = mock.stop()
    assert stats["offboard_losses"] == 1


def test_ardupilot_guided_holds_through_a_setpoint_gap():
    with start_mock("--lockstep", "--autopilot", "ardupilot", trace=False) as mock:
        link = _link(mock)
        try:
            link.prepare("takeoff", 3.0, TS)
            hover = link.hover
            link.rest_at(0.0, 0.05, 10, 30.0)
            record = link.fly_trial(COMMANDS, TS, _stall_at(link, 0, 40))  # 4 s > GUID_TIMEOUT
            assert not record.valid
            assert "pilot" not in record.reason and "failsafe" not in record.reason
            assert "steps for 40 setpoints" in record.reason, record.reason
            assert "sent twice" not in record.reason  # nothing was sent twice: the clock ran on
            assert record.stats["hover_deviation_m_max"] < 0.5  # held its point throughout
            assert link._fresh_mode() == 4  # still GUIDED
        finally:
            link.close()
        stats = mock.stop()
    assert stats["mode_changes"] == 1  # GUIDED before the takeoff, nothing after
    assert -3.2 < hover.down_m < -2.8
