"""Autopilot profiles: how each firmware wants to be flown, as a small table plus the few
behaviours that differ. Pure: no sockets, no pymavlink (MAVLink numbers are spelled here).

A profile is chosen from the vehicle's HEARTBEAT ``autopilot`` (and, for sitl-mock's ``ideal``
vehicle, from its AUTOPILOT_VERSION). What each entry is based on, with the firmware file it was
read from, is in ``docs/vehicle-protocol.md``:

* PX4 (``src/modules/commander/px4_custom_mode.h``): ``custom_mode = main << 16 | sub << 24``;
  setpoints are followed in OFFBOARD (main 6); hold is AUTO.LOITER (4/3); takeoff is
  MAV_CMD_NAV_TAKEOFF with an AMSL altitude (``navigator_main.cpp``), after which PX4 holds
  (COM_TAKEOFF_ACT = 0); offboard loss: after COM_OF_LOSS_T (1.0 s) the mode COM_OBL_RC_ACT
  selects (default 0 = Position mode) (``commander_params.yaml``, ``failsafe.cpp``).
* ArduCopter (``ArduCopter/mode.h``, ``GCS_MAVLink_Copter.cpp``): ``custom_mode`` is the mode
  number; setpoints are followed in GUIDED (4), which also holds; LOITER 5 and BRAKE 17 hold;
  takeoff is GUIDED + arm + MAV_CMD_NAV_TAKEOFF with the altitude above home in param7.
  Position targets have no timeout in GUIDED, so a mode change is never a setpoint timeout.
* ideal (sitl-mock's simplified vehicle): PX4's mode numbers, the upload transport's onboard
  player, one ATTITUDE per step on the sample grid, echoes of every step's target.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass, field

# MAVLink numbers used below (common.xml); named here so this module needs no pymavlink.
MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_AUTOPILOT_PX4 = 12
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_LANDED_STATE_UNDEFINED = 0
MAV_LANDED_STATE_ON_GROUND = 1
MAV_LANDED_STATE_IN_AIR = 2
MAV_LANDED_STATE_TAKEOFF = 3
MAV_LANDED_STATE_LANDING = 4

# SET_POSITION_TARGET_LOCAL_NED type_mask: position (x, y, z) and yaw used; velocity,
# acceleration and yaw rate ignored (bits 3-8 and 11). Both firmwares read it the same way:
# PX4 mavlink_receiver.cpp handle_message_set_position_target_local_ned (ignored fields become
# NaN, yaw used unless bit 10), ArduCopter GCS_MAVLink_Copter.cpp (pos and not vel/acc ->
# mode_guided.set_destination(pos, use_yaw=true, yaw_cd)).
TYPE_MASK_POSITION_YAW = 0x9F8
MAV_FRAME_LOCAL_NED = 1


def _px4(main: int, sub: int = 0) -> int:
    return (main << 16) | (sub << 24)


@dataclass(frozen=True)
class TakeoffPlan:
    """What a takeoff takes on this firmware: the mode to be in before arming (None: any),
    and whether MAV_CMD_NAV_TAKEOFF's param7 is AMSL (PX4) or above home (ArduPilot)."""

    mode_before_arming: int | None
    altitude_is_amsl: bool


