"""Pure encode/decode helpers for what goes on the wire (``docs/vehicle-protocol.md``).

No sockets, no pymavlink: headings to their wire forms and back, PX4 ``custom_mode``, and the
MAVLink 2 signing key. Every function here is a pure function of its arguments.
"""

from __future__ import annotations

import math
import os
import struct
from pathlib import Path

import numpy as np

from gcs_ilc.errors import MissionError

# MAV_CMD_CONDITION_YAW item: x is the authoritative heading in units of 1e-7 deg.
ITEM_X_UNITS_PER_DEG = 10_000_000

# PX4 main / sub modes (custom_mode = main << 16 | sub << 24).
PX4_MAIN_MANUAL = 1
PX4_MAIN_POSCTL = 3
PX4_MAIN_AUTO = 4
PX4_MAIN_OFFBOARD = 6
PX4_SUB_AUTO_MISSION = 4
PX4_SUB_AUTO_LOITER = 3

SIGNING_KEY_ENV = "GCS_ILC_SIGNING_KEY"
_F32 = struct.Struct("<f")  # IEEE float32, rounded to nearest as numpy's float32() rounds


def wrap_deg(heading_deg: float) -> float:
    """Heading wrapped to (-180, 180] degrees."""
    w = math.fmod(float(heading_deg) + 180.0, 360.0)
    if w <= 0.0:
        w += 360.0
    return w - 180.0


def wrap_deg_array(heading_deg) -> np.ndarray:
    """:func:`wrap_deg` over an array."""
    h = np.asarray(heading_deg, dtype=float)
    w = np.fmod(h + 180.0, 360.0)
    w = np.where(w <= 0.0, w + 360.0, w)
    return w - 180.0


def heading_to_yaw_rad(heading_deg: float) -> float:
    """Yaw for SET_POSITION_TARGET_LOCAL_NED: radians, wrapped to (-pi, pi], as the float32
    the message carries (returned as a Python float holding that float32 value)."""
    return _F32.unpack(_F32.pack(math.radians(wrap_deg(heading_deg))))[0]


def yaw_rad_to_heading_deg(yaw_rad: float) -> float:
    """A reported yaw (rad, as float32 on the wire) to wrapped degrees, in double precision."""
    return wrap_deg(math.degrees(float(yaw_rad)))


def heading_to_param1_deg(heading_deg: float) -> float:
    """CONDITION_YAW param1: the heading in [0, 360) degrees (for display only)."""
    p = math.fmod(float(heading_deg), 360.0)
    if p < 0.0:
        p += 360.0
    if p >= 360.0:  # fmod of a tiny negative number plus 360 can round to 360
        p = 0.0
    return p


def heading_to_item_x(heading_deg: float) -> int:
    """CONDITION_YAW item ``x``: the heading wrapped to (-180, 180] in int32 units of 1e-7 deg."""
    x = int(round(wrap_deg(heading_deg) * ITEM_X_UNITS_PER_DEG))
    # round() can land on -180 exactly, the same heading as +180: keep it inside the wrap.
    if x <= -180 * ITEM_X_UNITS_PER_DEG:
        x += 360 * ITEM_X_UNITS_PER_DEG
    return x


def item_x_to_heading_deg(x: int) -> float:
    """Inverse of :func:`heading_to_item_x`: wrapped degrees."""
    return int(x) / ITEM_X_UNITS_PER_DEG


def px4_custom_mode(main: int, sub: int = 0) -> int:
    """PX4 custom_mode from its main and sub mode: ``main << 16 | sub << 24``."""
    if not (0 <= main <= 255 and 0 <= sub <= 255):
        raise ValueError(f"PX4 main and sub modes must be 0..255, got main={main}, sub={sub}")
    return (main << 16) | (sub << 24)


def px4_mode_of(custom_mode: int) -> tuple[int, int]:
    """(main, sub) of a PX4 custom_mode."""
    cm = int(custom_mode)
    return (cm >> 16) & 0xFF, (cm >> 24) & 0xFF


CUSTOM_MODE_POSCTL = px4_custom_mode(PX4_MAIN_POSCTL)
CUSTOM_MODE_LOITER = px4_custom_mode(PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER)
CUSTOM_MODE_MISSION = px4_custom_mode(PX4_MAIN_AUTO, PX4_SUB_AUTO_MISSION)
CUSTOM_MODE_OFFBOARD = px4_custom_mode(PX4_MAIN_OFFBOARD)

_MODE_NAMES = {
    CUSTOM_MODE_POSCTL: "POSCTL",
    CUSTOM_MODE_LOITER: "AUTO.LOITER",
    CUSTOM_MODE_MISSION: "AUTO.MISSION",
    CUSTOM_MODE_OFFBOARD: "OFFBOARD",
}


def px4_mode_name(custom_mode: int) -> str:
    """A readable name of a PX4 custom_mode, e.g. ``"AUTO.LOITER"`` or ``"main 2 sub 0"``."""
    name = _MODE_NAMES.get(int(custom_mode))
    if name is not None:
        return name
    main, sub = px4_mode_of(custom_mode)
    return f"main {main} sub {sub}"


def parse_signing_key(text: str, where: str = "signing key") -> bytes:
    """The 32-byte MAVLink 2 secret key from 64 hexadecimal characters on one line.

    Surrounding whitespace and one trailing newline are allowed. The error never contains the
    text itself, only what was wrong with it.
    """
    body = text.strip()
    if "\n" in body or "\r" in body:
        raise MissionError(
            f"{where}: expected 64 hexadecimal characters on one line, "
            f"got {len(body.splitlines())} lines"
        )
    if len(body) != 64:
        raise MissionError(
            f"{where}: expected 64 hexadecimal characters, got {len(body)} characters"
        )
    try:
        key = bytes.fromhex(body)
    except ValueError:
        raise MissionError(
            f"{where}: expected 64 hexadecimal characters, got characters that are not hexadecimal"
        ) from None
    return key


def load_signing_key(
    path: str | os.PathLike | None = None, env_var: str = SIGNING_KEY_ENV
) -> bytes | None:
    """The signing key from ``path`` (a key file) or, without a path, from the environment
    variable ``env_var``; None when neither is given."""
    if path is not None:
        p = Path(path)
        try:
            text = p.read_text(encoding="ascii")
        except UnicodeDecodeError:
            raise MissionError(
                f"{p}:1: signing key: expected 64 hexadecimal characters, got non-ASCII bytes"
            ) from None
        except OSError as exc:
            raise MissionError(f"{p}: signing key file: cannot be read ({exc.strerror})") from None
        return parse_signing_key(text, where=f"{p}:1: signing key")
    value = os.environ.get(env_var)
    if value:
        return parse_signing_key(value, where=f"${env_var}")
    return None
