"""The px4 mock's trace names the setpoints it drops (``--trace-drops``): a row k = -3 with the
setpoint's yaw, its arrival and why. PX4 itself publishes SET_POSITION_TARGET_LOCAL_NED's
trajectory setpoint only in OFFBOARD and says nothing of one outside it (docs/autopilots.md,
the setpoint table's "when it is used"); a player's sample lost that way is then in the trace."""

from __future__ import annotations

import math

from pymavlink.dialects.v20 import common as mavlink

from sitl_mock.config import MockConfig
from sitl_mock.personalities import PERSONALITIES
from sitl_mock.px4 import DROP_FRAME, DROP_NOT_OFFBOARD, PX4_MODES

GCS = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)


def px4(trace_drops: bool):
    rows = []
    ap = PERSONALITIES["px4"](
        MockConfig(autopilot="px4", lockstep=False),
        lambda m: None,
        0.0,
        trace=lambda *row: rows.append(row),
    )
    ap.trace_drops = trace_drops
    return ap, rows


def setpoint(ap, yaw_deg, frame=mavlink.MAV_FRAME_LOCAL_NED):
    msg = GCS.set_position_target_local_ned_encode(
        0, 1, 1, frame, 0x9F8, 1.0, 2.0, -5.0, 0, 0, 0, 0, 0, 0, math.radians(yaw_deg), 0
    )
    ap.handle(GCS.decode(bytearray(msg.pack(GCS))), 0.0)


def test_a_setpoint_outside_offboard_is_traced_as_dropped_with_its_reason():
    ap, rows = px4(trace_drops=True)
    ap.advance_to(1_234_500)
    assert ap.mode == PX4_MODES["AUTO.LOITER"]
    setpoint(ap, 30.0)
    setpoint(ap, 40.0, frame=mavlink.MAV_FRAME_BODY_NED)
    drops = [r for r in rows if r[1] == -3]
    assert [(r[0], round(r[2], 4), r[3], r[4]) for r in drops] == [
        (ap.t_us // 1000, 30.0, ap.t_us / 1000.0, float(DROP_NOT_OFFBOARD)),
        (ap.t_us // 1000, 40.0, ap.t_us / 1000.0, float(DROP_FRAME)),
    ]
    assert ap.stats["setpoints_dropped_not_offboard"] == 1


def test_without_the_option_the_trace_has_no_drop_rows():
    ap, rows = px4(trace_drops=False)
    ap.advance_to(1_000_000)
    setpoint(ap, 30.0)
    assert not [r for r in rows if r[1] == -3]


def test_mode_changes_are_traced_in_order_with_the_drops():
    ap, rows = px4(trace_drops=True)
    ap.advance_to(1_000_000)
    setpoint(ap, 30.0)  # dropped: AUTO.LOITER
    ap.set_mode(PX4_MODES["OFFBOARD"])
    setpoint(ap, 40.0)  # accepted (not traced: the vehicle is not flying)
    ap.set_mode(PX4_MODES["AUTO.LOITER"])
    marks = [(r[1], r[2], r[4]) for r in rows if r[1] in (-3, -4)]
    loiter, offboard = float(PX4_MODES["AUTO.LOITER"]), float(PX4_MODES["OFFBOARD"])
    assert marks == [(-3, marks[0][1], 1.0), (-4, offboard, loiter), (-4, loiter, offboard)]
