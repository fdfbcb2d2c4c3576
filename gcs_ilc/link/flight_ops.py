"""Getting a real autopilot ready for a campaign and down again: telemetry rates (requested and
checked), the start rule (``vehicle.start: airborne`` or ``takeoff``), the hover point, landing.

Everything here follows the vehicle's profile (:mod:`gcs_ilc.link.profiles`); the facts and
their firmware sources are in ``docs/vehicle-protocol.md``. While waiting for the vehicle (the
climb, the landing) a lockstep link advances the vehicle's clock with TIMESYNC requests
(:mod:`gcs_ilc.link.clock`); a real autopilot just answers them.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from gcs_ilc.errors import LinkError, VehicleRefused
from gcs_ilc.link import profiles

# MAVLink message ids (common.xml) asked for by SET_MESSAGE_INTERVAL / REQUEST_MESSAGE
MSG_ATTITUDE = 30
MSG_LOCAL_POSITION_NED = 32
MSG_GLOBAL_POSITION_INT = 33
MSG_HOME_POSITION = 242
MSG_EXTENDED_SYS_STATE = 245
CMD_SET_MESSAGE_INTERVAL = 511
CMD_REQUEST_MESSAGE = 512
CMD_COMPONENT_ARM_DISARM = 400
CMD_NAV_TAKEOFF = 22

ATTITUDE_MIN_RATE_FACTOR = 2.0  # ATTITUDE at least twice the sample rate, or no flight
ATTITUDE_RATE_SLACK = 1.05
TAKEOFF_ALTITUDE_TOL_M = 0.15
LOCAL_POSITION_INTERVAL_S = 0.1
EXTENDED_SYS_STATE_INTERVAL_S = 0.5


class VehicleNotReady(LinkError):
    """The vehicle is not in a state the campaign may start from; nothing was commanded."""


@dataclass(frozen=True)
class HoverPoint:
    """Where the campaign holds the vehicle: LOCAL_POSITION_NED (m) at the start."""

    north_m: float
    east_m: float
    down_m: float

    def distance_m(self, x: float, y: float, z: float) -> float:
        return math.sqrt((x - self.north_m) ** 2 + (y - self.east_m) ** 2 + (z - self.down_m) ** 2)


class _Watch:
    """The latest message of each kind seen on a subscription queue."""

    def __init__(self, link, q):
        self.link, self.q = link, q
        self.latest: dict = {}
        self.attitude_times: list[int] = []
        self.statustext: list[str] = []

    def feed(self, msg) -> None:
        kind = msg.get_type()
        self.latest[kind] = msg
        if kind == "ATTITUDE":
            self.attitude_times.append(int(msg.time_boot_ms))
        elif kind == "STATUSTEXT":
            text = msg.text if isinstance(msg.text, str) else msg.text.decode(errors="replace")
            self.statustext.append(text.rstrip("\x00"))

    def drain(self, linger_s: float = 0.0) -> None:
        end = time.monotonic() + linger_s
        while (msg := self.link._get(self.q, end - time.monotonic())) is not None:
            self.feed(msg)


WATCHED = (
    "ATTITUDE",
    "LOCAL_POSITION_NED",
    "EXTENDED_SYS_STATE",
    "GLOBAL_POSITION_INT",
    "HOME_POSITION",
    "TIMESYNC",
    "STATUSTEXT",
    "PARAM_VALUE",
    "COMMAND_ACK",  # with PING: a lockstep clock probe's answer (clock._timesync)
    "PING",
)


class FlightOps:
    """Start, hover point and landing for a real autopilot. Part of the pymavlink link: uses its
    connection (``_subscribe``, ``_get``, ``_send``), command service (``_command``,
    ``_set_mode``) and clock (``_timesync``); ``self.profile`` is the vehicle's profile."""

    ATTITUDE_INTERVAL_MAX_S = 0.01  # ATTITUDE asked for at Ts / 10, at least every 10 ms
    _lag_waited_at_ms: float | None = None  # lockstep: the lagging report waited for (_advance)
    hover: HoverPoint | None = None
    step_ms: float | None = None  # lockstep: vehicle time per stepping message
    failsafe_param_value: float | None = None
    attitude_interval_ms: float | None = None

    # ------------------------------------------------------------------ waiting on the vehicle
    def _advance(self, watch: _Watch) -> bool:
        """Let vehicle time pass: one TIMESYNC step in lockstep, a short wait in real time. In
        lockstep no step is taken while the reports received lag the vehicle's clock by more
        than two steps (a slow link, e.g. MAVSDK's JSON hand-over): they catch up first, for
        as long as they keep coming. Reports that do not come were lost, and only a step makes
        new ones: waiting on for them stalled the takeoff at 20 % loss (the clock at 5.5 s,
        the last report 5.15 s, no step taken for a minute)."""
        if self.lockstep:
            now_ms = self._vehicle_next_ms
            latest = max(watch.attitude_times, default=None)
            if (
                now_ms is not None
                and latest is not None
                and self.step_ms
                and now_ms - latest > 2 * self.step_ms
                and latest != self._lag_waited_at_ms
            ):
                self._lag_waited_at_ms = latest  # one wait per report: then a step
                watch.drain(linger_s=max(0.02, self._step_timeout()))
                return False
            # a step only when the clock moved: a request that did not arrive (the probe saw
            # the clock stand) is no vehicle time, and at 40 % loss half of them counted as
            # steps made the waits' vehicle-time budgets run out at half their length. The
            # step is closed (clock._close_step: a PING after the request, answered after the
            # step's reports), every message read on the way fed to the watch: the caller's
            # "done?" sees all of the step's reports, so the steps a wait takes follow the
            # vehicle's reports, not this process's speed (a drain of what was queued just
            # after the answer, the reports before it dropped, made two takeoffs end at 5200
            # and 6000 ms)
            stepped = self._timesync(watch.q, tries=1, feed=watch.feed) is not None
            watch.drain()
            return stepped
        watch.drain(linger_s=0.05)
        return True

    def _wait_for(self, watch: _Watch, done, what: str, vehicle_s: float, wall_s: float):
        """Advance until ``done()`` is truthy; LinkError naming ``what`` after ``vehicle_s`` of
        vehicle time (lockstep) or ``wall_s`` of wall time."""
        steps = 0
        max_steps = math.inf
        if self.lockstep and self.step_ms:
            max_steps = vehicle_s * 1000.0 / self.step_ms
            # the vehicle's clock bounds the wait (each advance counts, stepped or not); a
            # lossy link only stretches the wall time a step takes (at 40 % loss the ATTITUDE
            # wait ran out of its 10 s, the takeoff out of its 66 s at 11.9 s of vehicle time):
            # wall time is bounded by the steps' budgets, and silence by vehicle.link_timeout_s
            wall_s = max(wall_s, max_steps * self._lockstep_step_budget_s())
        deadline = time.monotonic() + wall_s
        while True:
            watch.drain()
            result = done()
            if result:
                return result
            problem = self._link_gone()  # vehicle.link_timeout_s of silence, or a reboot
            if problem:
                raise LinkError(f"{what}: {problem}")
            if steps > max_steps or time.monotonic() > deadline:
                said = f" (vehicle said: {watch.statustext[-1]})" if watch.statustext else ""
                raise LinkError(f"{what}: not done within {vehicle_s:g} s{said}")
            steps += self._advance(watch)

    # ------------------------------------------------------------------ telemetry
    def _set_interval(self, msg_id: int, interval_s: float, name: str) -> None:
        self._command(
            f"set the {name} interval",
            CMD_SET_MESSAGE_INTERVAL,
            float(msg_id),
            float(round(interval_s * 1e6)),
        )

    def _measure_step(self, watch: _Watch) -> float | None:
        """Lockstep: the vehicle time one stepping message advances: the difference of the
        answers to two consecutive TIMESYNC requests each answered at its first try (a request
        whose answer was lost stepped the vehicle too, so a retry between them would measure
        two steps); asked until the measured loss cannot explain the silence."""
        prev = None
        for _ in range(max(30, self._tries_to_give_up())):
            r = self._timesync(watch.q, tries=1, feed=watch.feed)  # nothing read is dropped
            if r is not None and prev is not None:
                step = r.vehicle_ms - prev.vehicle_ms
                self._vehicle_next_ms = r.vehicle_ms + step  # the vehicle's time now
                return step
            prev = r
            if self._link_gone():
                break
        return None

    def _check_attitude_rate(self, watch: _Watch, sample_time_s: float) -> float:
        """The interval (ms of vehicle time) of ATTITUDE reports (lower quartile of those
        measured); VehicleNotReady when it is longer than half the sample time."""
        # only reports stamped after the request count (a slow link, e.g. MAVSDK's JSON
        # hand-over, still delivers older ones at the old rate): in lockstep the request took
        # effect at the start of the next step, in real time after the latest report seen
        if self.lockstep and self._vehicle_next_ms is not None:
            after = float(self._vehicle_next_ms)
        else:
            after = float(max(watch.attitude_times, default=-1))
        watch.attitude_times.clear()
        # 12 reports on a clean link; more on a lossy one, so that the lower quartile of the
        # intervals is still the stream's (at 40 % loss 12 gave 3 of 11 intervals at the
        # stream's 50 ms, the quartile 75 ms, and the vehicle was refused)
        need = max(12, math.ceil(12 / max(0.05, 1.0 - self._try_failure_p())))

        def fresh():
            return sorted({t for t in watch.attitude_times if t >= after})

        self._wait_for(
            watch,
            lambda: len(fresh()) >= need,
            "waiting for ATTITUDE reports",
            vehicle_s=max(5.0, 20 * sample_time_s) * need / 12,
            wall_s=10.0,
        )
        t = np.array(fresh(), dtype=float)
        # a lost report makes one interval a multiple of the stream's, never shorter: the
        # stream's interval is the 10th percentile (right while fewer than 9 in 10 are
        # lengthened; the median was not at 20 % loss, the lower quartile not at 40 %, where
        # ArduPilot's 50 ms intervals were 3 in 10), a stream slower than asked has only long
        # ones
        interval = float(np.percentile(np.diff(t), 10))
        limit = 1000.0 * sample_time_s / ATTITUDE_MIN_RATE_FACTOR
        # A stream goes out on the firmware's loop ticks, so single intervals differ from the
        # one asked for by up to a tick (PX4 SITL asked for 50 ms: 52, 48, 52, ...): 5 % slack.
        if interval > ATTITUDE_RATE_SLACK * limit:
            raise VehicleNotReady(
                f"ATTITUDE arrives every {interval:.0f} ms of vehicle time "
                f"({1000.0 / interval:.1f} Hz), below twice the sample rate "
                f"({ATTITUDE_MIN_RATE_FACTOR / sample_time_s:.0f} Hz) even after "
                "MAV_CMD_SET_MESSAGE_INTERVAL: the response cannot be sampled; not flying"
            )
        return interval

    def _read_param(self, watch: _Watch, name: str, timeout_s: float = 1.0) -> float | None:
        st = self._state
        watch.latest.pop("PARAM_VALUE", None)
        deadline = time.monotonic() + timeout_s
        for _ in range(2):
            self._send("param_request_read", st.system_id, st.component_id, name.encode(), -1)
            end = min(deadline, time.monotonic() + timeout_s / 2)
            while (msg := self._get(watch.q, end - time.monotonic())) is not None:
                watch.feed(msg)
                if msg.get_type() == "PARAM_VALUE":
                    pid = msg.param_id
                    pid = pid if isinstance(pid, str) else pid.decode(errors="replace")
                    if pid.rstrip("\x00") == name:
                        caps = getattr(self, "capabilities", None)
                        bytewise = (
                            self.profile.params_bytewise
                            if caps is None
                            else bool(caps & profiles.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE)
                        )
                        return profiles.decode_param(msg.param_value, msg.param_type, bytewise)
        return None

    # ------------------------------------------------------------------ the start
    def prepare(self, start: str, takeoff_altitude_m: float | None, sample_time_s: float) -> str:
        """Make a real autopilot ready for the campaign; returns one line saying what was done.

        Requests the telemetry rates and checks ATTITUDE against the sample rate; reads the
        offboard-loss failsafe parameter (PX4); then ``start == "airborne"``: refuses
        (VehicleNotReady, before any motor command) unless armed, in the air and holding;
        ``start == "takeoff"``: arms and takes off as the firmware wants (unless already
        airborne and holding), waits for the altitude. Captures the hover point."""
        p = self.profile
        ts_ms = 1000.0 * sample_time_s
        if self.lockstep:
            # A stepped clock is a simulator's: the vehicle's loop and estimator run on a
            # lattice counted from boot that the step is a multiple of (PX4 SITL's 4 ms sensor
            # step, ArduPilot SITL's loop), so reports at an interval dividing the step fall on
            # the sample instants themselves. Twice per step: the least the rule allows.
            attitude_interval_s = sample_time_s / ATTITUDE_MIN_RATE_FACTOR
        else:
            attitude_interval_s = min(sample_time_s / 10.0, self.ATTITUDE_INTERVAL_MAX_S)
        with self._subscribe(*WATCHED) as q:
            watch = _Watch(self, q)
            if self.lockstep:
                self.step_ms = self._measure_step(watch)
                if self.step_ms is None:
                    raise LinkError("lockstep: the vehicle does not answer TIMESYNC")
                if abs(self.step_ms - ts_ms) > 0.5:
                    raise VehicleNotReady(
                        f"lockstep: the vehicle steps {self.step_ms:g} ms per message, the "
                        f"mission's sample time is {ts_ms:g} ms (start sitl-mock with "
                        f"--step-ms {ts_ms:g} or from the same mission)"
                    )
            for msg_id, interval, name in (
                (MSG_ATTITUDE, attitude_interval_s, "ATTITUDE"),
                (MSG_LOCAL_POSITION_NED, LOCAL_POSITION_INTERVAL_S, "LOCAL_POSITION_NED"),
                (MSG_EXTENDED_SYS_STATE, EXTENDED_SYS_STATE_INTERVAL_S, "EXTENDED_SYS_STATE"),
            ):
                try:
                    self._set_interval(msg_id, interval, name)
                except VehicleRefused as exc:
                    raise VehicleNotReady(
                        f"the vehicle refused MAV_CMD_SET_MESSAGE_INTERVAL for {name} "
                        f"({exc.result}): its telemetry rate cannot be set; not flying"
                    ) from None
            self.attitude_interval_ms = self._check_attitude_rate(watch, sample_time_s)
            if p.failsafe_param:
                self.failsafe_param_value = self._read_param(watch, p.failsafe_param)
            self._wait_for(
                watch,
                lambda: (
                    "EXTENDED_SYS_STATE" in watch.latest and "LOCAL_POSITION_NED" in watch.latest
                ),
                "waiting for EXTENDED_SYS_STATE and LOCAL_POSITION_NED",
                vehicle_s=5.0,
                wall_s=5.0,
            )
            landed = watch.latest["EXTENDED_SYS_STATE"].landed_state
            mode = self._fresh_mode()
            problem = profiles.airborne_problem(p, self._armed(), landed, mode)
            if start == "airborne":
                if problem:
                    raise VehicleNotReady(
                        f"vehicle.start is airborne but {problem}: nothing was commanded "
                        "(take off and hold first, or use vehicle.start: takeoff)"
                    )
                done = "airborne and holding"
            elif problem is None:
                done = "already airborne and holding: no takeoff"
            else:
                if landed != profiles.MAV_LANDED_STATE_ON_GROUND:
                    raise VehicleNotReady(
                        f"vehicle.start is takeoff but {problem}, and it is not on the "
                        "ground either: nothing was commanded"
                    )
                self._takeoff(watch, float(takeoff_altitude_m))
                done = f"took off to {takeoff_altitude_m:g} m"
            pos = watch.latest["LOCAL_POSITION_NED"]
            self.hover = HoverPoint(float(pos.x), float(pos.y), float(pos.z))
        h = self.hover
        return (
            f"{done}; hover point N {h.north_m:.2f} E {h.east_m:.2f} D {h.down_m:.2f} m; "
            f"ATTITUDE every {self.attitude_interval_ms:.0f} ms"
        )

    def _takeoff(self, watch: _Watch, altitude_m: float) -> None:
        p = self.profile
        plan = p.takeoff
        start_z = float(watch.latest["LOCAL_POSITION_NED"].z)
        amsl = None
        if plan.altitude_is_amsl:
            # the answer can be lost as its ACK was not: asked again, as many times as the
            # measured loss needs (at 200 ms latency and 5 % loss one lost answer stopped the
            # takeoff: "not done within 2 s")
            tries = self._tries_to_give_up()
            for attempt in range(tries):
                self._command(
                    "request GLOBAL_POSITION_INT",
                    CMD_REQUEST_MESSAGE,
                    float(MSG_GLOBAL_POSITION_INT),
                )
                try:
                    self._wait_for(
                        watch,
                        lambda: "GLOBAL_POSITION_INT" in watch.latest,
                        "waiting for GLOBAL_POSITION_INT (the takeoff altitude is AMSL)",
                        vehicle_s=2.0,
                        wall_s=max(3.0, 8.0 * self._retry_s()),
                    )
                    break
                except LinkError:
                    if attempt == tries - 1 or self._link_gone():
                        raise
            amsl = watch.latest["GLOBAL_POSITION_INT"].alt / 1000.0
        if plan.mode_before_arming is not None and self._fresh_mode() != plan.mode_before_arming:
            self._set_mode(
                plan.mode_before_arming, f"set mode {p.mode_name(plan.mode_before_arming)}"
            )
        if not self._armed():
            try:
                self._arm()
            except VehicleRefused as exc:
                watch.drain(linger_s=0.05)
                said = f" (vehicle said: {watch.statustext[-1]})" if watch.statustext else ""
                raise VehicleNotReady(f"arming refused: {exc.result}{said}") from None
        nan = float("nan")
        try:
            self._command(
                "takeoff",
                CMD_NAV_TAKEOFF,
                0.0,
                0.0,
                0.0,
                nan,
                nan,
                nan,
                profiles.takeoff_altitude_param(p, altitude_m, amsl),
            )
        except VehicleRefused:
            # the answer to a retry: a takeoff whose ACK was lost has started, and ArduCopter
            # refuses another while not landed (FAILED; docs/autopilots.md, "Takeoff"), which
            # ended the campaign at 20 % loss. The vehicle's climb says which it was.
            if not self._climbing(watch, start_z):
                raise
        target_z = start_z - altitude_m

        def up():
            pos = watch.latest.get("LOCAL_POSITION_NED")
            ess = watch.latest.get("EXTENDED_SYS_STATE")
            return (
                pos is not None
                and ess is not None
                and ess.landed_state == profiles.MAV_LANDED_STATE_IN_AIR
                and abs(pos.z - target_z) < TAKEOFF_ALTITUDE_TOL_M
                and abs(pos.vz) < 0.1
                # lockstep: and holding at this step, by a HEARTBEAT asked for (the altitude
                # can be within the tolerance a step before the vehicle's own "reached",
                # sitl-mock: 0.1 m, and no step is taken while the mode is waited for below);
                # read from the heartbeat sent at the switch, the takeoff ended a wall-timed
                # number of steps later when that one was lost (the next comes 1 s of wall
                # time later, the climb stepped meanwhile)
                and (not self.lockstep or p.is_holding(self._requested_mode("takeoff")))
            )

        asked = time.monotonic()
        self._wait_for(
            watch,
            up,
            f"takeoff to {altitude_m:g} m",
            vehicle_s=30.0 + altitude_m,
            wall_s=60.0 + 2 * altitude_m,
        )
        # The mode comes with the HEARTBEAT (1 Hz of wall time in every clock mode): wait for
        # one newer than the takeoff command that shows Hold, without advancing the vehicle's
        # clock; a heartbeat from the climb still says AUTO.TAKEOFF, and the one sent at the
        # switch may be lost on a lossy link (the next comes a second later).
        deadline, mode = time.monotonic() + 2.5, None
        if self.lockstep:
            return  # holding: the answer to the request in up() said so
        while time.monotonic() < deadline:
            mode = self._mode_after(asked)
            if mode is not None and p.is_holding(mode):
                break
            watch.drain(linger_s=0.02)
        if mode is None or not p.is_holding(mode):
            now = "no heartbeat" if mode is None else p.mode_name(mode)
            raise LinkError(f"takeoff to {altitude_m:g} m: reached, but the vehicle is in {now}")

    def _climbing(self, watch: _Watch, start_z: float) -> bool:
        """Whether the vehicle is taking off: EXTENDED_SYS_STATE says TAKEOFF or IN_AIR, or it
        rose 5 cm, within 1 s of vehicle time (2 s of wall time in real time)."""

        def up():
            ess = watch.latest.get("EXTENDED_SYS_STATE")
            pos = watch.latest.get("LOCAL_POSITION_NED")
            return (
                ess is not None
                and ess.landed_state
                in (profiles.MAV_LANDED_STATE_TAKEOFF, profiles.MAV_LANDED_STATE_IN_AIR)
            ) or (pos is not None and pos.z < start_z - 0.05)

        watch.latest.pop("EXTENDED_SYS_STATE", None)
        try:
            self._wait_for(watch, up, "takeoff", vehicle_s=1.0, wall_s=2.0)
        except LinkError:
            return False
        return True

    # ------------------------------------------------------------------ the end
    def land(self, timeout_vehicle_s: float = 120.0) -> str:
        """Land (the profile's land mode) and wait until the vehicle reports it is on the
        ground; returns one line."""
        p = self.profile
        self._set_mode(p.land_mode, f"set mode {p.mode_name(p.land_mode)}")
        with self._subscribe(*WATCHED) as q:
            watch = _Watch(self, q)
            self._wait_for(
                watch,
                lambda: (
                    "EXTENDED_SYS_STATE" in watch.latest
                    and watch.latest["EXTENDED_SYS_STATE"].landed_state
                    == profiles.MAV_LANDED_STATE_ON_GROUND
                ),
                "landing",
                vehicle_s=timeout_vehicle_s,
                wall_s=timeout_vehicle_s + 30.0,
            )
        return f"landed ({p.mode_name(p.land_mode)})"
