"""The vehicle's clock over MAVLink: TIMESYNC requests, the clock offset, lockstep stepping.

TIMESYNC (MAVLink's time synchronisation): a request carries ``tc1 = 0`` and ``ts1`` = our time
in ns; the vehicle answers ``tc1`` = its own clock in ns and ``ts1`` echoed (ArduPilot
``GCS_MAVLINK::handle_timesync``: ``tc1 = AP_HAL::micros64() * 1000``; PX4
``MavlinkTimesync::handle_message``: ``tc1 = hrt_absolute_time() * 1000``).
In real time the offset between the clocks is ``tc1 - (ts1 + now) / 2``, good to half the round
trip. Against sitl-mock's px4 / ardupilot personalities in lockstep each request also advances
the vehicle's clock by one step and the answer carries the time before that step (the lockstep
contract in ``docs/vehicle-protocol.md``): the ground station advances time while it waits for
something by sending TIMESYNC requests, which a real autopilot simply answers.
"""

from __future__ import annotations

import time
from dataclasses import dataclass


@dataclass(frozen=True)
class ClockReading:
    """One TIMESYNC exchange: the vehicle's clock (ms) and our monotonic clock (s) around it."""

    vehicle_ms: float  # tc1 of the answer, in ms
    sent_mono_s: float
    received_mono_s: float

    @property
    def round_trip_s(self) -> float:
        return self.received_mono_s - self.sent_mono_s

    @property
    def offset_ms(self) -> float:
        """vehicle time minus our monotonic time (ms), taken at the middle of the round trip."""
        return self.vehicle_ms - 500.0 * (self.sent_mono_s + self.received_mono_s)


class VehicleClock:
    """TIMESYNC for a link that has ``_send``, ``_subscribe`` and ``_get`` (the pymavlink
    link's connection service)."""

    TIMESYNC_WAIT_S = 0.25

    def _timesync(self, q=None, tries: int | None = None) -> ClockReading | None:
        """One TIMESYNC request and its answer (None if none came back in ``tries``; by
        default 4, or as many as the link's measured loss needs, commands.py)."""
        if tries is None:
            sized = getattr(self, "_tries_to_give_up", None)
            tries = max(4, sized()) if sized is not None else 4
        if q is None:
            with self._subscribe("TIMESYNC") as q2:
                return self._timesync(q2, tries)
        for _ in range(tries):
            sent = time.monotonic()
            ts1 = time.monotonic_ns()
            self._send_timesync(ts1)
            deadline = sent + self.TIMESYNC_WAIT_S
            while (msg := self._get(q, deadline - time.monotonic())) is not None:
                if msg.get_type() != "TIMESYNC" or msg.tc1 == 0 or msg.ts1 != ts1:
                    continue
                reading = ClockReading(msg.tc1 / 1e6, sent, time.monotonic())
                step_ms = getattr(self, "step_ms", None)
                if getattr(self, "lockstep", False) and step_ms:
                    # the answer carries the time before this request's step
                    self._vehicle_next_ms = reading.vehicle_ms + step_ms
                return reading
        return None

    def _send_timesync(self, ts1_ns: int) -> None:
        self._send("timesync", 0, ts1_ns)

    def _clock_offset_ms(self, samples: int = 5) -> tuple[float, float] | None:
        """(offset, uncertainty) in ms from the TIMESYNC exchange with the shortest round trip
        of ``samples`` (real time only: in lockstep each request moves the vehicle clock)."""
        best = None
        with self._subscribe("TIMESYNC") as q:
            for _ in range(samples):
                r = self._timesync(q, tries=1)
                if r is not None and (best is None or r.round_trip_s < best.round_trip_s):
                    best = r
        if best is None:
            return None
        return best.offset_ms, 500.0 * best.round_trip_s + 1.0
