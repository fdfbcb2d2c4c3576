"""The mission keys of a real autopilot: vehicle.start / takeoff_altitude_m / land_at_end and
sitl.autopilot / yaw_rate_limit_deg_s (validated, round-tripped, one line per problem)."""

from __future__ import annotations

import pytest

from gcs_ilc.errors import MissionError
from gcs_ilc.mission import mission_to_yaml, parse_mission_text

BASE = """\
name: t
sample_time_s: 0.1
reference:
  waypoints: [[0, 0], [1, 10], [2, 0]]
model:
  num: [0, 0.01241]
  den: [0.9829, -1.775, 0.8041]
ilc:
  Q: {lowpass: {cutoff_hz: 0.6, order: 2}}
  L: {inverse_of: model}
  compensator: {design: 2}
  trials: 5
"""


def test_defaults_are_safe_for_a_real_vehicle():
    m = parse_mission_text(BASE)
    assert m.vehicle.start == "airborne"
    assert m.vehicle.takeoff_altitude_m is None and m.vehicle.land_at_end is False
    assert m.sitl.autopilot == "ideal" and m.sitl.yaw_rate_limit_deg_s is None


def test_takeoff_with_altitude_round_trips():
    m = parse_mission_text(
        BASE,
        overrides=[
            "vehicle.start=takeoff",
            "vehicle.takeoff_altitude_m=3",
            "vehicle.land_at_end=true",
            "sitl.autopilot=ardupilot",
            "sitl.yaw_rate_limit_deg_s=0",
        ],
    )
    assert (m.vehicle.start, m.vehicle.takeoff_altitude_m, m.vehicle.land_at_end) == (
        "takeoff",
        3.0,
        True,
    )
    assert (m.sitl.autopilot, m.sitl.yaw_rate_limit_deg_s) == ("ardupilot", 0.0)
    assert parse_mission_text(mission_to_yaml(m)) == m


@pytest.mark.parametrize(
    "override,field,expected",
    [
        ("vehicle.start=takeoff", "vehicle.takeoff_altitude_m", "when vehicle.start is takeoff"),
        ("vehicle.start=hover", "vehicle.start", "airborne"),
        ("vehicle.takeoff_altitude_m=-1", "vehicle.takeoff_altitude_m", "> 0"),
        ("sitl.autopilot=inav", "sitl.autopilot", "px4"),
        ("sitl.yaw_rate_limit_deg_s=-5", "sitl.yaw_rate_limit_deg_s", ">= 0"),
    ],
)
def test_bad_values_are_one_line_each(override, field, expected):
    with pytest.raises(MissionError) as info:
        parse_mission_text(BASE, source="m.yaml", overrides=[override])
    lines = info.value.problems
    assert len(lines) == 1, lines
    assert field in lines[0] and expected in lines[0], lines[0]
