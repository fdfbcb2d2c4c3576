"""The upload transport: the trial as a mission the vehicle plays on its own clock."""

from __future__ import annotations

import time

import numpy as np

from gcs_ilc.errors import LinkError, VehicleRefused
from gcs_ilc.link import wire
from gcs_ilc.link.base import TrialRecord
from gcs_ilc.link.mav import (
    HEARTBEAT_PERIOD_S,
    mavlink,
)
from gcs_ilc.link.telemetry import _Steps, build_record


class UploadTransport:
    """Part of :class:`gcs_ilc.link.pymavlink_link.PymavlinkLink` (state lives there)."""

    # upload -----------------------------------------------------------
    def _items(self, commands: np.ndarray):
        st = self._state
        return [
            (
                st.system_id,
                st.component_id,
                k,
                mavlink.MAV_FRAME_MISSION,
                mavlink.MAV_CMD_CONDITION_YAW,
                int(k == 0),
                1,
                wire.heading_to_param1_deg(c),
                0.0,
                0.0,
                0.0,
                wire.heading_to_item_x(c),
                0,
                0.0,
                mavlink.MAV_MISSION_TYPE_MISSION,
            )
            for k, c in enumerate(commands)
        ]

    def _fly_upload(self, commands, stats, progress) -> TrialRecord:
        n = len(commands)
        ts_ms = self.sample_time_s * 1000.0
        reasons: list[str] = []
        try:
            self._before_upload()
            self._upload_verified(self._items(commands), stats)
        except VehicleRefused:
            raise
        except LinkError as exc:
            problem = self._link_problem()
            reason = problem or f"mission upload failed: {exc}"
            return build_record(_Steps(), None, commands, ts_ms, [reason], stats, False)
        steps = _Steps()
        kinds = ("ATTITUDE", "POSITION_TARGET_LOCAL_NED", "NAMED_VALUE_INT", "MISSION_ITEM_REACHED")
        if self.lockstep:
            wall_budget = 3.0 + n * 0.005
        else:
            wall_budget = 3.0 + n * self.sample_time_s
        with self._subscribe(*kinds) as q:
            try:
                self._start_mission(n, done=lambda: (self._drain(q, steps), bool(steps.markers))[1])
            except VehicleRefused:
                raise
            except LinkError as exc:
                return build_record(
                    steps, None, commands, ts_ms, [self._link_problem() or str(exc)], stats, False
                )
            started = time.monotonic()
            self._note_mode(wire.CUSTOM_MODE_MISSION)
            deadline = started + wall_budget
            ended_at = None
            last_progress = -1
            before = started
            while True:
                now = time.monotonic()
                if self._heartbeat_age() > 2 * HEARTBEAT_PERIOD_S:
                    # the vehicle plays the trial on its own: a silent link only delays its
                    # reports (asked for again below), so the wait stops while it is silent
                    deadline += now - before
                    if ended_at is not None:
                        ended_at += now - before
                before = now
                msg = self._get(q, 0.02)
                if msg is not None:
                    steps.feed(msg)
                t0 = self._upload_t0(steps, ts_ms)
                if t0 is not None:
                    last_t = t0 + (n - 1) * ts_ms
                    done_markers = max(steps.markers)
                    if progress is not None and done_markers != last_progress:
                        last_progress = done_markers
                        progress(min(done_markers + 1, n), n)
                    if (n - 1) in steps.markers and any(
                        abs(t - last_t) < 1.5 for t in steps.heading
                    ):
                        break
                if ended_at is None and (steps.item_reached >= n - 1 or (n - 1) in steps.markers):
                    ended_at = now
                if ended_at is not None and now - ended_at > 0.2 + 5 * self.sample_time_s:
                    break  # the end was seen, the last samples were lost
                mode = self._mode_after(started)
                if mode is not None and mode not in (
                    wire.CUSTOM_MODE_MISSION,
                    wire.CUSTOM_MODE_LOITER,
                ):
                    stats["pilot_took_over"] = True
                    reasons.append(
                        f"pilot took over: vehicle switched to "
                        f"{wire.px4_mode_name(mode)} during the trial"
                    )
                    break
                if mode == wire.CUSTOM_MODE_LOITER and ended_at is None:
                    ended_at = now  # playback over; collect stragglers, then judge coverage
                problem = self._link_gone()  # vehicle.link_timeout_s of silence, or a reboot
                if problem:
                    reasons.append(problem)
                    break
                if now > deadline:
                    reasons.append(f"trial did not end within {wall_budget:.1f} s wall")
                    break
            self._drain(q, steps)
            if not stats["pilot_took_over"] and self.recover_missing:
                self._recover_missing(q, steps, self._upload_t0(steps, ts_ms), ts_ms, n, stats)
        if not stats["pilot_took_over"]:
            self._note_mode(wire.CUSTOM_MODE_LOITER)  # the vehicle holds after the last item
        t0 = self._upload_t0(steps, ts_ms)
        if t0 is None and not reasons:
            reasons.append("no start marker (ilc_seq) received")
        elif t0 is not None and self._markers_disagree(steps, t0, ts_ms):
            reasons.append("start markers (ilc_seq) disagree on the trial's start time")
        stats["markers_seen"] = len(steps.markers)
        stats["vehicle_t0_ms"] = t0
        if progress is not None:
            progress(n, n)
        return build_record(
            steps,
            t0,
            commands,
            ts_ms,
            reasons,
            stats,
            check_echo=True,
            max_missing=self.max_missing_samples,
        )

    def _start_mission(self, n: int, done) -> None:
        """MAV_CMD_MISSION_START from item 0 to n - 1; ``done()`` tells it started anyway."""
        self._command("start mission", mavlink.MAV_CMD_MISSION_START, 0, n - 1, done=done)

    def _before_upload(self) -> None:
        """Hook: what a backend must stop before a mission plays (nothing here)."""

    @staticmethod
    def _upload_t0(steps: _Steps, ts_ms: float) -> float | None:
        if not steps.markers:
            return None
        k = min(steps.markers)
        return steps.markers[k] - k * ts_ms

    @staticmethod
    def _markers_disagree(steps: _Steps, t0: float, ts_ms: float) -> bool:
        return any(
            abs(t - (t0 + k * ts_ms)) > min(1.5, ts_ms / 4) for k, t in steps.markers.items()
        )
