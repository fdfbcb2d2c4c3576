"""The vehicle of ``gcs-ilc simulate``: the mission's ``sitl.plant`` with its noise, no MAVLink.

It keeps the trial convention of SPEC.md (at rest at r[0] before every trial; y - r[0] is the
zero-state response of P(z) to u - r[0]) and, unless told otherwise, the number formats of the
MAVLink transport the mission flies with, so that ``simulate`` predicts what ``fly`` measures:
commands as the transport carries them (upload: 1e-7 deg integers; stream: float32 radians) and
the heading as ATTITUDE.yaw carries it (float32 radians, wrapped).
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

    @classmethod
    def for_mission(cls, mission, plant: Filter, first_trial: int = 0) -> SimulatedVehicle:
        """The vehicle ``gcs-ilc simulate`` flies: ``plant`` with the mission's ``sitl`` noise
        and the number formats of its ``vehicle.transport``."""
        s = mission.sitl
        return cls(
            plant,
            s.noise_std_deg,
            s.noise_frozen,
            s.seed,
            wire=mission.vehicle.transport,
            first_trial=first_trial,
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
        y = h0 + self.plant.apply(u - h0) + self.noise(self.trials_flown, u.size)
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
