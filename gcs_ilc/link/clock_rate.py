"""How fast the vehicle's clock runs against ours: real time, faster, or stepped (lockstep).

Read from what every autopilot sends: the ``time_boot_ms`` of its ATTITUDE (and of the
LOCAL_POSITION_NED / GLOBAL_POSITION_INT it streams), against the wall time each arrived,
over a short window with nothing sent that could move a stepped clock. The window starts and
ends with a REQUEST_MESSAGE for ATTITUDE (MAV_CMD_REQUEST_MESSAGE, answered by PX4 and
ArduPilot; in sitl-mock's lockstep it does not step the clock), so a vehicle that streams
nothing still gives two readings. The rate is the least-squares slope of vehicle time on wall
time:

* about 1: real time (a real PX4 or ArduPilot, sitl-mock at 1x);
* about 0: the clock stands still until the ground station steps it (sitl-mock ``--lockstep``);
* anything else: a clock running S times the wall clock (sitl-mock ``--speedup S``, a PX4
  SITL with a speed factor), which a stream paced on the wall clock cannot follow.

No message is trusted that a real autopilot would not send, and nothing here names sitl-mock
on the wire.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

STAMPED = ("ATTITUDE", "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT")
WINDOW_S = 0.8  # wall time observed
ANSWER_WAIT_S = 0.3  # after the closing request, the time its answer may take
LOCKSTEP_BELOW = 0.25  # rate under which the clock counts as standing still
REAL_TIME = (0.6, 1.6)  # rates taken for real time (delays jitter under load)


@dataclass(frozen=True)
class ClockRate:
    """The vehicle's clock against the wall clock, from ``readings`` time-stamped messages."""

    rate: float | None  # vehicle seconds per wall second (None: too few readings)
    readings: int
    span_s: float  # wall time between the first and the last reading

    @property
    def kind(self) -> str:
        """``lockstep``, ``realtime``, ``fast``, ``slow`` or ``unknown``."""
        if self.rate is None:
            return "unknown"
        if self.rate < LOCKSTEP_BELOW:
            return "lockstep"
        if REAL_TIME[0] <= self.rate <= REAL_TIME[1]:
            return "realtime"
        return "fast" if self.rate > REAL_TIME[1] else "slow"

    def describe(self) -> str:
        if self.rate is None:
            return f"{self.readings} time-stamped messages in {self.span_s:.1f} s"
        return (
            f"time_boot_ms advanced {self.rate:.2f} s per wall second, {self.readings} "
            f"messages over {self.span_s:.1f} s"
        )

    def stream_refusal(self, ideal: bool) -> str | None:
        """Why the stream transport cannot fly this vehicle (None when it can)."""
        if self.kind not in ("fast", "slow"):
            return None
        how = "faster" if self.kind == "fast" else "slower"
        alternatives = "run it in real time (1x) or in lockstep (sitl-mock --lockstep)"
        if ideal:
            alternatives += ", or fly it with vehicle.transport: upload"
        return (
            f"the vehicle's clock runs {self.rate:.1f} times {how} than the wall clock "
            f"({self.describe()}): the stream transport sends one setpoint per sample_time_s "
            f"of wall time; {alternatives}"
        )


def rate_from(readings: list[tuple[float, float]]) -> ClockRate:
    """(wall s, vehicle ms) pairs -> the rate (least squares; None with under two distinct
    wall times 0.2 s apart)."""
    if len(readings) < 2:
        return ClockRate(None, len(readings), 0.0)
    wall = np.array([w for w, _ in readings])
    vehicle_s = np.array([v for _, v in readings]) / 1000.0
    span = float(wall.max() - wall.min())
    if span < 0.2:
        return ClockRate(None, len(readings), span)
    slope = np.polyfit(wall - wall.mean(), vehicle_s - vehicle_s.mean(), 1)[0]
    return ClockRate(float(max(0.0, slope)), len(readings), span)


class ClockRateProbe:
    """For a link with ``_subscribe``, ``_get`` and ``_probe_clock`` (both backends)."""

    def _measure_clock_rate(self, window_s: float = WINDOW_S) -> ClockRate:
        readings: list[tuple[float, float]] = []

        def take(msg):
            if msg is not None and msg.get_type() in STAMPED:
                readings.append((getattr(msg, "_rx_mono", time.monotonic()), msg.time_boot_ms))

        with self._subscribe(*STAMPED) as q:
            self._probe_clock()
            end = time.monotonic() + window_s
            while (left := end - time.monotonic()) > 0:
                take(self._get(q, left))
            self._probe_clock()  # the closing reading: its answer, or the stream's next
            asked = time.monotonic()
            end = asked + ANSWER_WAIT_S
            while (left := end - time.monotonic()) > 0:
                msg = self._get(q, left)
                take(msg)
                if msg is not None and msg.get_type() == "ATTITUDE" and readings[-1][0] >= asked:
                    break
        return rate_from(readings)

    def _find_clock(self) -> None:
        """At connect, when the link was not told the vehicle's clock (``lockstep=None``):
        measure it, take lockstep or real time from it, and refuse a stream against a clock
        it cannot pace (LinkError, before anything is commanded)."""
        if not getattr(self, "_clock_from_vehicle", False):
            return
        from gcs_ilc.errors import LinkError

        c = self._measure_clock_rate()
        self.clock_rate = c
        self.lockstep = c.kind == "lockstep"
        if self.transport == "stream":
            refusal = c.stream_refusal(ideal=not self.profile.real)
            if refusal:
                st = self._state
                raise LinkError(f"vehicle {st.system_id}/{st.component_id}: {refusal}")
