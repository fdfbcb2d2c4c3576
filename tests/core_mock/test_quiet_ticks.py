"""Quiet ticks run at once (``Autopilot._quiet_ticks``) send the same bytes and leave the same
state as the inner loop tick by tick: every scenario is flown twice, with the shortcut and
without, and every message either way is compared packed, byte for byte."""

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink

from sitl_mock.ardupilot import AP_MODES
from sitl_mock.config import MockConfig
from sitl_mock.personalities import PERSONALITIES
from sitl_mock.px4 import PX4_MODES

GCS = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
ATTITUDE = mavlink.MAVLINK_MSG_ID_ATTITUDE
LOCAL_POSITION_NED = mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED
TARGET = mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED


class Twin:
    """One personality twice, fed the same messages: quiet ticks on (``a``) and off (``b``)."""

    def __init__(self, name, **cfg):
        self.cfg = MockConfig(autopilot=name, lockstep=cfg.pop("lockstep", True), **cfg)
        self.out = ([], [])
        self.aps = []
        for quiet, out in zip((True, False), self.out, strict=True):
            enc = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
            ap = PERSONALITIES[name](self.cfg, lambda m, o=out, e=enc: o.append(m.pack(e)), 0.0)
            ap.quiet_ticks = quiet
            self.aps.append(ap)
        self.a, self.b = self.aps

    def send(self, msg):
        for ap in self.aps:
            ap.handle(GCS.decode(bytearray(msg.pack(GCS))), 0.0)

    def command(self, cmd, *p):
        p = list(p) + [0.0] * (7 - len(p))
        self.send(GCS.command_long_encode(1, 1, cmd, 0, *p))

    def setpoint(self, yaw_deg=0.0, z=-5.0, x=0.0, mask=0x9F8, vz=0.0):
        yaw = math.radians(yaw_deg)
        self.send(
            GCS.set_position_target_local_ned_encode(
                0, 1, 1, 1, mask, x, 0.0, z, 0.0, 0.0, vz, 0, 0, 0, yaw, 0
            )
        )

    def timesync(self, n=1):
        for _ in range(n):
            self.send(GCS.timesync_encode(0, 1))

    def request(self, msg_id):
        self.command(mavlink.MAV_CMD_REQUEST_MESSAGE, msg_id)

    def interval(self, msg_id, us):
        self.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, us)

    def assert_same(self):
        a, b = self.a, self.b
        assert self.out[0] == self.out[1]
        assert (a.t_us, a._last_tick_us, a._tick_index, a._sample) == (
            b.t_us,
            b._last_tick_us,
            b._tick_index,
            b._sample,
        )
        assert repr(a._est) == repr(b._est)
        keys = ("heading_deg", "rate_deg_s", "y_now", "y_next", "target_deg")
        assert repr([getattr(a.path, k) for k in keys] + a.path._dyn._z) == repr(
            [getattr(b.path, k) for k in keys] + b.path._dyn._z
        )
        assert (a.loop.position, a.loop.velocity, a.mode, a.armed) == (
            b.loop.position,
            b.loop.velocity,
            b.mode,
            b.armed,
        )
        stats_a = {k: v for k, v in a.stats.items() if k != "quiet_ticks"}
        assert stats_a == dict(b.stats)


def _trajectory(twin, n, amplitude_deg, period_steps, z=-5.0):
    for k in range(n):
        twin.setpoint(amplitude_deg * math.sin(2 * math.pi * k / period_steps), z=z)
        if k % 7 == 3:
            twin.request(ATTITUDE)  # answered between steps: the last tick's state
            twin.request(TARGET)


@pytest.mark.parametrize(
    "cfg",
    [
        {},
        {"noise_std_deg": 0.05, "seed": 3},
        {"yaw_rate_limit_deg_s": 0.0},
        {"yaw_rate_limit_deg_s": 20.0, "takeover_at_s": 40.0},
    ],
)
def test_px4_campaign_like_flight_is_the_same_with_quiet_ticks(cfg):
    t = Twin("px4", **cfg)
    t.interval(ATTITUDE, 50_000)  # what gcs-ilc asks for in lockstep
    t.interval(LOCAL_POSITION_NED, 100_000)
    for _ in range(3):
        t.setpoint()
    t.command(176, 1, 6, 0)  # OFFBOARD
    t.command(400, 1)  # arm: takes off to the setpoint
    for _ in range(250):  # climbs, then settles exactly on the point (SNAP_M)
        t.setpoint()
    assert t.a.flying and t.a.stats["quiet_ticks"] > 0
    _trajectory(t, 150, 60.0, 50)  # with a 20 deg/s limit it binds
    t.setpoint(170.0)  # a jump across the wrap: the 200 deg/s limit binds too
    t.setpoint(-170.0)
    _trajectory(t, 60, 10.0, 20)
    t.send(GCS.param_set_encode(1, 1, b"MC_YAWRATE_MAX", 35.0, mavlink.MAV_PARAM_TYPE_REAL32))
    _trajectory(t, 60, 90.0, 30)
    t.timesync(25)  # no setpoints: the offboard-loss failsafe after COM_OF_LOSS_T
    assert t.a.mode != PX4_MODES["OFFBOARD"]  # AUTO.LOITER, or POSCTL after the takeover
    t.timesync(30)
    t.assert_same()


