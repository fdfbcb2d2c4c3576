"""Telemetry of the ideal vehicle: what it reported per step, placed on the trial's grid, judged.

Every plant step reports ATTITUDE and POSITION_TARGET_LOCAL_NED with the same ``time_boot_ms``;
sample k is the step at ``t0 + k * Ts`` (upload: ``t0`` from the ``ilc_seq`` start markers;
stream in lockstep: the step the first setpoint caused; stream in real time: the first step
after the first send whose echoed targets match the commands best). Lost step reports are asked
for again after the trial (REQUEST_MESSAGE with p2 = the step's ``time_boot_ms``, a sitl-mock
extension); NAMED_VALUE_INT ``hdg_e7`` (``--heading-e7``) gives a step's heading at 1e-7 deg.
"""

from __future__ import annotations

import math
import time

import numpy as np

from gcs_ilc.link import wire
from gcs_ilc.link.base import TrialRecord, record_from
from gcs_ilc.link.mav import (
    ECHO_TOL_DEG,
    mavlink,
)


class _Steps:
    """What the vehicle reported per plant step, keyed by its ``time_boot_ms``."""

    def __init__(self):
        self.heading = {}  # time_ms -> wrapped deg (ATTITUDE.yaw)
        self.target = {}  # time_ms -> wrapped deg (POSITION_TARGET_LOCAL_NED.yaw)
        self.rx = {}  # time_ms -> monotonic receive time of the first message of that step
        self.markers = {}  # ilc_seq value -> time_ms
        self.heading_e7 = {}  # time_ms -> wrapped deg from NAMED_VALUE_INT "hdg_e7" (if sent)
        self.item_reached = -1
        self.latest_ms = -1  # the latest time_ms of a heading or target report

    def feed(self, msg) -> int | None:
        """Store one message; return the step time it belongs to (None if not a step report)."""
        kind = msg.get_type()
        if kind == "ATTITUDE":
            t = msg.time_boot_ms
            self.heading.setdefault(t, wire.yaw_rad_to_heading_deg(msg.yaw))
        elif kind == "POSITION_TARGET_LOCAL_NED":
            t = msg.time_boot_ms
            self.target.setdefault(t, wire.yaw_rad_to_heading_deg(msg.yaw))
        elif kind == "NAMED_VALUE_INT":
            name = msg.name if isinstance(msg.name, str) else msg.name.decode(errors="replace")
            name = name.rstrip("\x00")
            if name == "ilc_seq":
                self.markers.setdefault(int(msg.value), msg.time_boot_ms)
            elif name == "hdg_e7":
                self.heading_e7.setdefault(msg.time_boot_ms, wire.item_x_to_heading_deg(msg.value))
            return None
        elif kind == "MISSION_ITEM_REACHED":
            self.item_reached = max(self.item_reached, msg.seq)
            return None
        else:
            return None
        self.rx.setdefault(t, getattr(msg, "_rx_mono", time.monotonic()))
        if t > self.latest_ms:
            self.latest_ms = t
        return t

    def times(self) -> list[int]:
        return sorted(set(self.heading) | set(self.target))


def _grid_index(t_ms: float, t0_ms: float, ts_ms: float, n: int) -> int | None:
    k = round((t_ms - t0_ms) / ts_ms)
    if 0 <= k < n and abs(t_ms - (t0_ms + k * ts_ms)) <= min(1.5, ts_ms / 4):
        return k
    return None


def build_record(
    steps: _Steps,
    t0_ms: float | None,
    commands_deg: np.ndarray,
    ts_ms: float,
    reasons: list[str],
    stats: dict,
    check_echo: bool,
    max_missing: int = 0,
    valid_until: int | None = None,
) -> TrialRecord:
    """Place the steps on the trial grid from ``t0_ms`` and judge the record.

    Invalid when a reason was given already, when any sample is missing, or (``check_echo``)
    when an echoed target differs from the command of its sample. Samples from the first one
    the vehicle did not fly as commanded (``valid_until``, or the first differing echo) on are
    left NaN: what is there is always the response to the commands. ``max_missing`` isolated
    missing samples (NaN, never filled in) may be tolerated; the default tolerates none."""
    n = len(commands_deg)
    heading = np.full(n, np.nan)
    echo = np.full(n, np.nan)
    vtime = np.full(n, -1, dtype=np.int64)
    reasons = list(reasons)
    if t0_ms is not None:
        fine = 0
        for t in set(steps.heading) | set(steps.heading_e7):
            k = _grid_index(t, t0_ms, ts_ms, n)
            if k is not None:
                # the 1e-7 deg heading of the same step where the vehicle sends one
                h = steps.heading.get(t)
                e7 = steps.heading_e7.get(t)
                if e7 is not None and (h is None or abs(wire.wrap_deg(e7 - h)) < 1e-3):
                    h = e7
                    fine += 1
                heading[k] = h
                vtime[k] = t
        if fine:
            stats["samples_at_1e7_deg"] = fine
        for t, y in steps.target.items():
            k = _grid_index(t, t0_ms, ts_ms, n)
            if k is not None:
                echo[k] = y
    elif not reasons:
        reasons.append("no trial start seen on the vehicle")
    cut = n if valid_until is None else max(0, min(n, valid_until))
    if check_echo and t0_ms is not None:
        want = wire.wrap_deg_array(commands_deg)
        diff = np.abs(wire.wrap_deg_array(echo - want))
        bad = np.flatnonzero(diff[:cut] > ECHO_TOL_DEG)  # NaN (echo lost) compares False
        if bad.size:
            k = int(bad[0])
            reasons.append(
                f"vehicle used target {echo[k]:.4f} deg at sample {k}, commanded {want[k]:.4f} deg"
            )
            cut = k
    if cut < n:
        heading[cut:] = np.nan
        vtime[cut:] = -1
        stats["flown_as_commanded"] = cut
    missing = np.flatnonzero(np.isnan(heading[:cut]))
    stats["missing_samples"] = int(missing.size)
    if missing.size and t0_ms is not None:
        runs = np.split(missing, np.flatnonzero(np.diff(missing) != 1) + 1)
        longest = max(len(r) for r in runs)
        stats["longest_gap_samples"] = int(longest)
        if missing.size > max_missing or longest > 1:
            reasons.append(
                f"{missing.size} of {n} samples missing (first at sample "
                f"{missing[0]}, longest gap {longest})"
            )
    return record_from(heading, vtime, reasons, stats, cut, n, target_echo_deg=echo)


