"""pymavlink imported once, as MAVLink 2 with the common dialect; the link's timing constants."""

from __future__ import annotations

import os
import sys

os.environ.setdefault("MAVLINK20", "1")
# mavutil imports the MAVLink 1 "all" dialect for PyInstaller's sake only, and ignores an
# ImportError of it: 15-20 ms of CPU before every connect for a dialect never used here
_V1_ALL = "pymavlink.dialects.v10.all"
_skip_v1_all = _V1_ALL not in sys.modules
if _skip_v1_all:
    sys.modules[_V1_ALL] = None  # type: ignore[assignment]  (its import raises ImportError)
try:
    from pymavlink import mavutil  # noqa: E402  (MAVLINK20 must be set before the import)
finally:
    if _skip_v1_all and sys.modules.get(_V1_ALL, ...) is None:
        del sys.modules[_V1_ALL]  # whoever needs it later imports it

if mavutil.mavlink.WIRE_PROTOCOL_VERSION != "2.0":  # imported earlier by someone else as v1
    os.environ["MAVLINK20"] = "1"
    mavutil.set_dialect("common")

mavlink = mavutil.mavlink

HEARTBEAT_PERIOD_S = 1.0
LINK_TIMEOUT_S = 3.0  # vehicle silence that spoils a trial ("link lost" in its record)
GIVE_UP_S = 30.0  # vehicle silence after which gcs-ilc stops (vehicle.link_timeout_s)
COMMAND_RETRY_S = 0.5
COMMAND_TRIES = 4  # AUTOPILOT_VERSION requests at connect
COMMAND_TRIES_HEARD = 8  # unanswered tries sent while the vehicle was heard, before giving up
REPLY_GAP_S = 0.5  # a pause in the vehicle's step reports worth remembering
HEARD_WITHIN_S = 1.25  # a try was "heard" when vehicle heartbeats came this close either side
MISSION_RETRY_S = 0.5
MISSION_TRIES = 5
MISSION_PATIENCE_S = MISSION_TRIES * MISSION_RETRY_S  # silence before giving up, however short
# the per-message timeout
ECHO_TOL_DEG = 1e-4  # echoed target (float32 rad) vs command
OFFBOARD_DENIALS_MAX = 5
FALLBACK_PROGRESS_STEPS = 20  # steps in OFFBOARD that make the next fallback a first one again
_RETRYABLE = ("MAV_RESULT_DENIED", "MAV_RESULT_TEMPORARILY_REJECTED")
