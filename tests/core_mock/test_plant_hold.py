"""The px4 personality in real time (no sockets): a setpoint that arrives between two P(z)
instants is held from its arrival (sitl_mock/autopilot.py ``_plant_instant``)."""

import math
import struct

from pymavlink.dialects.v20 import common as mavlink

from sitl_mock.config import MockConfig
from sitl_mock.dynamics import simulate
from sitl_mock.personalities import PERSONALITIES

GCS = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
TS_US = 100_000


def f32(x):
    return struct.unpack("<f", struct.pack("<f", x))[0]


class RealTime:
    def __init__(self):
        self.cfg = MockConfig(autopilot="px4", lockstep=False, sample_time_s=0.1)
        self.plant_out = {}  # instant (ms) -> P(z) output
        self.ap = PERSONALITIES["px4"](
            self.cfg,
            lambda m: None,
            0.0,
            trace=lambda t, _, u, y, y2: self.plant_out.update({t: y}),
        )

    def send(self, msg):
        self.ap.handle(GCS.decode(bytearray(msg.pack(GCS))), 0.0)

    def setpoint(self, yaw_rad=0.0):
        self.send(
            GCS.set_position_target_local_ned_encode(
                0, 1, 1, 1, 0x9F8, 0, 0, -5.0, 0, 0, 0, 0, 0, 0, yaw_rad, 0
            )
        )

    def hovering(self):
        self.setpoint()
        self.send(GCS.command_long_encode(1, 1, 176, 0, 1, 6, 0, 0, 0, 0, 0))
        self.send(GCS.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))
        for k in range(1, 121):  # 12 s of setpoints at the hover point, yaw 0
            self.ap.advance_to(k * TS_US)
            self.setpoint()
        assert self.ap.flying and abs(self.ap.loop.position[2] + 5.0) < 0.05
        return self


def response(arrive_after_us, samples=12):
    """P(z)'s output at the instants after a step to 20 deg sent ``arrive_after_us`` past an
    instant, and again at that phase every sample."""
    v = RealTime().hovering()
    t_k = 121 * TS_US
    v.ap.advance_to(t_k)  # the instant at t_k is next: a setpoint now is in force there
    for j in range(samples):
        v.ap.advance_to(t_k + j * TS_US + arrive_after_us)
        v.setpoint(math.radians(20.0))
    v.ap.advance_to(t_k + samples * TS_US + 1)
    return [v.plant_out[(t_k + j * TS_US) // 1000] for j in range(1, samples + 1)], v


def test_a_setpoint_between_instants_is_held_from_its_arrival():
    u = math.degrees(f32(math.radians(20.0)))  # the float32 yaw on the wire
    plant = MockConfig(autopilot="px4").plant
    got, v = response(30_000)
    # over [t_k, t_k+1) the input was 0 for 30 ms and u for 70 ms: its mean; then u
    want = simulate(plant, [0.0 + (1.0 - 0.3) * (u - 0.0)] + [u] * 12, 0.0)[1:]
    assert max(abs(a - b) for a, b in zip(got, want, strict=True)) < 1e-12
    assert v.ap.stats["plant_intervals_held_from_arrival"] == 1  # only the change is redone
    late = simulate(plant, [0.0] + [u] * 12, 0.0)[1:]  # held from the next instant instead
    early = simulate(plant, [u] * 13, 0.0)[1:]
    assert all(lo < g < hi for lo, g, hi in zip(late[1:], got[1:], early[1:], strict=False))


def test_a_setpoint_on_an_instant_is_stepped_as_before():
    got, v = response(0)
    u = math.degrees(f32(math.radians(20.0)))
    want = simulate(MockConfig(autopilot="px4").plant, [u] * 13, 0.0)[1:]
    assert got == list(want) and v.ap.stats["plant_intervals_held_from_arrival"] == 0
