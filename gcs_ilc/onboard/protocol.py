"""The onboard players' wire protocol (docs/onboard-players.md): pure encoding, no MAVLink I/O.

ArduPilot (Lua player): a trial is mission items MAV_CMD_DO_SEND_SCRIPT_MESSAGE after home;
PX4 (companion player): a trial is a mission (mission_type MISSION) addressed to the
companion's component, the same items. Both start on a trial id and report NAMED_VALUE_FLOAT.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

PROTOCOL_VERSION = 1
CMD_DO_SEND_SCRIPT_MESSAGE = 217
HEADER_ID = 65000  # param1 of the header item (a uint16 in AP_Mission)
SAMPLES_PER_ITEM = 3
MAX_TRIAL_ID = 1 << 24  # exact in the float32 of param4 and NAMED_VALUE_FLOAT.value
START_PARAM = "SCR_USER1"  # the Lua player's start channel
COMPANION_COMPONENT = 191  # MAV_COMP_ID_ONBOARD_COMPUTER
# A command half a sample or more after its due time stops the trial (reason 8): from then on
# the vehicle flew the previous heading longer than this one within the sample's interval.
LATE_LIMIT_SAMPLES = 0.5

# reasons carried by ilc_rej / ilc_stop (value of the NAMED_VALUE_FLOAT)
REASONS = {
    1: "not in GUIDED/OFFBOARD",
    2: "disarmed",
    3: "not flying",
    4: "no position estimate",
    5: "no valid upload",
    6: "trial id differs from the upload",
    7: "setpoint refused",
    8: "missed a sample deadline",
    9: "aborted by the ground station",
    10: "autopilot link lost",
}


@dataclass(frozen=True)
class Trial:
    """One trial as the players hold it."""

    trial_id: int
    sample_time_ms: int
    headings_deg: tuple[float, ...]


def late_ms(command_ms: int, t0_ms: int, k: int, sample_time_ms: int) -> int:
    """How late sample ``k``'s command was, in the whole milliseconds the reports are stamped
    in: its stamp ``command_ms`` minus its due time ``t0_ms + k * Ts`` (``t0_ms``: the trial
    start's stamp). The one measure of lateness: the companion judges each setpoint by the
    stamps it is about to send, the ground station by the stamps it received, so both judge
    the same number (the Lua player the same difference of its ``millis()`` readings)."""
    return int(command_ms) - (int(t0_ms) + int(k) * int(sample_time_ms))


def too_late(late: int, sample_time_ms: int) -> bool:
    """The one lateness rule of both players and the ground station: ``late_ms`` is half a
    sample or more (``2 * late >= Ts`` in integers, as ``ilc_player.lua`` tests it)."""
    return 2 * int(late) >= int(sample_time_ms)


def wrap180(deg: float) -> float:
    """Wrap to [-180, 180): the smallest magnitudes keep the most float32 resolution."""
    return (deg + 180.0) % 360.0 - 180.0


def encode_trial(headings_deg, sample_time_s: float, trial_id: int) -> list[dict]:
    """Mission items (MISSION_ITEM_INT fields) for seq 1.. (seq 0 is ArduPilot's home)."""
    headings = [float(h) for h in headings_deg]
    if not headings or not all(math.isfinite(h) for h in headings):
        raise ValueError("headings: expected a non-empty list of finite numbers")
    sample_time_ms = round(sample_time_s * 1000.0)
    if sample_time_ms < 1 or abs(sample_time_ms - sample_time_s * 1000.0) > 1e-6:
        raise ValueError(f"sample_time_s: expected whole milliseconds, got {sample_time_s}")
    if not 1 <= int(trial_id) < MAX_TRIAL_ID:
        raise ValueError(f"trial_id: expected 1..{MAX_TRIAL_ID - 1}, got {trial_id}")
    blocks = (len(headings) + SAMPLES_PER_ITEM - 1) // SAMPLES_PER_ITEM
    if blocks >= HEADER_ID:
        raise ValueError(f"headings: at most {SAMPLES_PER_ITEM * (HEADER_ID - 1)} samples")
    items = [
        _item(HEADER_ID, len(headings), sample_time_ms, int(trial_id)),
    ]
    wrapped = [wrap180(h) for h in headings]
    for j in range(blocks):
        chunk = wrapped[SAMPLES_PER_ITEM * j : SAMPLES_PER_ITEM * (j + 1)]
        chunk += [0.0] * (SAMPLES_PER_ITEM - len(chunk))
        items.append(_item(j, *chunk))
    return items


def decode_trial(items: list[dict]) -> Trial:
    """The inverse of encode_trial on the items after home; ValueError when malformed."""
    if not items:
        raise ValueError("no header item")
    head = items[0]
    if head["command"] != CMD_DO_SEND_SCRIPT_MESSAGE or head["param1"] != HEADER_ID:
        raise ValueError("the first item is not a gcs-ilc trial header")
    n, ts_ms, trial_id = head["param2"], head["param3"], head["param4"]
    if n < 1 or n != int(n) or ts_ms < 1 or ts_ms != int(ts_ms) or trial_id != int(trial_id):
        raise ValueError("malformed trial header")
    n, ts_ms = int(n), int(ts_ms)
    blocks = (n + SAMPLES_PER_ITEM - 1) // SAMPLES_PER_ITEM
    if len(items) != 1 + blocks:
        raise ValueError(f"expected {blocks} data items, got {len(items) - 1}")
    headings = []
    for j, item in enumerate(items[1:]):
        if item["command"] != CMD_DO_SEND_SCRIPT_MESSAGE or item["param1"] != j:
            raise ValueError(f"data item {j}: wrong command or index")
        headings.extend(item[f"param{i}"] for i in (2, 3, 4))
    values = tuple(float(h) for h in headings[:n])
    if not all(math.isfinite(h) for h in values):
        raise ValueError("non-finite heading")
    return Trial(int(trial_id), ts_ms, values)


def mission_item_fields(it: dict) -> tuple:
    """An item's MISSION_ITEM_INT fields from ``command`` to ``z`` in ``mission_item_int_send``
    order: command, current 0, autocontinue 1, param1..param4, x, y, z."""
    return (
        it["command"], 0, 1, it["param1"], it["param2"], it["param3"], it["param4"],
        it["x"], it["y"], it["z"],
    )  # fmt: skip


def _item(p1, p2, p3, p4) -> dict:
    return {
        "command": CMD_DO_SEND_SCRIPT_MESSAGE,
        "param1": float(p1),
        "param2": float(p2),
        "param3": float(p3),
        "param4": float(p4),
        "x": 0,
        "y": 0,
        "z": 0.0,
    }
