"""The upload transport on a real autopilot: the trial flown by an onboard player.

ArduPilot runs the Lua player (``gcs_ilc/onboard/ilc_player.lua``), PX4 the companion player
(``gcs-ilc onboard``); sitl-mock's ideal vehicle has its own built-in player (``upload.py``).
The wire protocol of both players is ``docs/onboard-players.md``; this is its ground side:

* before anything is flown (at connect): the player must be there, NAMED_VALUE_FLOAT
  ``ilc_ver`` = 1 from the autopilot (Lua) or a HEARTBEAT and ``ilc_ver`` from the companion's
  component (191); else one line and nothing is commanded;
* each trial: upload (``protocol.encode_trial``; after a home item at seq 0 for ArduPilot, to
  component 191 for the companion), download and compare command and params exactly; start
  (PARAM_SET SCR_USER1 = trial id / MAV_CMD_USER_1 to 191); collect the player's reports;
  when any sample is missing, ask for the record again (SCR_USER2 / MAV_CMD_USER_2) until it
  is whole, so a lossy or interrupted ground link costs time, not the trial;
* the record: the Lua player's own yaw reading at each sample's command time (``ilc_y``, or
  ``y<k>`` at ``t0 + c<k>`` when re-sent), the companion's copy of the autopilot's ATTITUDE
  (``ilc_att``, as stamped by the autopilot) plus the ATTITUDE it routed live; placed on the
  grid ``t0 + k * Ts`` of the vehicle clock by :func:`gcs_ilc.link.alignment.align_reports`.

Lockstep (sitl-mock only; the Lua player): the ground station moves the vehicle clock with
TIMESYNC requests while the player flies. The companion needs real time.
"""

from __future__ import annotations

import time

import numpy as np

from gcs_ilc.errors import LinkError, VehicleRefused
from gcs_ilc.link import wire
from gcs_ilc.link.alignment import align_reports
from gcs_ilc.link.base import TrialRecord, record_from
from gcs_ilc.link.mav import mavlink
from gcs_ilc.onboard import protocol

PLAYERS = ("auto", "lua", "companion", "none")
MAV_CMD_USER_1, MAV_CMD_USER_2 = 31010, 31011  # the companion's start and re-send (common.xml)
PARAM_TYPE_REAL32 = 9  # SCR_USER1..6 are AP_Float (AP_Scripting.cpp var_info)
AGAIN_PARAM = "SCR_USER2"
PRESENT_WAIT_S = 3.0  # ilc_ver is sent once a second while idle
STAMP_MS = 1.0  # time_boot_ms is whole milliseconds
AHRS_AGE_MS = 2.5  # the yaw a script reads is the 400 Hz main loop's last estimate
# A setpoint that reached the autopilot takes effect at its controller's next run, up to one
# cycle later (docs/autopilots.md, "when a received position + yaw setpoint takes effect"):
# PX4's MulticopterPositionControl runs on each vehicle_local_position, which EKF2 publishes
# per filter update (EKF2_PREDICT_US = 10 ms, a whole number of IMU periods: 2 of 5 ms with the
# firmware's IMU_INTEG_RATE 200 Hz, 2 of 4 ms in PX4 SITL); ArduCopter's guided target is read
# by the flight mode's run in every main loop (SCHED_LOOP_RATE 400 Hz).
CONTROLLER_CYCLE_MS = {"px4": 10.0, "ardupilot": 2.5}
# Lockstep: the steps a wait for the player's ilc_ver takes at most (PRESENT_WAIT_S of vehicle
# time by the TIMESYNC answers ends it first unless the vehicle steps less than 0.3 ms)
LOCKSTEP_WAIT_MAX_STEPS = 10_000
RESEND_TRIES = 20  # the Lua player's re-send requests per trial
# The companion's record is asked for window by window (at most RESEND_WINDOW_MS of it, about
# 110 reports at 100 Hz ATTITUDE: a burst a starved receiver's socket holds), for as long as
# requests bring something new; given up only after RESEND_IDLE_RTTS round trips (at least
# RESEND_IDLE_MIN_S) of a working link with nothing new, or when the link is lost for good
# (vehicle.link_timeout_s).
RESEND_WINDOW_MS = 1000.0
RESEND_IDLE_RTTS, RESEND_IDLE_MIN_S = 100, 5.0
# A command half a sample late or more is not the commanded sequence (both players stop there);
# the ground station refuses such a record from either player, so the rule does not rest on the
# player alone, and judges it as they do: protocol.late_ms of the stamps, protocol.too_late.
LATE_LIMIT_SAMPLES = protocol.LATE_LIMIT_SAMPLES
FIRMWARE = {"px4": "PX4", "ardupilot": "ArduPilot"}
# Which trial an id-less report is of. The players' reports carry no trial id except these
# markers (value = trial id), which open a stream (ilc_start: the live trial, and each
# companion reply; ilc_rs: each Lua reply) or end one (ilc_done, ilc_rse; ilc_stop ends a live
# trial too). A player sends on one link in order and never interleaves two streams, so an
# id-less report belongs to the stream last opened. Those a player sends only in a reply
# (ilc_t0h/ilc_t0l/ilc_n/ilc_why, c<k>/y<k>, ilc_att) count only inside a stream this trial's
# id opened: a reply the ground station asked for in an earlier trial (still being sent, or
# delayed) is not attributed to this one. The live ones below are stamped at or after their
# trial's start (the companion's ilc_k/ilc_owd also when re-sent: original stamps), so one
# stamped before the vehicle time the ground station had read when it sent the start is an
# earlier trial's; they also count before any marker, so a lost ilc_start costs nothing.
STREAM_MARKERS = ("ilc_start", "ilc_rs", "ilc_done", "ilc_rse")
LIVE_REPORTS = ("ilc_k", "ilc_y", "ilc_owd", "ilc_stop", "ilc_rej")


