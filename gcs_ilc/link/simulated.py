"""The vehicle of ``gcs-ilc simulate``: the mission's ``sitl.plant`` with its noise, no MAVLink.

It keeps the trial convention of SPEC.md (at rest at r[0] before every trial; y - r[0] is the
zero-state response of P(z) to u - r[0]) and, unless told otherwise, the number formats of the
MAVLink transport the mission flies with, so that ``simulate`` predicts what ``fly`` measures:
commands as the transport carries them (upload: 1e-7 deg integers; stream: float32 radians) and
the heading as ATTITUDE.yaw carries it (float32 radians, wrapped).

For a mission whose ``sitl.autopilot`` is ``px4`` or ``ardupilot`` it also models the one
nonlinearity those vehicles add on top of P(z): the yaw-rate limit (``sitl.yaw_rate_limit_deg_s``,
else the firmware default: PX4 MC_YAWRATE_MAX 200 deg/s, ArduCopter ATC_SLEW_YAW 6000 cdeg/s;
0 = off), as sitl-mock applies it: between two samples the heading heads for the straight line
between P(z)'s outputs, moving at most ``limit * tick`` per tick of the vehicle's inner loop
(PX4 SITL 4 ms, ArduCopter 2.5 ms), and is read at the sample instants
(``docs/autopilots.md``, "Yaw limit on top of P(z)").
"""

from __future__ import annotations

import numpy as np

from gcs_ilc.core.filters import Filter

from . import wire
from .base import TrialRecord, VehicleInfo, VehicleLink


def as_float32_rad_deg(heading_deg) -> np.ndarray:
    """A heading after a float32-radians round trip (ATTITUDE.yaw, SET_POSITION_TARGET yaw),
    through the same encoder and decoder the pymavlink link uses."""
    return np.array(
        [wire.yaw_rad_to_heading_deg(wire.heading_to_yaw_rad(h)) for h in np.ravel(heading_deg)]
    )


def as_e7_deg(heading_deg) -> np.ndarray:
    """A heading after the upload item's int32 1e-7 deg round trip (wrapped)."""
    return np.array(
        [wire.item_x_to_heading_deg(wire.heading_to_item_x(h)) for h in np.ravel(heading_deg)]
    )


# sitl.autopilot -> (firmware default yaw-rate limit deg/s, inner-loop tick s)
YAW_LIMITS = {"px4": (200.0, 0.004), "ardupilot": (60.0, 0.0025)}


def rate_limited(y_deg, h0_deg: float, sample_time_s: float, limit_deg_s: float, tick_s: float):
    """The heading at the sample instants when it follows the straight lines between the
    samples ``y_deg`` of P(z) (starting at rest at ``h0_deg``) at no more than ``limit_deg_s``,
    updated once per ``tick_s`` (the first tick of each sample interval on its instant)."""
    y = np.asarray(y_deg, dtype=float)
    if limit_deg_s <= 0 or y.size == 0:
        return y.copy()
    ticks = max(1, int(round(sample_time_s / tick_s)))
    step = limit_deg_s * tick_s
    h = float(h0_deg)
    out = np.empty_like(y)
    clamped = False
    for k in range(y.size):
        a = y[k]
        b = y[k + 1] if k + 1 < y.size else y[k]
        for j in range(ticks):
            d = a + (j / ticks) * (b - a) - h
            if d > step or d < -step:
                h += step if d > step else -step
                clamped = True
            else:
                h += d
            if j == 0:
                out[k] = h
    return out if clamped else y.copy()  # never binding: P(z) itself, to the last bit


def _unwrap_near(wrapped_deg, near_deg):
    return wrapped_deg + 360.0 * np.round((near_deg - wrapped_deg) / 360.0)


class SimulatedVehicle(VehicleLink):
    def __init__(
        self,
        plant: Filter,
        noise_std_deg: float = 0.0,
        noise_frozen: bool = False,
        seed: int = 1,
        wire: str | None = None,
        first_trial: int = 0,
        yaw_rate_limit_deg_s: float = 0.0,
        tick_s: float = 0.004,
    ):
        if wire not in (None, "upload", "stream"):
            raise ValueError(f"wire must be None, upload or stream, got {wire!r}")
        self.plant = plant
        self.noise_std_deg = float(noise_std_deg)
        self.noise_frozen = bool(noise_frozen)
        self.seed = int(seed)
        self.wire = wire
        self.rest_heading_deg = 0.0
        self.trials_flown = int(first_trial)  # seeds fresh noise: resume continues the sequence
        self.yaw_rate_limit_deg_s = float(yaw_rate_limit_deg_s)
        self.tick_s = float(tick_s)

    @classmethod
    def for_mission(cls, mission, plant: Filter, first_trial: int = 0) -> SimulatedVehicle:
        """The vehicle ``gcs-ilc simulate`` flies: ``plant`` with the mission's ``sitl`` noise
        and the number formats of its ``vehicle.transport``."""
        s = mission.sitl
        default, tick = YAW_LIMITS.get(s.autopilot, (0.0, 0.004))
        limit = default if s.yaw_rate_limit_deg_s is None else s.yaw_rate_limit_deg_s
        return cls(
            plant,
            s.noise_std_deg,
            s.noise_frozen,
            s.seed,
            wire=mission.vehicle.transport,
            first_trial=first_trial,
            yaw_rate_limit_deg_s=limit,
            tick_s=tick,
        )

    def connect(self, timeout_s: float = 10.0) -> VehicleInfo:
        return VehicleInfo(1, 1, "simulated", "mission sitl.plant, no MAVLink")

    def rest_at(self, heading_deg, tolerance_deg, samples, timeout_s) -> float:
        if self.wire is not None:
            heading_deg = float(_unwrap_near(as_float32_rad_deg(heading_deg)[0], heading_deg))
        self.rest_heading_deg = float(heading_deg)
        return self.rest_heading_deg

    def noise(self, trial: int, n_samples: int) -> np.ndarray:
        """Measurement noise of a trial: seeded by (seed, trial), or (seed, 0) when frozen."""
        if self.noise_std_deg == 0.0:
            return np.zeros(n_samples)
        rng = np.random.default_rng([self.seed, 0 if self.noise_frozen else trial])
        return rng.normal(0.0, self.noise_std_deg, n_samples)

    def fly_trial(self, commands_deg, sample_time_s, progress=None) -> TrialRecord:
        u = np.asarray(commands_deg, dtype=float)
        if self.wire == "upload":
            u = _unwrap_near(as_e7_deg(u), u)
        elif self.wire == "stream":
            u = _unwrap_near(as_float32_rad_deg(u), u)
        h0 = self.rest_heading_deg
        y = h0 + self.plant.apply(u - h0)
        if self.yaw_rate_limit_deg_s > 0:
            y = rate_limited(y, h0, sample_time_s, self.yaw_rate_limit_deg_s, self.tick_s)
        y = y + self.noise(self.trials_flown, u.size)
        self.trials_flown += 1
        reported = as_float32_rad_deg(y) if self.wire is not None else wire.wrap_deg_array(y)
        t_ms = np.round(np.arange(u.size) * sample_time_s * 1000.0).astype(np.int64)
        if progress is not None:
            progress(u.size, u.size)
        return TrialRecord(
            heading_deg=reported, vehicle_time_ms=t_ms, target_echo_deg=wire.wrap_deg_array(u)
        )

    def hold(self) -> None:
        pass

    def close(self) -> None:
        pass
