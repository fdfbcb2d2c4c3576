"""Several lockstep setpoints in flight (sitl-mock's step-tagged setpoints, docs/autopilots.md
"Lockstep"): the mock steps strictly in order whatever order the setpoints arrive in, keeps
early ones, drops copies of steps made. That a window of setpoints through 20 % loss each way
records the same samples as one setpoint at a time without loss is asserted on the 20 % loss
flights of test_lockstep_loss.py."""

from __future__ import annotations

import math

import pytest
from pymavlink.dialects.v20 import common as mavlink

from sitl_mock.autopilot import STEP_TAG_YAW_RATE
from sitl_mock.config import MockConfig
from sitl_mock.personalities import PERSONALITIES
from sitl_mock.vehicle import Vehicle

GCS = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
STEP_MS = 100


def _vehicle(name: str):
    cfg = MockConfig(autopilot=name, lockstep=True)
    out: list[bytes] = []
    enc = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    kind = Vehicle if name == "ideal" else PERSONALITIES[name]
    ap = kind(cfg, lambda m: out.append(m.pack(enc)), 0.0)
    return ap, out


def _setpoint(step: int | None, yaw_deg: float):
    """Setpoint for the step starting at ``step * STEP_MS`` (None: untagged, time_boot_ms 0)."""
    tag = 0 if step is None else step * STEP_MS
    rate = 0.0 if step is None else STEP_TAG_YAW_RATE
    msg = GCS.set_position_target_local_ned_encode(
        tag, 1, 1, 1, 0x9F8, 0.0, 0.0, -5.0, 0, 0, 0, 0, 0, 0, math.radians(yaw_deg), rate
    )
    return GCS.decode(bytearray(msg.pack(GCS)))


def _clock_ms(ap) -> int:
    return ap.t_us // 1000 if hasattr(ap, "t_us") else ap.time_boot_ms


@pytest.mark.parametrize("name", ["px4", "ardupilot", "ideal"])
def test_tagged_setpoints_step_in_order_whatever_order_they_arrive_in(name):
    yaws = [10.0 * j for j in range(1, 9)]  # steps 1..8 (the first step, at 0, is untagged)
    plain, plain_out = _vehicle(name)
    plain.handle(_setpoint(None, 0.0), 0.0)
    for y in yaws:
        plain.handle(_setpoint(None, y), 0.0)
    tagged, tagged_out = _vehicle(name)
    tagged.handle(_setpoint(None, 0.0), 0.0)
    # 3 and 4 early (kept), 2 late, 2 and 1 again (copies of steps made: dropped), 6 lost and
    # sent again after 7 and 8
    order = [3, 1, 4, 2, 2, 1, 5, 7, 8, 3, 6, 8]
    steps = []
    for j in order:
        tagged.handle(_setpoint(j, yaws[j - 1]), 0.0)
        steps.append(_clock_ms(tagged) // STEP_MS)
    assert steps == [1, 2, 2, 5, 5, 5, 6, 6, 6, 6, 9, 9]
    assert _clock_ms(tagged) == _clock_ms(plain) == 9 * STEP_MS
    assert tagged_out == plain_out  # every message the same, byte for byte
    assert tagged.stats["setpoints_for_past_steps"] == 4
    assert not tagged._early_setpoints


def test_time_boot_ms_alone_names_no_step():
    """MAVSDK stamps time_boot_ms with its own clock: without the marker a setpoint steps the
    clock as any other does, whatever its time_boot_ms says."""
    ap, _ = _vehicle("px4")
    for tag in (0, 5, 12345, 100):
        msg = GCS.set_position_target_local_ned_encode(
            tag, 1, 1, 1, 0x9F8, 0.0, 0.0, -5.0, 0, 0, 0, 0, 0, 0, 0.0, 0.0
        )
        ap.handle(GCS.decode(bytearray(msg.pack(GCS))), 0.0)
    assert ap.t_us == 4 * STEP_MS * 1000


def test_an_untagged_step_drops_the_setpoints_kept():
    ap, _ = _vehicle("px4")
    ap.handle(_setpoint(None, 0.0), 0.0)
    ap.handle(_setpoint(3, 30.0), 0.0)  # early: kept
    assert ap.t_us == STEP_MS * 1000 and len(ap._early_setpoints) == 1
    ap.handle(GCS.decode(bytearray(GCS.timesync_encode(0, 1).pack(GCS))), 0.0)
    assert not ap._early_setpoints  # the clock moved without it: stale
    ap.handle(_setpoint(2, 20.0), 0.0)
    assert ap.t_us == 3 * STEP_MS * 1000  # step 2 made; nothing kept for step 3