HISTORY_WINDOW = 32  # requests for past reports in flight at once (_recover_missing)


class TelemetryService:
    """Part of :class:`gcs_ilc.link.pymavlink_link.PymavlinkLink` (state lives there)."""

    def _recover_missing(
        self, q, steps: _Steps, t0_ms, ts_ms: float, until: int, stats: dict
    ) -> None:
        """Ask again for the ATTITUDE / POSITION_TARGET_LOCAL_NED of trial steps that did not
        arrive: MAV_CMD_REQUEST_MESSAGE with p2 = the step's ``time_boot_ms`` (a sitl-mock
        extension for lossy links, ``docs/sitl-mock.md``; a vehicle without it answers with its
        current message, whose time matches no missing step, so nothing lands on the grid that
        was not that step's report), through :meth:`_request_past_reports`."""
        if t0_ms is None or until <= 0:
            return

        def wanted():
            want = []
            for k in range(until):
                t = round(t0_ms + k * ts_ms)
                if t not in steps.heading and t not in steps.heading_e7:
                    want.append((mavlink.MAVLINK_MSG_ID_ATTITUDE, t))
                if t not in steps.target:
                    want.append((mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED, t))
            return want

        self._request_past_reports(
            q, wanted, steps.feed, lambda: len(steps.heading) + len(steps.target), stats
        )

    def _request_past_reports(self, q, wanted, feed, count, stats: dict, copies: int = 1) -> None:
        """Ask again for past reports (``wanted()``: (message id, time_boot_ms) pairs still
        missing) with MAV_CMD_REQUEST_MESSAGE p2 = that time, pipelined a window at a time, in
        rounds until all came or more rounds in a row brought nothing than the measured loss
        explains. ``feed(msg)`` takes each message read; ``count()`` is how many reports are
        in hand (a round that did not raise it recovered nothing). ``copies``: each request
        sent that many times at once (a rest's one report; the vehicle answers every copy and
        is not stepped), and once all came the other copies' answers are read too, for as
        long as they keep coming (quiet for 2 round trips), not left to whatever reads next."""
        asked = got = 0
        barren = 0  # rounds in a row that recovered nothing
        # enough of those that the measured loss would explain them less than once in 1000
        # (2 on a clean link: a vehicle without the extension answers none)
        p_fail = min(0.98, self._try_failure_p())
        barren_max = max(2, math.ceil(math.log(1e-3) / math.log(p_fail))) if p_fail > 0 else 2
        self._history_asked.clear()  # (bounded: one trial's steps)
        # as many rounds as a request needs tries on the loss this link measured (commands.py)
        for attempt in range(self._tries_to_give_up()):
            want = wanted()
            if not want:
                break
            before = count()
            self._history_asked.update(t for _, t in want)  # their answers are not a reboot
            rtt = self._rtt_p90() or 0.05
            # a window at a time: each request is answered by two datagrams, and a burst of
            # hundreds fills the vehicle's UDP send buffer (208 KiB, about 200 small datagrams
            # until the ground station has read them), so the rest were never sent: 264
            # requests at once got 100 answers, and the rounds after it none
            for i in range(0, len(want), HISTORY_WINDOW):
                if i and not wanted():
                    break  # the window before brought the rest (answers to earlier rounds)
                for msg_id, t in want[i : i + HISTORY_WINDOW]:
                    for c in range(copies):
                        confirmation = min(255, attempt * copies + c)
                        self._send_command(
                            mavlink.MAV_CMD_REQUEST_MESSAGE, confirmation, msg_id, float(t)
                        )
                # wait 8 round trips, and for as long as answers keep coming (quiet for 4),
                # but no longer once every report wanted is in hand: at 20 % loss a rest asks
                # again for the report of one step in five, and each ask, answered in a
                # round trip, waited its 30 ms floor and the 20 ms of quiet after the answer
                # (6.0 of a 3-trial stream cell's 8.5 s of rests)
                now = time.monotonic()
                end, cap = now + max(0.03, 8.0 * rtt), now + 5.0
                while (msg := self._get(q, min(end, cap) - time.monotonic())) is not None:
                    had = count()
                    feed(msg)
                    if count() > had and not wanted():
                        if copies > 1:
                            quiet = max(0.003, 2.0 * rtt)
                            while (m := self._get(q, quiet)) is not None:
                                feed(m)
                        break
                    end = max(end, time.monotonic() + max(0.02, 4.0 * rtt))
            asked += len(want)
            gained = count() - before
            got += gained
            barren = 0 if gained else barren + 1
            if barren >= barren_max:
                break
        if asked:
            stats["reports_requested_again"] = asked
            stats["reports_recovered"] = got
