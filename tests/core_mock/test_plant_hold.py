"""The px4 personality in real time (no sockets): a setpoint that arrives between two P(z)
instants is held from its arrival (sitl_mock/autopilot.py ``_plant_instant``)."""

import math
import struct

import numpy as np
from pymavlink.dialects.v20 import common as mavlink
from scipy import linalg, signal

from sitl_mock.config import MockConfig
from sitl_mock.dynamics import HeadingDynamics, simulate
from sitl_mock.held_input import held_interval_state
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
            trace=lambda t, k, u, y, y2: k == -1 and self.plant_out.update({t: y}),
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


def held_from(plant, u, before, samples=12):
    """P(z)'s outputs at the instants after the input steps from 0 to u ``before`` of a sample
    past an instant: P(z) read as a zero-order-hold system, its continuous equivalent from
    scipy's matrix logarithm (any realisation: the same input-output map)."""
    num = list(plant.num) + [0.0] * (len(plant.den) - len(plant.num))  # powers of z^-1
    a_mat, b_mat, c_mat, d_mat = signal.tf2ss(np.trim_zeros(num, "f"), plant.den)
    n = a_mat.shape[0]
    gen = np.real(linalg.logm(np.block([[a_mat, b_mat], [np.zeros((1, n)), np.eye(1)]])))
    x = np.zeros(n + 1)
    x = linalg.expm(gen * before) @ x  # input 0 until the arrival
    x[n] = u
    x = linalg.expm(gen * (1.0 - before)) @ x
    out = []
    for _ in range(samples):
        out.append(float((c_mat @ x[:n])[0] + d_mat[0, 0] * u))
        x = linalg.expm(gen) @ x
    return out


def test_a_setpoint_between_instants_is_held_from_its_arrival():
    u = math.degrees(f32(math.radians(20.0)))  # the float32 yaw on the wire
    plant = MockConfig(autopilot="px4").plant
    got, v = response(30_000)
    # over [t_k, t_k+1) the input was 0 for 30 ms and u for the other 70 ms; then u
    want = held_from(plant, u, 0.3)
    assert max(abs(a - b) for a, b in zip(got, want, strict=True)) < 1e-9
    assert v.ap.stats["plant_intervals_held_from_arrival"] == 1  # only the change is redone
    mean = simulate(plant, [0.7 * u] + [u] * 12, 0.0)[1:]  # the first-order rule: close
    assert 0 < max(abs(a - b) for a, b in zip(got, mean, strict=True)) < 0.05
    late = simulate(plant, [0.0] + [u] * 12, 0.0)[1:]  # held from the next instant instead
    early = simulate(plant, [u] * 13, 0.0)[1:]
    assert all(lo < g < hi for lo, g, hi in zip(late[1:], got[1:], early[1:], strict=False))


def test_a_setpoint_on_an_instant_is_stepped_as_before():
    got, v = response(0)
    u = math.degrees(f32(math.radians(20.0)))
    want = simulate(MockConfig(autopilot="px4").plant, [u] * 13, 0.0)[1:]
    assert got == list(want) and v.ap.stats["plant_intervals_held_from_arrival"] == 0


def test_the_held_interval_without_a_switch_is_one_step_and_a_pure_delay_has_no_equivalent():
    d = HeadingDynamics(MockConfig(autopilot="px4").plant, 0.0)
    for x in (3.0, -1.0, 4.0):
        d.step(x)
    z = list(d._z)
    held = held_interval_state(d._b, d._a, z, 2.5, 2.5, 0.4)
    d.step(2.5)
    assert max(abs(a - b) for a, b in zip(held, d._z, strict=True)) < 1e-12
    assert held_interval_state([0.0, 1.0], [1.0, 0.0], [0.0], 1.0, 2.0, 0.5) is None  # z^-1


def continuous(plant, switches, t_query):
    """P(z)'s continuous equivalent (scipy's logm, any realisation) from rest, its input
    switched to ``u`` at each ``(t, u)`` of ``switches`` (t in samples), at times ``t_query``."""
    num = list(plant.num) + [0.0] * (len(plant.den) - len(plant.num))
    a_mat, b_mat, c_mat, d_mat = signal.tf2ss(np.trim_zeros(num, "f"), plant.den)
    n = a_mat.shape[0]
    gen = np.real(linalg.logm(np.block([[a_mat, b_mat], [np.zeros((1, n)), np.eye(1)]])))
    out = []
    for tq in t_query:
        x, t = np.zeros(n + 1), 0.0
        for ts, u in switches:
            if ts > tq:
                break
            x = linalg.expm(gen * (ts - t)) @ x
            x[n], t = u, ts
        x = linalg.expm(gen * (tq - t)) @ x
        out.append(float((c_mat @ x[:n])[0] + d_mat[0, 0] * x[n]))
    return out


def test_two_setpoints_in_one_interval_are_each_held_over_their_part():
    """20 ms past an instant the yaw steps to 10 deg, 50 ms later to 20 deg: both are held
    (before, only the later one was), at the instants and at every tick in between."""
    u1, u2 = (math.degrees(f32(math.radians(d))) for d in (10.0, 20.0))
    plant = MockConfig(autopilot="px4").plant
    v = RealTime().hovering()
    t_k = 121 * TS_US
    ticks, headings = [], []
    v.ap.advance_to(t_k + 1)
    tick = v.ap._next_tick_us
    for arrive_us, yaw_deg in ((20_000, 10.0), (70_000, 20.0), (6 * TS_US, None)):
        while tick < t_k + arrive_us:  # the heading at each tick (the ATTITUDE it reports)
            v.ap.advance_to(tick + 1)
            ticks.append((tick - t_k) / TS_US)
            headings.append(v.ap.path.heading_deg)
            tick += v.ap.tick_us
        v.ap.advance_to(t_k + arrive_us)
        if yaw_deg is not None:
            v.setpoint(math.radians(yaw_deg))
    assert v.ap.stats["plant_interval_switches"] == 2
    want = continuous(plant, [(0.2, u1), (0.7, u2)], ticks)
    assert max(abs(a - b) for a, b in zip(headings, want, strict=True)) < 1e-9
    instants = [v.plant_out[(t_k + j * TS_US) // 1000] for j in range(1, 6)]
    both = continuous(plant, [(0.2, u1), (0.7, u2)], [1, 2, 3, 4, 5])
    assert max(abs(a - b) for a, b in zip(instants, both, strict=True)) < 1e-9
    later = continuous(plant, [(0.7, u2)], [1, 2, 3, 4, 5])  # the earlier one dropped
    assert max(abs(a - b) for a, b in zip(instants, later, strict=True)) > 1e-3