def choose_player(autopilot: str, requested: str = "auto") -> tuple[str | None, str | None]:
    """(player, problem) for the upload transport on ``autopilot`` (a profile name) with
    ``vehicle.player`` = ``requested``: ``builtin`` (ideal), ``lua`` (ArduPilot),
    ``companion`` (PX4), or None and why not. Pure."""
    natural = {"ideal": "builtin", "ardupilot": "lua", "px4": "companion"}.get(autopilot)
    name = FIRMWARE.get(autopilot, "sitl-mock's ideal vehicle")
    if requested == "none":
        return None, (
            f"vehicle.player is none: the upload transport needs an onboard player on {name}; "
            "use vehicle.transport: stream"
        )
    if natural is None:
        return None, f"no onboard player for autopilot {autopilot}; use vehicle.transport: stream"
    if requested in ("auto", natural):
        return natural, None
    if natural == "builtin":
        return None, (
            f"vehicle.player is {requested}: sitl-mock's ideal vehicle plays uploads with its "
            "built-in player (expected auto)"
        )
    fits = {"lua": "ArduPilot", "companion": "PX4"}[requested]
    return None, (
        f"vehicle.player is {requested}, which plays on {fits} only: this vehicle is {name} "
        f"(expected auto or {natural})"
    )


def _name(msg) -> str:
    n = msg.name
    return (n if isinstance(n, str) else n.decode(errors="replace")).rstrip("\x00")