@dataclass(frozen=True)
class AutopilotProfile:
    """One firmware's table. ``modes`` maps custom_mode -> name."""

    name: str
    modes: dict = field(hash=False)
    follow_mode: int  # the mode in which setpoints are flown (OFFBOARD / GUIDED)
    hold_mode: int  # where gcs-ilc leaves the vehicle (AUTO.LOITER / LOITER)
    hold_modes: frozenset  # modes that count as "holding" for vehicle.start: airborne
    land_mode: int
    takeoff: TakeoffPlan
    setpoint_timeout_s: float | None  # follow mode left after this long without setpoints
    failsafe_param: str | None = None  # parameter naming the mode the timeout selects
    # param value -> the modes the failsafe may end in (PX4 falls back along a chain when the
    # selected mode cannot run, e.g. Position mode without manual control)
    failsafe_modes: dict = field(default_factory=dict, hash=False)
    failsafe_default: int | None = None  # the parameter's default value
    real: bool = True  # a real firmware (False: sitl-mock's ideal vehicle)
    echoes_targets: bool = False  # POSITION_TARGET_LOCAL_NED carries each step's yaw
    has_player: bool = False  # can play an uploaded trial (the upload transport)
    params_bytewise: bool = False  # integer parameters bytewise (when AUTOPILOT_VERSION is silent)

    def mode_name(self, custom_mode: int) -> str:
        name = self.modes.get(int(custom_mode))
        if name is not None:
            return name
        if self.name == "ardupilot":
            return f"mode {int(custom_mode)}"
        cm = int(custom_mode)
        return f"main {(cm >> 16) & 0xFF} sub {(cm >> 24) & 0xFF}"

    def set_mode_params(self, custom_mode: int, armed: bool) -> tuple[float, float, float]:
        """MAV_CMD_DO_SET_MODE param1..3 for ``custom_mode``: PX4 takes main and sub mode in
        p2, p3; ArduPilot the mode number in p2 (GCS_Common handle_command_do_set_mode)."""
        flags = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (128 if armed else 0)
        if self.name == "ardupilot":
            return float(flags), float(custom_mode), 0.0
        cm = int(custom_mode)
        return float(flags), float((cm >> 16) & 0xFF), float((cm >> 24) & 0xFF)

    def is_holding(self, custom_mode: int) -> bool:
        return int(custom_mode) in self.hold_modes

    def expected_failsafe_modes(self, param_value: float | None) -> frozenset:
        """The modes the setpoint-timeout failsafe can end in, given the parameter's value
        (None: not read, the default is assumed); empty when this firmware has no such
        failsafe or the action is not a mode (terminate, disarm)."""
        if self.failsafe_param is None:
            return frozenset()
        value = self.failsafe_default if param_value is None else int(round(param_value))
        return self.failsafe_modes.get(value, frozenset())

    def judge_mode_change(
        self, mode: int, since_last_step_s: float, failsafe_param_value: float | None = None
    ) -> tuple[str, str]:
        """Why the vehicle left the follow mode: ``("link", text)`` when the firmware's own
        setpoint-timeout failsafe explains it (the mode it selects, after a gap in our
        setpoints at least as long as its timeout), else ``("pilot", text)``: someone else
        switched modes, and gcs-ilc never takes control back."""
        name = self.mode_name(mode)
        expected = self.expected_failsafe_modes(failsafe_param_value)
        timeout = self.setpoint_timeout_s
        if int(mode) in expected and timeout is not None and since_last_step_s >= 0.8 * timeout:
            return (
                "link",
                f"link lost: vehicle switched to {name}, its offboard-loss failsafe "
                f"({self.failsafe_param}) after {since_last_step_s:.1f} s without setpoints",
            )
        return "pilot", f"pilot took over: vehicle switched to {name} during the trial"


# PX4 ------------------------------------------------------------------------------------------
PX4_MANUAL = _px4(1)
PX4_ALTCTL = _px4(2)
PX4_POSCTL = _px4(3)
PX4_AUTO_READY = _px4(4, 1)
PX4_AUTO_TAKEOFF = _px4(4, 2)
PX4_AUTO_LOITER = _px4(4, 3)
PX4_AUTO_MISSION = _px4(4, 4)
PX4_AUTO_RTL = _px4(4, 5)
PX4_AUTO_LAND = _px4(4, 6)
PX4_ACRO = _px4(5)
PX4_OFFBOARD = _px4(6)
PX4_STABILIZED = _px4(7)

_PX4_MODES = {
    PX4_MANUAL: "MANUAL",
    PX4_ALTCTL: "ALTCTL",
    PX4_POSCTL: "POSCTL",
    PX4_AUTO_READY: "AUTO.READY",
    PX4_AUTO_TAKEOFF: "AUTO.TAKEOFF",
    PX4_AUTO_LOITER: "AUTO.LOITER",
    PX4_AUTO_MISSION: "AUTO.MISSION",
    PX4_AUTO_RTL: "AUTO.RTL",
    PX4_AUTO_LAND: "AUTO.LAND",
    PX4_ACRO: "ACRO",
    PX4_OFFBOARD: "OFFBOARD",
    PX4_STABILIZED: "STABILIZED",
}

