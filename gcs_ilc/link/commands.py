"""MAVLink command service: COMMAND_LONG with retries and ACKs, modes, arming, requests."""

from __future__ import annotations

import time

from gcs_ilc.errors import LinkError, VehicleRefused
from gcs_ilc.link.mav import (
    COMMAND_RETRY_S,
    COMMAND_TRIES,
    COMMAND_TRIES_HEARD,
    MISSION_RETRY_S,
    mavlink,
)


def _result_name(result: int) -> str:
    entry = mavlink.enums["MAV_RESULT"].get(result)
    return entry.name if entry is not None else str(result)


class CommandService:
    """Part of :class:`gcs_ilc.link.pymavlink_link.PymavlinkLink` (state lives there)."""

    def _request_autopilot_version(self):
        with self._subscribe("AUTOPILOT_VERSION", "COMMAND_ACK") as q:
            for attempt in range(COMMAND_TRIES):
                self._send_command(
                    mavlink.MAV_CMD_REQUEST_MESSAGE,
                    attempt,
                    mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
                )
                deadline = time.monotonic() + COMMAND_RETRY_S
                while (msg := self._get(q, deadline - time.monotonic())) is not None:
                    if msg.get_type() == "AUTOPILOT_VERSION":
                        return msg
                    if msg.command == mavlink.MAV_CMD_REQUEST_MESSAGE and msg.result not in (
                        mavlink.MAV_RESULT_ACCEPTED,
                        mavlink.MAV_RESULT_IN_PROGRESS,
                    ):
                        return None
        return None

    # ------------------------------------------------------------------ commands
    def _send_command(self, command, confirmation, *params):
        p = list(params) + [0.0] * (7 - len(params))
        st = self._state
        self._send("command_long", st.system_id, st.component_id, command, confirmation, *p)

    def _command(self, what: str, command: int, *params, done=None) -> None:
        """COMMAND_LONG with retries; VehicleRefused on a failure result. ``done()`` is evidence
        that the command took effect although its ACK was lost (then no retransmit).

        A try sent into an outage proves nothing, so the command is retried every
        COMMAND_RETRY_S for as long as the vehicle may still come back (``link_timeout_s`` of
        silence). It gives up, with the reason, when COMMAND_TRIES_HEARD tries went unanswered
        while the vehicle's heartbeats were arriving around them, or when the link is gone."""
        me = self._source[0]
        st = self._state
        first = time.monotonic()
        sends: list[float] = []
        with self._subscribe("COMMAND_ACK") as q:
            while True:
                sent = time.monotonic()
                self._send_command(command, min(len(sends), 255), *params)
                sends.append(sent)
                deadline = sent + COMMAND_RETRY_S
                while True:
                    msg = self._get(q, min(0.05, deadline - time.monotonic()))
                    if msg is not None:
                        if (
                            msg.command != command
                            or msg.get_srcComponent() != st.component_id
                            or getattr(msg, "target_system", 0) not in (0, me)
                        ):
                            continue
                        if msg.result == mavlink.MAV_RESULT_ACCEPTED:
                            if len(sends) == 1:
                                self._step_rtt_s.append(time.monotonic() - sent)
                            return
                        if msg.result == mavlink.MAV_RESULT_IN_PROGRESS:
                            deadline = time.monotonic() + COMMAND_RETRY_S
                            continue
                        raise VehicleRefused(what, _result_name(msg.result))
                    if done is not None and done():
                        return
                    if time.monotonic() >= deadline:
                        break
                heard = sum(self._heard_around(t) for t in sends)
                took = time.monotonic() - first
                tries = f"{len(sends)} tries over {took:.1f} s"
                if heard >= COMMAND_TRIES_HEARD:
                    raise LinkError(
                        f"{what}: no COMMAND_ACK from vehicle {st.system_id}/{st.component_id} "
                        f"({tries}; {heard} of them sent while its heartbeats were arriving)"
                    )
                gone = self._link_gone()
                if gone:
                    raise LinkError(f"{what}: no COMMAND_ACK ({tries}): {gone}")

    def _set_mode(self, custom_mode: int, what: str):
        """MAV_CMD_DO_SET_MODE in the vehicle's encoding (PX4: main, sub; ArduPilot: number)."""
        p1, p2, p3 = self.profile.set_mode_params(custom_mode, self._armed())
        self._command(what, mavlink.MAV_CMD_DO_SET_MODE, p1, p2, p3)
        self._note_mode(custom_mode)

    def _arm(self):
        self._command("arm", mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1, done=self._armed)

    # ------------------------------------------------------------------ lockstep stepping
    def _rtt_p90(self) -> float | None:
        if not self._step_rtt_s:
            return None
        rtts = sorted(self._step_rtt_s)
        return rtts[int(0.9 * (len(rtts) - 1))]

    # A premature step timeout only costs a clock probe here (never a doubled step).
    MIN_STEP_TIMEOUT_S = 0.01

    def _step_timeout(self) -> float:
        rtt = self._rtt_p90()
        floor = self.MIN_STEP_TIMEOUT_S
        return max(floor, 0.05) if rtt is None else max(floor, 4.0 * rtt)

    def _mission_timeout(self) -> float:
        """Per-message timeout of the mission protocol: MAVLink's 0.5 s, shortened to 8 round
        trips (not below 30 ms) once round trips were measured on this link."""
        rtt = self._rtt_p90()
        return MISSION_RETRY_S if rtt is None else min(MISSION_RETRY_S, max(0.03, 8.0 * rtt))

    def _probe_clock(self) -> bool:
        """Ask for the vehicle's current ATTITUDE (does not step it); False if not possible."""
        self._send_command(mavlink.MAV_CMD_REQUEST_MESSAGE, 0, mavlink.MAVLINK_MSG_ID_ATTITUDE)
        return True