class _PlayerRecord:
    """What a player reported about one trial (any order, repeats harmless)."""

    def __init__(self, trial_id: int):
        self.trial_id = trial_id
        self.started = False
        self.t0_ms: int | None = None
        self.t0_hi: int | None = None
        self.t0_lo: int | None = None
        self.command_ms: dict[int, int] = {}  # sample -> command time (vehicle clock)
        self.yaw_rad: dict[int, float] = {}  # Lua: sample -> yaw read at the command time
        self.attitude: dict[int, float] = {}  # companion: time_boot_ms -> ATTITUDE.yaw
        self.flown: int | None = None  # samples flown, once the player said it ended
        self.stop_reason: int | None = None  # 0: done
        self.refused: int | None = None
        self.resend_ended = False
        self.listening = False  # set when the start is sent: earlier reports are not ours
        # the vehicle's latest time_boot_ms the ground station had read when it sent the start:
        # every live report of this trial is stamped at or after it (None: not known)
        self.not_before_ms: int | None = None
        self.ours = False  # inside a stream this trial's id opened (ilc_start / ilc_rs = id)
        self.offsets: dict[int, int] = {}  # re-sent c<k>: command time - t0
        self.one_way_ms: float | None = None  # companion: its setpoints' one-way delay (ilc_owd)

    def feed(self, msg, player: str) -> None:
        kind = msg.get_type()
        if kind == "ATTITUDE":
            if player == "companion":
                self.attitude.setdefault(int(msg.time_boot_ms), float(msg.yaw))
            return
        if kind != "NAMED_VALUE_FLOAT":
            return
        name, value, t = _name(msg), float(msg.value), int(msg.time_boot_ms)
        if not self.listening:
            return  # reports of an earlier trial
        if name in STREAM_MARKERS:
            ours = value == self.trial_id
            self.ours = ours and name in ("ilc_start", "ilc_rs")  # an end closes the stream
            if not ours:
                return  # another trial's stream begins or ended: what follows is not ours
        elif name in LIVE_REPORTS:
            if self.not_before_ms is not None and t < self.not_before_ms:
                return  # stamped before our start was sent: an earlier trial's
        elif not self.ours and not (player == "lua" and self._after_start(t)):
            # only a reply this trial's id opened carries these; the Lua player's also when
            # stamped after this trial's t0: the script ends a reply when it reads the next
            # start, before that trial's t0, and stamps what it sends when it sends it, so a
            # reply whose ilc_rs was lost still counts (the companion's ilc_att keep their
            # original stamps: its replies need their marker)
            return
        if name == "ilc_start":
            self.started = True
            if player == "companion" or self.t0_ms is None:
                self.t0_ms = t
        elif name == "ilc_owd":
            if self.one_way_ms is None:
                self.one_way_ms = value
        elif name == "ilc_rej":
            if not self.started:
                self.refused = int(value)
        elif name == "ilc_k":
            self.started = True  # its ilc_start may have been lost
            self.command_ms.setdefault(int(value), t)
        elif name == "ilc_y" and player == "lua":
            k = self._k_at(t)
            if k is not None:
                self.yaw_rad.setdefault(k, value)
        elif name == "ilc_att":
            self.attitude.setdefault(t, value)
        elif name == "ilc_done":
            self.stop_reason = 0
        elif name == "ilc_stop":
            self.stop_reason = int(value)
            self.ours = False  # the live stream's last report
        elif name == "ilc_rs":
            self.started = True
        elif name == "ilc_rse":
            self.resend_ended = True
        elif name == "ilc_t0h":
            self.t0_hi = int(value)
        elif name == "ilc_t0l":
            self.t0_lo = int(value)
        elif name == "ilc_n":
            self.flown = int(value)
        elif name == "ilc_why":
            self.stop_reason = int(value)
        elif name[:1] in ("c", "y") and name[1:].isdigit():
            k = int(name[1:])
            if name[0] == "c":
                self.offsets.setdefault(k, int(value))
            else:
                self.yaw_rad.setdefault(k, value)
        if self.t0_hi is not None and self.t0_lo is not None:
            self.t0_ms = self.t0_hi * 65536 + self.t0_lo  # the player's own t0 wins
        if self.t0_ms is not None and self.offsets:
            for k, c in self.offsets.items():
                self.command_ms.setdefault(k, self.t0_ms + c)

    def _k_at(self, t: int) -> int | None:
        """The sample whose ilc_k carried stamp ``t`` (ilc_y follows its ilc_k, same run)."""
        for k, c in self.command_ms.items():
            if c == t:
                return k
        return None

    def _after_start(self, t_ms: int) -> bool:
        t0 = self.start_time()
        return t0 is not None and t_ms > t0

    def start_time(self) -> int | None:
        """t0: ilc_start's stamp, else (lost) sample 0's command time."""
        if self.t0_ms is not None:
            return self.t0_ms
        return self.command_ms.get(0)

    @property
    def ended(self) -> bool:
        return self.stop_reason is not None

    def expected(self, n: int) -> int:
        """How many samples the player commanded (all of them unless it stopped)."""
        if self.flown is not None:
            return self.flown
        if self.stop_reason not in (None, 0):
            return len(self.command_ms)
        return n

    def missing_windows(self, n: int, ts_ms: float, max_ms: float) -> list[tuple[float, float]]:
        """The companion's record still missing, as windows [lo, hi) of ms after t0 (each at
        most ``max_ms`` long), in time order; [(0, 1)] when only the start or end is unknown."""
        t0 = self.start_time()
        if t0 is None:
            return [(0.0, 1.0)]  # any reply carries ilc_start, ilc_n and ilc_why
        m = self.expected(n)
        want = [(k * ts_ms, (k + 1) * ts_ms) for k in range(m) if k not in self.command_ms]
        if self.one_way_ms is None:
            want.append((0.0, 1.0))  # ilc_owd comes with every reply's ilc_start
        if m > 0:
            times = sorted(self.attitude)
            last = (m - 1) * ts_ms
            if not times:
                want.append((-3 * ts_ms, last + 3 * ts_ms))
            else:
                first, end = times[0] - t0, times[-1] - t0
                if first > 0:
                    want.append((-3 * ts_ms, first + 1))
                if end < last:
                    want.append((end, last + 3 * ts_ms))
                for a, b in zip(times[:-1], times[1:], strict=True):
                    lo, hi = a - t0, b - t0
                    grid_after = (np.floor(lo / ts_ms) + 1) * ts_ms  # first grid point > lo
                    if hi - lo > ts_ms and grid_after < hi and grid_after <= last:
                        want.append((lo + 1, hi))
        if not want:
            return [] if self.ended else [(0.0, 1.0)]
        want.sort()
        merged = [list(want[0])]
        for lo, hi in want[1:]:
            if lo <= merged[-1][1]:
                merged[-1][1] = max(merged[-1][1], hi)
            else:
                merged.append([lo, hi])
        out = []
        for lo, hi in merged:
            while hi - lo > max_ms:
                out.append((lo, lo + max_ms))
                lo += max_ms
            out.append((lo, hi))
        return out

    def first_missing(self, n: int, player: str, ts_ms: float) -> int | None:
        """The first sample whose record is incomplete (None: whole)."""
        m = self.expected(n)
        for k in range(m):
            if k not in self.command_ms:
                return k
            if player == "lua" and k not in self.yaw_rad:
                return k
        t0 = self.start_time()
        if t0 is None:
            return 0
        if player == "companion" and m > 0:
            times = sorted(self.attitude)
            grid = t0 + np.arange(m) * ts_ms
            if not times or times[0] > grid[0] or times[-1] < grid[-1]:
                return 0 if not times or times[0] > grid[0] else m - 1
            gaps = np.diff(times)
            big = np.flatnonzero(gaps > ts_ms)
            for i in big:
                inside = (grid > times[i]) & (grid < times[i + 1])
                if inside.any():
                    return int(np.flatnonzero(inside)[0])
        return None