_PX4_FALLBACK = (
    PX4_POSCTL,
    PX4_ALTCTL,
    PX4_STABILIZED,
    PX4_AUTO_LOITER,
    PX4_AUTO_RTL,
    PX4_AUTO_LAND,
)

PX4 = AutopilotProfile(
    name="px4",
    modes=_PX4_MODES,
    follow_mode=PX4_OFFBOARD,
    hold_mode=PX4_AUTO_LOITER,
    hold_modes=frozenset({PX4_AUTO_LOITER}),
    land_mode=PX4_AUTO_LAND,
    takeoff=TakeoffPlan(mode_before_arming=None, altitude_is_amsl=True),
    setpoint_timeout_s=1.0,  # COM_OF_LOSS_T default
    failsafe_param="COM_OBL_RC_ACT",
    # COM_OBL_RC_ACT: 0 Position, 1 Altitude, 2 Stabilized, 3 Return, 4 Land, 5 Hold; a mode
    # that cannot run falls through to the next (failsafe/framework.cpp: PosCtrl -> AltCtrl ->
    # Stab -> Hold -> RTL -> Land)
    failsafe_modes={
        0: frozenset(_PX4_FALLBACK[0:]),
        1: frozenset(_PX4_FALLBACK[1:]),
        2: frozenset(_PX4_FALLBACK[2:]),
        5: frozenset(_PX4_FALLBACK[3:]),
        3: frozenset(_PX4_FALLBACK[4:]),
        4: frozenset(_PX4_FALLBACK[5:]),
    },
    failsafe_default=0,
    params_bytewise=True,
)

# ArduCopter -------------------------------------------------------------------------------------
COPTER_STABILIZE = 0
COPTER_ALT_HOLD = 2
COPTER_AUTO = 3
COPTER_GUIDED = 4
COPTER_LOITER = 5
COPTER_RTL = 6
COPTER_LAND = 9
COPTER_POSHOLD = 16
COPTER_BRAKE = 17
COPTER_SMART_RTL = 21

_COPTER_MODES = {
    0: "STABILIZE",
    1: "ACRO",
    2: "ALT_HOLD",
    3: "AUTO",
    4: "GUIDED",
    5: "LOITER",
    6: "RTL",
    7: "CIRCLE",
    9: "LAND",
    11: "DRIFT",
    13: "SPORT",
    14: "FLIP",
    15: "AUTOTUNE",
    16: "POSHOLD",
    17: "BRAKE",
    18: "THROW",
    19: "AVOID_ADSB",
    20: "GUIDED_NOGPS",
    21: "SMART_RTL",
}

ARDUPILOT = AutopilotProfile(
    name="ardupilot",
    modes=_COPTER_MODES,
    follow_mode=COPTER_GUIDED,
    hold_mode=COPTER_LOITER,
    hold_modes=frozenset({COPTER_GUIDED, COPTER_LOITER, COPTER_BRAKE, COPTER_POSHOLD}),
    land_mode=COPTER_LAND,
    takeoff=TakeoffPlan(mode_before_arming=COPTER_GUIDED, altitude_is_amsl=False),
    setpoint_timeout_s=None,  # GUIDED position targets do not time out
)

# sitl-mock's ideal vehicle (PX4 mode numbers, not a real firmware) -----------------------------
IDEAL = AutopilotProfile(
    name="ideal",
    modes=_PX4_MODES,
    follow_mode=PX4_OFFBOARD,
    hold_mode=PX4_AUTO_LOITER,
    hold_modes=frozenset({PX4_AUTO_LOITER}),
    land_mode=PX4_AUTO_LAND,
    takeoff=TakeoffPlan(mode_before_arming=None, altitude_is_amsl=True),
    setpoint_timeout_s=1.0,
    failsafe_param=None,
    real=False,
    echoes_targets=True,
    has_player=True,
)

