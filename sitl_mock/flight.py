"""The px4 / ardupilot personalities' flight model: pure code, no MAVLink, no clocks.

- :class:`HeadingPath`: the closed-loop heading. P(z) is sampled on the vehicle's own
  ``sample_time_s`` grid with the yaw target in force at each grid instant; between grid
  instants the heading moves on a straight line to the next sample (known one sample ahead for a
  strictly proper P(z)), so a vehicle sampled anywhere reports a continuous heading that equals
  P(z)'s output exactly at the grid instants. An optional yaw-rate limit acts on top
  (``docs/autopilots.md``, "Yaw limit on top of P(z)").
- :class:`PositionLoop`: a stable second-order position hold per axis toward the commanded point,
  with speed limits and the ground at z = 0 (NED, z down).
"""

from __future__ import annotations

import math

from .dynamics import HeadingDynamics, Plant

POSITION_NATURAL_FREQ_RAD_S = 1.5  # settles in ~3 s, critically damped
MAX_SPEED_XY_M_S = 5.0
MAX_SPEED_UP_M_S = 2.5
MAX_SPEED_DOWN_M_S = 1.5
SNAP_M = 1e-9  # m and m/s: closer than this to the commanded point and at rest = on it


class HeadingPath:
    """P(z) on the vehicle clock's sample grid, linear in between, optionally rate-limited.

    ``sample(target_deg)`` is called once per grid instant; ``advance(fraction, dt_s)`` moves the
    reported heading to ``fraction`` of the way to the next grid instant (0 <= fraction < 1).
    """

    def __init__(
        self,
        plant: Plant,
        heading_deg: float,
        sample_time_s: float,
        rate_limit_deg_s: float = 0.0,
    ):
        self.plant = plant
        self.sample_time_s = float(sample_time_s)
        self.rate_limit_deg_s = float(rate_limit_deg_s)
        self.reset(heading_deg)

    def reset(self, heading_deg: float) -> None:
        """At rest at ``heading_deg`` (zero state about it)."""
        self._dyn = HeadingDynamics(self.plant, heading_deg)
        self.y_now = self.y_next = float(heading_deg)
        self.heading_deg = float(heading_deg)
        self.rate_deg_s = 0.0
        self.target_deg = float(heading_deg)

    def sample(self, target_deg: float) -> None:
        """A grid instant: P(z) takes ``target_deg`` (continuous degrees)."""
        self.target_deg = float(target_deg)
        self.y_now = self._dyn.step(target_deg)
        # the next output with the input held: exact when num[0] == 0 (one-sample delay)
        self.y_next = self._peek(target_deg)

    def _peek(self, target_deg: float) -> float:
        d = self._dyn
        b0 = d._b[0]
        z0 = d._z[0] if d._z else 0.0
        return d.h0_deg + b0 * (target_deg - d.h0_deg) + z0

    def desired_at(self, fraction: float) -> float:
        return self.y_now + fraction * (self.y_next - self.y_now)

    def advance(self, fraction: float, dt_s: float, desired_deg: float | None = None) -> float:
        """The heading at ``fraction`` of the current sample interval, ``dt_s`` after the last
        (``desired_deg``: P(z)'s own value there, else linear between the grid instants)."""
        desired = self.desired_at(fraction) if desired_deg is None else desired_deg
        prev = self.heading_deg
        if self.rate_limit_deg_s > 0 and dt_s > 0:
            step = self.rate_limit_deg_s * dt_s
            self.heading_deg = prev + max(-step, min(step, desired - prev))
        else:
            self.heading_deg = desired
        self.rate_deg_s = (self.heading_deg - prev) / dt_s if dt_s > 0 else 0.0
        return self.heading_deg


def _limit(value: float, low: float, high: float) -> float:
    return max(low, min(high, value))


class PositionLoop:
    """Position (NED, m) and velocity (m/s) of a vehicle holding a commanded point.

    Per axis ``a = wn^2 (target - p) - 2 wn v`` (critically damped), velocity clamped to the
    horizontal / climb / descent limits; on the ground (z >= 0) it cannot sink further.
    """

    def __init__(self, position=(0.0, 0.0, 0.0), natural_freq_rad_s=POSITION_NATURAL_FREQ_RAD_S):
        self.position = [float(c) for c in position]
        self.velocity = [0.0, 0.0, 0.0]
        self.wn = float(natural_freq_rad_s)

    def step(
        self,
        dt_s: float,
        target,
        speed_up_m_s: float = MAX_SPEED_UP_M_S,
        speed_down_m_s: float = MAX_SPEED_DOWN_M_S,
    ) -> None:
        wn = self.wn
        p, v = self.position, self.velocity
        if (
            abs(p[0] - target[0]) < SNAP_M
            and abs(p[1] - target[1]) < SNAP_M
            and abs(p[2] - target[2]) < SNAP_M
            and abs(v[0]) < SNAP_M
            and abs(v[1]) < SNAP_M
            and abs(v[2]) < SNAP_M
        ):
            # settled on the point (within a nanometre): it stays there exactly, which spares
            # the integration while hovering (the common case)
            p[0], p[1], p[2] = float(target[0]), float(target[1]), float(target[2])
            v[0] = v[1] = v[2] = 0.0
            return
        for i in range(3):
            a = wn * wn * (target[i] - p[i]) - 2.0 * wn * v[i]
            v[i] += a * dt_s
        speed_xy = math.hypot(v[0], v[1])
        if speed_xy > MAX_SPEED_XY_M_S:
            k = MAX_SPEED_XY_M_S / speed_xy
            v[0] *= k
            v[1] *= k
        v[2] = _limit(v[2], -speed_up_m_s, speed_down_m_s)
        for i in range(3):
            p[i] += v[i] * dt_s
        if p[2] > 0.0:  # the ground
            p[2] = 0.0
            v[2] = min(v[2], 0.0)

    def hold(self) -> None:
        """On the ground, motors idle: nothing moves."""
        self.velocity = [0.0, 0.0, 0.0]
        self.position[2] = min(self.position[2], 0.0)
