"""The upload encoding: what ArduPilot keeps of it, and the onboard-script command."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from gcs_ilc.cli import main
from gcs_ilc.onboard.commands import script_text
from gcs_ilc.onboard.protocol import (
    HEADER_ID,
    decode_trial,
    encode_trial,
    mission_item_fields,
    wrap180,
)
from sitl_mock.ap_scripting import store_item


def stored(items):
    """The items as AP_Mission gives them back (mission_cmd_to_mavlink_int)."""
    return [store_item(**it).__dict__ for it in items]


def test_round_trip_through_ardupilot_storage_within_float32_resolution():
    rng = np.random.default_rng(3)
    headings = list(rng.uniform(-720.0, 720.0, 251))
    items = encode_trial(headings, 0.1, 4242)
    assert len(items) == 1 + 84 and items[0]["param1"] == HEADER_ID
    back = decode_trial(stored(items))
    assert back.trial_id == 4242 and back.sample_time_ms == 100 and len(back.headings_deg) == 251
    err = np.abs([wrap180(a - b) for a, b in zip(back.headings_deg, headings, strict=True)])
    # float32 keeps 24 bits: half an ulp at |h| < 256 deg is 2**-17 deg = 7.6e-6 deg
    assert err.max() <= 2.0**-17
    assert err.max() > 0.0  # the storage really is float32: the check can fail


@pytest.mark.parametrize(
    "headings, ts, trial_id",
    [
        ([], 0.1, 1),
        ([float("nan")], 0.1, 1),
        ([0.0], 0.1005, 1),
        ([0.0], 0.1, 0),
        ([0.0], 0.1, 1 << 24),
    ],
)
def test_encode_refuses_what_the_players_could_not_fly_exactly(headings, ts, trial_id):
    with pytest.raises(ValueError):
        encode_trial(headings, ts, trial_id)


def test_decode_refuses_a_mission_that_is_not_a_trial():
    items = stored(encode_trial([1.0, 2.0, 3.0, 4.0], 0.1, 5))
    with pytest.raises(ValueError):
        decode_trial(items[:-1])
    items[1]["param1"] = 7.0
    with pytest.raises(ValueError):
        decode_trial(items)


def test_onboard_script_writes_the_packaged_player(tmp_path, capsys):
    assert main(["onboard-script", "-o", str(tmp_path / "APM" / "scripts")]) == 0
    written = (tmp_path / "APM" / "scripts" / "ilc_player.lua").read_text()
    assert written == script_text() and "set_target_pos_NED" in written
    (tmp_path / "file").write_text("x")
    assert main(["onboard-script", "-o", str(tmp_path / "file")]) == 2
    assert capsys.readouterr().err.strip().endswith("expected a folder, got a file")


def test_onboard_refuses_a_link_it_cannot_open_in_one_line():
    # a process: pymavlink leaves the socket of a half-built connection to the GC
    out = subprocess.run(
        [sys.executable, "-m", "gcs_ilc.cli", "onboard", "--autopilot",
         "udpin:127.0.0.1:notaport", "--gcs", "udpin:127.0.0.1:0"],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    err = out.stderr.strip().splitlines()
    assert out.returncode == 2 and len(err) == 1, out.stderr
    assert err[0].startswith("gcs-ilc onboard: --autopilot: expected a link pymavlink can open")


def test_mission_item_fields_are_the_send_arguments_from_command_to_z():
    head = encode_trial([1.0, 2.0], 0.1, 9)[0]
    assert mission_item_fields(head) == (217, 0, 1, 65000.0, 2.0, 100.0, 9.0, 0, 0, 0.0)