PROFILES = {p.name: p for p in (PX4, ARDUPILOT, IDEAL)}


class UnsupportedAutopilot(ValueError):
    """The HEARTBEAT names an autopilot gcs-ilc has no profile for."""


def choose_profile(heartbeat_autopilot: int, ideal: bool = False) -> AutopilotProfile:
    """The profile for a vehicle: from HEARTBEAT.autopilot; ``ideal`` when the vehicle said it
    is sitl-mock's ideal vehicle (see ``docs/vehicle-protocol.md``)."""
    if heartbeat_autopilot == MAV_AUTOPILOT_PX4:
        return IDEAL if ideal else PX4
    if heartbeat_autopilot == MAV_AUTOPILOT_ARDUPILOTMEGA:
        return ARDUPILOT
    raise UnsupportedAutopilot(
        f"expected a PX4 or ArduPilot autopilot (HEARTBEAT autopilot {MAV_AUTOPILOT_PX4} or "
        f"{MAV_AUTOPILOT_ARDUPILOTMEGA}), got autopilot {heartbeat_autopilot}"
    )


MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE = 16
_INT_PARAM_TYPES = {1: "<B", 2: "<b", 3: "<H", 4: "<h", 5: "<I", 6: "<i"}  # MAV_PARAM_TYPE


def decode_param(value: float, param_type: int, bytewise: bool) -> float:
    """A PARAM_VALUE's number. Integer parameters travel either bytewise (PX4: the integer's
    bytes in the float's four, MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE) or as a C cast
    to float (ArduPilot); floats as they are."""
    fmt = _INT_PARAM_TYPES.get(int(param_type))
    if fmt is None or not bytewise:
        return float(value)
    raw = struct.pack("<f", value)
    size = struct.calcsize(fmt)
    return float(struct.unpack(fmt, raw[:size])[0])


def landed_state_name(state: int) -> str:
    return {
        MAV_LANDED_STATE_UNDEFINED: "undefined",
        MAV_LANDED_STATE_ON_GROUND: "on the ground",
        MAV_LANDED_STATE_IN_AIR: "in the air",
        MAV_LANDED_STATE_TAKEOFF: "taking off",
        MAV_LANDED_STATE_LANDING: "landing",
    }.get(int(state), f"landed state {state}")


def airborne_problem(
    profile: AutopilotProfile, armed: bool, landed_state: int | None, custom_mode: int
) -> str | None:
    """Why a vehicle is not ready for ``vehicle.start: airborne`` (None: it is): it must be
    armed, in the air (EXTENDED_SYS_STATE landed_state IN_AIR) and in a hold mode."""
    if not armed:
        return "the vehicle is disarmed"
    if landed_state is None:
        return "the vehicle does not report its landed state (EXTENDED_SYS_STATE)"
    if landed_state != MAV_LANDED_STATE_IN_AIR:
        return f"the vehicle is {landed_state_name(landed_state)}, not in the air"
    if not profile.is_holding(custom_mode):
        holds = ", ".join(sorted(profile.mode_name(m) for m in profile.hold_modes))
        return f"the vehicle is in {profile.mode_name(custom_mode)}, not holding ({holds})"
    return None


def takeoff_altitude_param(
    profile: AutopilotProfile, takeoff_altitude_m: float, amsl_now_m: float | None
) -> float:
    """MAV_CMD_NAV_TAKEOFF param7: PX4 wants the target altitude AMSL (navigator_main.cpp:
    ``rep->current.alt = cmd.param7``), ArduCopter the altitude above home
    (handle_MAV_CMD_NAV_TAKEOFF, frame GLOBAL_RELATIVE_ALT)."""
    if not profile.takeoff.altitude_is_amsl:
        return float(takeoff_altitude_m)
    if amsl_now_m is None or not math.isfinite(amsl_now_m):
        raise ValueError("a PX4 takeoff needs the vehicle's AMSL altitude (GLOBAL_POSITION_INT)")
    return float(amsl_now_m + takeoff_altitude_m)
