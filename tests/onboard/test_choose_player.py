"""Which onboard player flies an upload: from the autopilot and vehicle.player (pure)."""

import pytest

from gcs_ilc.link.players import choose_player


@pytest.mark.parametrize(
    "autopilot, asked, player",
    [
        ("ardupilot", "auto", "lua"),
        ("ardupilot", "lua", "lua"),
        ("px4", "auto", "companion"),
        ("px4", "companion", "companion"),
        ("ideal", "auto", "builtin"),
    ],
)
def test_the_player_that_fits(autopilot, asked, player):
    assert choose_player(autopilot, asked) == (player, None)


@pytest.mark.parametrize(
    "autopilot, asked, words",
    [
        ("ardupilot", "companion", "PX4 only"),
        ("px4", "lua", "ArduPilot only"),
        ("ideal", "lua", "built-in player"),
        ("px4", "none", "vehicle.transport: stream"),
        ("ardupilot", "none", "vehicle.transport: stream"),
    ],
)
def test_a_player_that_cannot_fly_it_is_refused(autopilot, asked, words):
    player, problem = choose_player(autopilot, asked)
    assert player is None and words in problem


def test_vehicle_player_key_defaults_to_auto_and_refuses_others():
    from pathlib import Path

    from gcs_ilc.errors import MissionError
    from gcs_ilc.mission import load_mission

    short = Path(__file__).resolve().parents[1] / "data" / "short.yaml"
    assert load_mission(short).vehicle.player == "auto"
    assert load_mission(short, ["vehicle.player=lua"]).vehicle.player == "lua"
    with pytest.raises(MissionError) as exc:
        load_mission(short, ["vehicle.player=mavproxy"])
    assert "vehicle.player: expected" in str(exc.value) and "mavproxy" in str(exc.value)
