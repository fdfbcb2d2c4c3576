"""The one small interface between a campaign and a vehicle.

A campaign never sees MAVLink: it asks a :class:`VehicleLink` to connect, to bring the vehicle
to rest at a heading, to fly one trial's command sequence, and gets back a :class:`TrialRecord`
on the trial's own sample grid, aligned by the vehicle's timestamps. Backends live beside this
file (``pymavlink_link.py``, ``mavsdk_link.py``); ``simulated.py`` is the no-MAVLink stand-in
used by ``gcs-ilc simulate``. Wire protocol: ``docs/vehicle-protocol.md``.
"""

from __future__ import annotations

import abc
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class VehicleInfo:
    """What was learned about the vehicle on connect."""

    system_id: int
    component_id: int
    autopilot: str  # "px4", "ardupilot", ...
    description: str = ""


@dataclass(frozen=True)
class TrialRecord:
    """One flown trial on its sample grid (length N = len(commands)).

    ``heading_deg`` is the reported heading, wrapped as the vehicle sent it, NaN where a sample
    is missing; unwrapping against the reference is the campaign's job. ``vehicle_time_ms`` is
    the vehicle's ``time_boot_ms`` of each sample (-1 where missing). ``valid`` is False when the
    record cannot be learned from; ``reason`` says why in a few words.
    """

    heading_deg: np.ndarray
    vehicle_time_ms: np.ndarray
    valid: bool = True
    reason: str = ""
    target_echo_deg: np.ndarray | None = None
    stats: dict = field(default_factory=dict)


def record_from(
    heading_deg: np.ndarray,
    vehicle_time_ms: np.ndarray,
    reasons: list[str],
    stats: dict,
    flown: int,
    n: int,
    target_echo_deg: np.ndarray | None = None,
    **more_stats,
) -> TrialRecord:
    """The record of a trial judged by ``reasons`` (appended to, joined into ``reason``): a
    trial flown to sample ``flown`` of ``n`` with no other reason says it stopped there;
    ``stats`` gets ``pilot_took_over`` (False unless set), then ``more_stats``."""
    if flown < n and not reasons:
        reasons.append(f"trial stopped at sample {flown} of {n}")
    stats.setdefault("pilot_took_over", False)
    stats.update(more_stats)
    return TrialRecord(
        heading_deg=heading_deg,
        vehicle_time_ms=vehicle_time_ms,
        valid=not reasons,
        reason="; ".join(reasons),
        target_echo_deg=target_echo_deg,
        stats=stats,
    )


# (samples done, samples total[, heading_deg]): the MAVLink links add the latest heading the
# vehicle reported (wrapped, deg; None before any), for the live status
ProgressCallback = Callable[..., None]


class VehicleLink(abc.ABC):
    """A vehicle that can fly heading trials. Implementations translate their backend's errors
    into :mod:`gcs_ilc.errors` (LinkError, VehicleRefused, PilotTookOver) in one place."""

    @abc.abstractmethod
    def connect(self, timeout_s: float = 10.0) -> VehicleInfo:
        """Wait for the vehicle's heartbeat and handshake; raise LinkError on timeout."""

    last_record: TrialRecord | None = None  # the record of the last fly_trial

    @abc.abstractmethod
    def rest_at(
        self, heading_deg: float, tolerance_deg: float, samples: int, timeout_s: float
    ) -> float:
        """Arm if needed, take control (OFFBOARD with a setpoint stream at ``heading_deg``) and
        return the heading (wrapped degrees) once it changed by less than ``tolerance_deg`` over
        ``samples`` consecutive samples whose echoed target was ``heading_deg``. Raise LinkError
        on timeout or lost link, PilotTookOver if the vehicle leaves OFFBOARD while resting.

        The reported heading is a float32 in radians (about 1.4e-5 deg per step near +-180): a
        tolerance below that sees "no change" while the heading still creeps, so ask for enough
        ``samples`` (tens) when the tolerance is that small. Call ``fly_trial`` promptly: after
        the vehicle's offboard timeout (1 s) a stream trial first re-takes OFFBOARD with one more
        setpoint at this heading."""

    @abc.abstractmethod
    def fly_trial(
        self,
        commands_deg: np.ndarray,
        sample_time_s: float,
        progress: ProgressCallback | None = None,
    ) -> TrialRecord:
        """Fly one trial: one command per sample (continuous degrees, wrapped here for the
        wire). Return the record, also kept as ``last_record``. A lost link, missing samples or
        a mode change give an invalid record with ``reason``, never an exception; a mode change
        (a pilot taking over) also sets ``stats['pilot_took_over'] = True`` and the link stops
        commanding at once; stopping the campaign is the caller's decision. Raises LinkError
        only when the vehicle cannot be reached at all, VehicleRefused when it refuses the
        trial (e.g. a mission upload it denies)."""

    def prepare(  # noqa: B027 - a vehicle without a start rule (simulated, ideal) does nothing
        self, start: str, takeoff_altitude_m: float | None, sample_time_s: float
    ) -> str | None:
        """Get the vehicle ready for the campaign: ``start`` is ``"airborne"`` (refuse, raising
        LinkError before any motor command, unless armed, in the air and holding) or
        ``"takeoff"`` (arm, take off to ``takeoff_altitude_m``, wait for it). Returns one line
        saying what was done, or None when this vehicle has no such step."""
        return None

    def land(self) -> str | None:  # noqa: B027
        """Land and wait until on the ground; one line, or None when not applicable."""
        return None

    @abc.abstractmethod
    def hold(self) -> None:
        """Stop commanding and leave the vehicle holding (AUTO.LOITER). Never raises."""

    @abc.abstractmethod
    def close(self) -> None:
        """Release the connection. Never raises."""

    def set_tlog(self, path) -> None:  # noqa: B027 - optional for backends without raw access
        """Record raw traffic in both directions to ``path`` (a .tlog) until the next call;
        ``None`` stops recording."""

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False