class PlayerTransport:
    """Part of the pymavlink link: the upload transport for PX4 and ArduPilot."""

    player: str = "auto"  # vehicle.player as asked
    player_kind: str | None = None  # what flies the uploads (choose_player)
    _player_trial_id = 0
    _player_resend_round = 0

    # ------------------------------------------------------------------ before the first trial
    def _check_player(self, system_id: int, component_id: int) -> None:
        """Choose the player and check it answers; LinkError (one line) before anything is
        commanded when it does not."""
        kind, problem = choose_player(self.profile.name, self.player)
        who = f"vehicle {system_id}/{component_id}"
        if problem:
            raise LinkError(f"{who}: {problem}; nothing was flown")
        self.player_kind = kind
        if kind == "builtin":
            return
        if not getattr(self, "_players_supported", True):
            raise LinkError(
                f"{who}: the upload transport on {FIRMWARE[self.profile.name]} (the {kind} "
                "player) needs the pymavlink backend; nothing was flown"
            )
        if kind == "companion" and self.lockstep:
            raise LinkError(
                f"{who}: the companion player runs in real time, not against a lockstep "
                "vehicle (vehicle.lockstep: false), or use vehicle.transport: stream; nothing "
                "was flown"
            )
        comp = self._player_component()
        version = self._wait_player_version(system_id, comp)
        if version is None:
            if kind == "lua":
                how = (
                    "no NAMED_VALUE_FLOAT ilc_ver from the autopilot within "
                    f"{PRESENT_WAIT_S:g} s: install the Lua player (gcs-ilc onboard-script, "
                    "docs/onboard-players.md)"
                )
            else:
                how = (
                    f"no HEARTBEAT and ilc_ver from the companion (component {comp}) within "
                    f"{PRESENT_WAIT_S:g} s: run gcs-ilc onboard between the autopilot and this "
                    "ground station (docs/onboard-players.md)"
                )
            raise LinkError(
                f"{who} is {FIRMWARE[self.profile.name]} and the upload transport needs its "
                f"onboard player: {how}, or use vehicle.transport: stream; nothing was flown"
            )
        if version != protocol.PROTOCOL_VERSION:
            raise LinkError(
                f"{who}: its {kind} player speaks protocol {version:g}, this gcs-ilc "
                f"{protocol.PROTOCOL_VERSION}: install the player of this version; nothing was "
                "flown"
            )
        self._player_trial_id = int(time.time()) % 100_000 * 10  # a fresh id after a restart

    def _player_component(self) -> int:
        return protocol.COMPANION_COMPONENT if self.player_kind == "companion" else 1

    def _wait_player_version(self, system_id: int, comp: int) -> float | None:
        heard_heartbeat = comp == 1
        found: list[float] = []

        def feed(msg) -> None:
            nonlocal heard_heartbeat
            if found or (msg.get_srcSystem(), msg.get_srcComponent()) != (system_id, comp):
                return
            if msg.get_type() == "HEARTBEAT":
                heard_heartbeat = True
            elif msg.get_type() == "NAMED_VALUE_FLOAT" and _name(msg) == "ilc_ver":
                if heard_heartbeat:
                    found.append(float(msg.value))

        with self._subscribe("NAMED_VALUE_FLOAT", "HEARTBEAT", "TIMESYNC", "PING") as q:
            if self.lockstep:  # the script's clock only moves when we step it
                return self._wait_player_version_lockstep(q, feed, found)
            end = time.monotonic() + PRESENT_WAIT_S
            while time.monotonic() < end and not found:
                msg = self._get(q, 0.2)
                while msg is not None and not found:
                    feed(msg)
                    msg = self._get(q, 0.0)
        return found[0] if found else None

    def _wait_player_version_lockstep(self, q, feed, found: list) -> float | None:
        """Lockstep: step the vehicle one step at a time (:meth:`_player_step`) until the
        player's ilc_ver is read, or PRESENT_WAIT_S of vehicle time passed by the TIMESYNC
        answers (the step is not measured yet at connect). The number of steps is the
        vehicle's: it does not depend on how fast this process reads. Gives up by wall time
        only when the vehicle answers no request at all, or after LOCKSTEP_WAIT_MAX_STEPS."""
        end = time.monotonic() + PRESENT_WAIT_S
        first_ms: float | None = None
        for _ in range(LOCKSTEP_WAIT_MAX_STEPS):
            before_ms = self._player_step(q, feed)
            if found:
                return found[0]
            if before_ms is not None:
                first_ms = before_ms if first_ms is None else first_ms
                if before_ms - first_ms >= 1000.0 * PRESENT_WAIT_S:
                    return None
            elif first_ms is None and time.monotonic() > end:
                return None  # nothing answers TIMESYNC: no clock we can move
            if self._link_gone():
                return None
        return None

    def _player_step(self, q, feed) -> float | None:
        """Lockstep: one vehicle step (a TIMESYNC request) and every report the step made,
        each given to ``feed`` (:meth:`VehicleClock._close_step`: the reply to a PING sent
        after the request closes the step); the vehicle time before the step (the request's
        answer, ms), None when that answer was not read. Keeps ``_vehicle_next_ms`` (the
        vehicle time after the step) when the answer came, else forgets it."""
        ts1 = time.monotonic_ns()
        sent = time.monotonic()
        self._send_timesync(ts1)
        reading, _ = self._close_step(q, feed, ts1, sent)
        before_ms = None if reading is None else reading.vehicle_ms
        step_ms = getattr(self, "step_ms", None)
        self._vehicle_next_ms = before_ms + step_ms if before_ms is not None and step_ms else None
        return before_ms

    # ------------------------------------------------------------------ one trial
    def _next_trial_id(self) -> int:
        self._player_trial_id = self._player_trial_id % (protocol.MAX_TRIAL_ID - 2) + 1
        return self._player_trial_id

    def _player_items(self, commands, trial_id: int) -> list[tuple]:
        st = self._state
        comp = self._player_component()
        trial = protocol.encode_trial(commands, self.sample_time_s, trial_id)
        out = []
        if self.player_kind == "lua":  # seq 0 is home in AP_Mission: any item, replaced
            out.append((st.system_id, comp, 0, 0, 16, 0, 1, 0, 0, 0, 0, 0, 0, 0.0, 0))
        for it in trial:
            out.append(
                (
                    st.system_id,
                    comp,
                    len(out),
                    mavlink.MAV_FRAME_MISSION,
                    *protocol.mission_item_fields(it),
                    mavlink.MAV_MISSION_TYPE_MISSION,
                )
            )
        return out

    def _upload_to_player(self, items, stats) -> None:
        """Upload, download, compare what the player reads: command and param1..4 (float32
        both ways) of every item after home."""
        comp = self._player_component()
        stats.update(self.upload_mission(items, target_component=comp))
        t = time.monotonic()
        got, download_stats = self._download_mission(target_component=comp)
        stats["verify_s"] = time.monotonic() - t
        stats.update(download_stats)
        skip = 1 if self.player_kind == "lua" else 0

        def key(i):
            return (i[4], *(float(np.float32(v)) for v in i[7:11]))

        want = [key(i) for i in items[skip:]]
        have = [key(i) for i in got[skip:]]
        if len(got) != len(items):
            raise LinkError(
                f"trial verify: the vehicle holds {len(got)} items, uploaded {len(items)}"
            )
        if want != have:
            k = next(j for j in range(len(want)) if want[j] != have[j])
            raise LinkError(
                f"trial verify: item {k + skip} differs: uploaded {want[k]}, holds {have[k]}"
            )

    def _set_player_param(self, q, name: str, value: float, rec, tries: int = 10) -> None:
        st = self._state
        for _ in range(tries):
            self._send("param_set", st.system_id, 1, name.encode(), float(value), PARAM_TYPE_REAL32)
            end = time.monotonic() + max(0.1, self._mission_timeout())
            while (msg := self._get(q, end - time.monotonic())) is not None:
                if msg.get_type() == "PARAM_VALUE":
                    pid = msg.param_id
                    pid = (pid if isinstance(pid, str) else pid.decode(errors="replace")).rstrip(
                        "\x00"
                    )
                    if pid == name and float(np.float32(msg.param_value)) == float(
                        np.float32(value)
                    ):
                        return
                else:
                    rec.feed(msg, self.player_kind)
            gone = self._link_gone()
            if gone:
                raise LinkError(f"PARAM_SET {name}: {gone}")
        raise LinkError(f"PARAM_SET {name}: no PARAM_VALUE after {tries} tries")

    def _companion_command(self, q, command: int, trial_id: int, rec, tries: int = 10) -> str:
        """MAV_CMD_USER_1/2 to the companion: 'accepted', or 'denied:<reason>'."""
        st = self._state
        comp = protocol.COMPANION_COMPONENT
        for attempt in range(tries):
            self._send(
                "command_long", st.system_id, comp, command, attempt, trial_id, 0, 0, 0, 0, 0, 0
            )
            end = time.monotonic() + 0.3
            while (msg := self._get(q, end - time.monotonic())) is not None:
                if msg.get_type() == "COMMAND_ACK":
                    if msg.command != command or msg.get_srcComponent() != comp:
                        continue
                    if msg.result == mavlink.MAV_RESULT_ACCEPTED:
                        return "accepted"
                    reason = int(getattr(msg, "result_param2", 0))
                    if attempt > 0 and reason == 9 and command == MAV_CMD_USER_1:
                        return "accepted"  # busy: our first try started it, its ACK was lost
                    return f"denied:{reason}"
                rec.feed(msg, self.player_kind)
            if rec.started:
                return "accepted"
            gone = self._link_gone()
            if gone:
                raise LinkError(f"start: {gone}")
        raise LinkError(f"the companion did not answer MAV_CMD_USER_{command - 31009}")

    def _player_wait(self, q, rec, wall_s: float, steps: int, until) -> None:
        """Collect reports until ``until()``, for ``wall_s`` (real time) or ``steps`` vehicle
        steps (lockstep: each a TIMESYNC request, :meth:`_player_step`; ``until()`` is asked
        after each step's reports are all read, so the steps taken are a function of the
        mission and the vehicle's answers, never of the machine's load)."""
        end = time.monotonic() + wall_s
        done_steps = 0
        while not until():
            if self.lockstep:
                if done_steps >= steps:
                    return
                self._player_step(q, lambda m: rec.feed(m, self.player_kind))
                done_steps += 1
            else:
                if time.monotonic() >= end:
                    return
                msg = self._get(q, min(0.05, end - time.monotonic()))
                if msg is not None:
                    rec.feed(msg, self.player_kind)
            if self._link_gone():
                return

    def _fly_player(self, commands, stats, progress) -> TrialRecord:
        n = len(commands)
        ts_ms = self.sample_time_s * 1000.0
        kind = self.player_kind
        p = self.profile
        reasons: list[str] = []
        trial_id = self._next_trial_id()
        rec = _PlayerRecord(trial_id)
        stats.update({"player": kind, "trial_id": trial_id, "autopilot": p.name})
        try:
            if kind == "companion" and self._fresh_mode() != p.hold_mode:
                # the companion takes the vehicle from Hold; our stream stops during the upload
                self._set_mode(p.hold_mode, f"set mode {p.mode_name(p.hold_mode)}")
            self._upload_to_player(self._player_items(commands, trial_id), stats)
        except VehicleRefused:
            raise
        except LinkError as exc:
            return self._player_record(commands, rec, [f"trial upload failed: {exc}"], stats)
        kinds = ("NAMED_VALUE_FLOAT", "ATTITUDE", "PARAM_VALUE", "COMMAND_ACK", "TIMESYNC", "PING")
        started_at = time.monotonic()
        with self._subscribe(*kinds) as q:
            try:
                rec.listening = True
                seen = getattr(self, "_boot_ms_max", -1)  # the vehicle's latest time_boot_ms
                rec.not_before_ms = int(seen) if seen >= 0 else None
                if kind == "lua":
                    self._set_player_param(q, protocol.START_PARAM, trial_id, rec)
                else:
                    answer = self._companion_command(q, MAV_CMD_USER_1, trial_id, rec)
                    if answer != "accepted":
                        rec.refused = int(answer.split(":")[1])
                self._player_wait(q, rec, 3.0, 10, lambda: rec.started or rec.refused is not None)
                if rec.refused is not None or not rec.started:
                    why = protocol.REASONS.get(rec.refused, "no ilc_start")
                    what = f"{rec.refused}: {why}" if rec.refused is not None else why
                    raise VehicleRefused(f"the {kind} player's start", what)
                self._note_mode(p.follow_mode)
                last = [-1]

                def ended():
                    k = max(rec.command_ms, default=-1)
                    if progress is not None and k != last[0]:
                        last[0] = k
                        progress(min(k + 1, n), n)
                    mode = self._mode_after(started_at)
                    if mode is not None and not self._player_mode_ok(mode):
                        reasons.append(
                            f"pilot took over: vehicle switched to {p.mode_name(mode)} during "
                            "the trial"
                        )
                        stats["pilot_took_over"] = True
                        return True
                    return rec.ended and rec.first_missing(n, kind, ts_ms) is None

                budget_s = n * self.sample_time_s + 3.0
                self._player_wait(q, rec, budget_s, n + 20, ended)
                resends = 0
                if kind == "companion" and not reasons:
                    resends = self._recover_companion(q, rec, trial_id, n, ts_ms, stats)
                while (
                    kind == "lua"
                    and not reasons
                    and (not rec.ended or rec.first_missing(n, kind, ts_ms) is not None)
                ):
                    if resends >= RESEND_TRIES or self._link_gone():
                        break
                    resends += 1
                    first = rec.first_missing(n, kind, ts_ms) or 0
                    self._ask_again(q, rec, trial_id, first)
                    rec.resend_ended = False
                    self._player_wait(
                        q,
                        rec,
                        1.0 + 0.02 * n,
                        3 + (n - first) // 10,
                        lambda: rec.ended and rec.first_missing(n, kind, ts_ms) is None,
                    )
                stats["player_resends"] = resends
            except LinkError as exc:
                reasons.append(self._link_problem() or str(exc))
        if kind == "companion" and not stats.get("pilot_took_over"):
            self._note_mode(p.hold_mode)  # the companion hands the vehicle to Hold
        return self._player_record(commands, rec, reasons, stats)

    def _recover_companion(self, q, rec, trial_id: int, n: int, ts_ms: float, stats) -> int:
        """Fetch what is missing of the companion's record, one window at a time
        (MAV_CMD_USER_2, param2..3 = the window in ms after t0), until it is whole; the
        number of requests. Gives up only after RESEND_IDLE_RTTS round trips (at least
        RESEND_IDLE_MIN_S) in which the vehicle's heartbeat kept coming and nothing new
        arrived, or when the link is gone (vehicle.link_timeout_s): an outage only delays."""
        st = self._state
        comp = protocol.COMPANION_COMPONENT
        rtts: list[float] = []

        def missing() -> float:  # how much is missing (ms of windows; live ATTITUDE after the
            # trial keeps arriving and must not count as progress)
            left = rec.missing_windows(n, ts_ms, RESEND_WINDOW_MS)
            return sum(hi - lo for lo, hi in left) + (0.0 if rec.ended else 1.0)

        requests, seen, progress_at = 0, missing(), time.monotonic()
        while True:
            windows = rec.missing_windows(n, ts_ms, RESEND_WINDOW_MS)
            if not windows or self._link_gone():
                break
            now = time.monotonic()
            rtt = float(np.median(rtts)) if rtts else None
            idle_s = max(RESEND_IDLE_MIN_S, RESEND_IDLE_RTTS * (rtt or 0.0))
            if now - progress_at > idle_s and not self._silent_between(progress_at, now):
                break  # the link worked all along and the player has nothing more
            # round robin: a window the player cannot fill does not hold up the others
            lo, hi = windows[requests % len(windows)]
            requests += 1
            rec.resend_ended = False
            sent = time.monotonic()
            self._send(
                "command_long", st.system_id, comp, MAV_CMD_USER_2, 0, trial_id, lo, hi, 0, 0, 0, 0
            )
            wait_s = 0.3 if rtt is None else max(0.05, 4.0 * rtt)
            end = sent + wait_s
            acked = False
            while not rec.resend_ended:
                msg = self._get(q, end - time.monotonic())
                if msg is None:
                    break
                if msg.get_type() == "COMMAND_ACK":
                    if msg.command == MAV_CMD_USER_2 and msg.get_srcComponent() == comp:
                        if msg.result != mavlink.MAV_RESULT_ACCEPTED:
                            return requests  # it holds another trial's record: nothing to get
                        if not acked:
                            rtts.append(time.monotonic() - sent)
                        acked = True
                        end = time.monotonic() + max(0.2, 4.0 * rtts[-1])  # the reply's burst
                    continue
                rec.feed(msg, self.player_kind)
                if acked and msg.get_type() == "NAMED_VALUE_FLOAT":
                    end = max(end, time.monotonic() + 0.05)  # still arriving
            if missing() < seen:
                seen, progress_at = missing(), time.monotonic()
        if rtts:
            stats["player_resend_rtt_ms_median"] = 1000.0 * float(np.median(rtts))
        return requests

    def _player_mode_ok(self, mode: int) -> bool:
        p = self.profile
        if self.player_kind == "lua":
            return mode == p.follow_mode
        return mode in (p.follow_mode, p.hold_mode)

    def _ask_again(self, q, rec, trial_id: int, first: int) -> None:
        """Ask the player for its record again from sample ``first``; an unanswered request
        (an outage still going on) is simply asked again later."""
        try:
            if self.player_kind == "lua":
                self._player_resend_round = (self._player_resend_round + 1) % 200
                value = 65536 * self._player_resend_round + first + 1
                self._set_player_param(q, AGAIN_PARAM, value, rec, tries=3)
            else:
                self._companion_command(q, MAV_CMD_USER_2, trial_id, rec, tries=3)
        except LinkError:
            if self._link_gone():
                raise

    # ------------------------------------------------------------------ the record
    def player_timing_ms(self, late_max_ms: float, one_way_ms: float) -> dict[str, float]:
        """How much later than its grid time ``t0 + k Ts`` sample k's command may have taken
        effect on the vehicle, by term (ms; their sum is the record's timing uncertainty, see
        gcs_ilc/link/alignment.py): the stamp resolution, the latest command of the trial, the
        command's trip from the player to the autopilot's controller (``one_way_ms``) and one
        controller cycle; for the Lua player also the age of the yaw it reads."""
        out = {"stamp": STAMP_MS, "late_max": float(late_max_ms), "one_way": float(one_way_ms)}
        out["controller_cycle"] = CONTROLLER_CYCLE_MS.get(self.profile.name, 0.0)
        if self.player_kind == "lua":
            out["ahrs_age"] = AHRS_AGE_MS
        return out

    def _player_one_way_ms(self, rec: _PlayerRecord) -> tuple[float, str]:
        """The command's measured trip from the player to the autopilot (ms) and where the
        figure comes from. The Lua player calls the autopilot in its own process: 0. The
        companion reports half the TIMESYNC round trip its clock offset came from (a stamp
        ``s`` of the autopilot clock then means arrival near ``s + rtt/2``); when that report
        never arrived, the ground station's own round trip to the vehicle, which crosses the
        companion-autopilot link both ways (larger, so still a bound), else one sample."""
        if self.player_kind != "companion":
            return 0.0, "in process"
        if rec.one_way_ms is not None:
            return float(rec.one_way_ms), "companion TIMESYNC rtt/2"
        rtt = self._rtt_p90()
        if rtt is not None:
            return 1000.0 * rtt, "ground round trip (no ilc_owd)"
        return self.sample_time_s * 1000.0, "one sample (no ilc_owd, no round trip)"

    def _player_record(self, commands, rec: _PlayerRecord, reasons, stats) -> TrialRecord:
        n = len(commands)
        ts_ms = self.sample_time_s * 1000.0
        kind = self.player_kind
        heading = np.full(n, np.nan)
        vtime = np.full(n, -1, dtype=np.int64)
        t0 = rec.start_time()
        flown = rec.expected(n) if rec.started else 0
        if t0 is not None and flown > 0:
            ts_whole = round(ts_ms)  # whole ms (protocol.encode_trial)
            late_of = {
                k: protocol.late_ms(c, t0, k, ts_whole) for k, c in rec.command_ms.items() if k < n
            }
            late = list(late_of.values())
            late_max = max(late) if late else 0.0
            stats["player_command_late_ms_max"] = float(late_max)
            stats["player_command_early_ms_max"] = float(max(0.0, -min(late, default=0.0)))
            if late and protocol.too_late(late_max, ts_whole) and not reasons:
                k = max(late_of, key=late_of.get)
                reasons.append(
                    f"the {kind} player commanded sample {k} {late_max:.0f} ms late (limit "
                    f"{LATE_LIMIT_SAMPLES:g} sample = {(ts_whole + 1) // 2} ms): the "
                    "vehicle did not fly the commanded sequence"
                )
            one_way, source = self._player_one_way_ms(rec)
            timing = self.player_timing_ms(late_max, one_way)
            unc = sum(timing.values())
            for term, ms in timing.items():  # flat: the run folder keeps plain values only
                stats[f"alignment_timing_{term}_ms"] = ms
            stats["player_one_way_ms_source"] = source
            if kind == "lua":
                pts = {
                    rec.command_ms[k]: rec.yaw_rad[k] for k in rec.yaw_rad if k in rec.command_ms
                }
                max_gap = 1.5 * ts_ms
            else:
                pts = dict(rec.attitude)
                max_gap = ts_ms
            t = np.array(sorted(pts), dtype=float)
            h = np.array([wire.yaw_rad_to_heading_deg(pts[int(x)]) for x in t])
            a = align_reports(t, h, float(t0), ts_ms, n, max_gap, unc)
            stats.update(a.stats())
            stats["alignment_t0_uncertainty_ms"] = unc
            stats["vehicle_t0_ms"] = t0
            heading = a.heading_deg.copy()
            heading[flown:] = np.nan
            ok = np.isfinite(heading)
            vtime[ok] = np.round(a.grid_ms[ok]).astype(np.int64)
            missing = int(np.count_nonzero(~ok[:flown]))
            if missing and not reasons:
                first = int(np.flatnonzero(~ok[:flown])[0])
                reasons.append(
                    f"{missing} of {n} samples not recovered from the {kind} player (first at "
                    f"sample {first}, after {stats.get('player_resends', 0)} requests)"
                )
        if rec.stop_reason not in (None, 0) and not reasons:
            why = protocol.REASONS.get(rec.stop_reason, "?")
            reasons.append(
                f"the {kind} player stopped at sample {flown}: reason {rec.stop_reason} ({why})"
            )
        if not rec.started and not reasons:
            reasons.append(f"the {kind} player did not start the trial")
        if rec.started and not rec.ended and not reasons:
            reasons.append(f"the {kind} player did not report the end of the trial")
        return record_from(
            heading, vtime, reasons, stats, flown, n, markers_seen=len(rec.command_ms)
        )