def test_px4_takeoff_landing_and_velocity_setpoints_are_the_same():
    t = Twin("px4")
    for _ in range(3):
        t.setpoint(z=-3.0)
    t.command(176, 1, 6, 0)
    t.command(400, 1)
    for _ in range(60):
        t.setpoint(z=-3.0)
    for _ in range(20):
        t.setpoint(mask=0x9C7, vz=-0.5)  # velocity only: the point moves every tick
    for _ in range(40):
        t.setpoint(z=-4.0, x=1.0)
    t.command(21)  # NAV_LAND
    t.timesync(80)
    assert not t.a.flying
    t.timesync(40)  # landed: auto-disarm
    t.assert_same()


@pytest.mark.parametrize("cfg", [{}, {"noise_std_deg": 0.02}])
def test_ardupilot_guided_flight_is_the_same_with_quiet_ticks(cfg):
    t = Twin("ardupilot", **cfg)
    t.command(176, 1, AP_MODES["GUIDED"])
    t.command(400, 1)
    t.command(22, 0, 0, 0, 0, 0, 0, 5.0)
    t.timesync(80)
    for _ in range(60):
        t.setpoint()
    _trajectory(t, 150, 45.0, 40)
    t.command(mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH)
    t.timesync(200)
    t.assert_same()
    if not cfg:
        assert t.a.stats["quiet_ticks"] > 0


def test_px4_in_real_time_steps_the_same():
    """Real time: the server advances the clock to wall-clock instants off the tick grid."""
    t = Twin("px4", lockstep=False)
    for _ in range(3):
        t.setpoint()
    t.command(176, 1, 6, 0)
    t.command(400, 1)
    now = 0
    for k in range(400):
        now += 37_123 if k % 3 else 61_007
        t.setpoint(30.0 * math.sin(k / 20.0))
        for ap in t.aps:
            ap.advance_to(now)
    assert t.a.stats["quiet_ticks"] > 0
    t.assert_same()


@settings(max_examples=10, deadline=None)
@given(
    name=st.sampled_from(["px4", "ardupilot"]),
    heading=st.sampled_from([0.0, 0.3, -0.2, 45.0, -120.0, 179.9, -179.5]),
    limit=st.sampled_from([0.0, 0.5, 5.0, 20.0, 200.0]),
    yaws=st.lists(
        st.one_of(st.floats(-0.5, 0.5), st.floats(-200.0, 200.0), st.just(0.0)),
        min_size=10,
        max_size=40,
    ),
)
def test_random_yaw_flights_are_the_same_with_quiet_ticks(name, heading, limit, yaws):
    """Headings near zero, across the wrap and far apart, rate limits that bind or not: the
    quiet ticks (their headings computed only where read when provably exact, a plant
    instant run inside them) against the inner loop tick by tick."""
    t = Twin(name, initial_heading_deg=heading, yaw_rate_limit_deg_s=limit)
    t.interval(ATTITUDE, 50_000)
    t.interval(LOCAL_POSITION_NED, 100_000)
    if name == "px4":
        for _ in range(3):
            t.setpoint(heading)
        t.command(176, 1, 6, 0)
        t.command(400, 1)
        for _ in range(250):
            t.setpoint(heading)
    else:
        t.command(176, 1, AP_MODES["GUIDED"])
        t.command(400, 1)
        t.command(22, 0, 0, 0, 0, 0, 0, 5.0)
        t.timesync(80)
        for _ in range(250):
            t.setpoint(heading)
    for k, yaw in enumerate(yaws):
        t.setpoint(heading + yaw)
        if k % 5 == 2:
            t.request(ATTITUDE)
    assert t.a.stats["quiet_ticks"] > 0
    t.assert_same()
