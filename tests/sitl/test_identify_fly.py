"""``model: identify`` over MAVLink: the embedded sitl-mock (lockstep) flies the reference,
gcs-ilc fits P̂ to what the vehicle reported and learns on the fit."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from gcs_ilc.cli import main
from gcs_ilc.runs import IDENTIFIED_MODEL, RunFolder

pytestmark = pytest.mark.sitl

ROOT = Path(__file__).resolve().parents[2]
SCENARIO2 = ROOT / "missions" / "paper_scenario2.yaml"


def test_fly_identifies_the_mock_and_learns_on_the_fit(tmp_path):
    text = re.sub(
        r"model:.*?\n  num.*?\n  den.*?\n",
        "model: identify\n",
        SCENARIO2.read_text(),
        flags=re.S,
    ).replace("compensator: {design: 1}", "compensator: {design: 2}")
    mission = tmp_path / "identify.yaml"
    mission.write_text(text)
    out = tmp_path / "run"
    # three trials: trial 0 is the identification data, 1 and 2 are learned on the fit
    assert main(["fly", str(mission), "--out", str(out), "--trials", "3", "--quiet"]) == 0
    doc = json.loads((out / IDENTIFIED_MODEL).read_text())
    assert doc["orders"] == [2, 1, 1] and doc["n_samples"] == 251
    np.testing.assert_allclose(doc["den"], np.array([0.9829, -1.775, 0.8041]) / 0.9829, rtol=3e-3)
    assert doc["num"][1] == pytest.approx(0.01241 / 0.9829, rel=1e-2)
    trials = RunFolder.open(out).trials()
    assert len(trials) == 3 and all(t.valid for t in trials)
    assert (out / "trials" / "0000.tlog").stat().st_size > 0
    assert trials[-1].error_norm < 0.1 * trials[0].error_norm


def test_identify_says_where_the_px4_yaw_rate_limit_stops_the_linear_model(tmp_path, capsys):
    """Trial 0 of scenario 2 flown against the px4 personality with MC_YAWRATE_MAX = 4 deg/s
    (the reference ramps at 6 and 10 deg/s): `gcs-ilc identify` rejects the residuals, widens
    the band, and names the rate where the linear model stops, within 10 % of the limit."""
    out = tmp_path / "px4"
    sets = [
        "sitl.autopilot=px4",
        "sitl.yaw_rate_limit_deg_s=4",
        "vehicle.transport=stream",
        "vehicle.start=takeoff",
        "vehicle.takeoff_altitude_m=3",
    ]
    argv = ["fly", str(SCENARIO2), "--out", str(out), "--trials", "1", "--quiet"]
    for s in sets:
        argv += ["--set", s]
    assert main(argv) == 0
    capsys.readouterr()
    assert main(["identify", str(out), "--trials", "0"]) == 0
    text = capsys.readouterr().out
    assert "residuals: NOT white" in text
    assert "linear model: DOES NOT HOLD" in text
    assert "widened x" in text
    rate = float(re.search(r"stops holding near ([0-9.]+) deg/s", text).group(1))
    assert rate == pytest.approx(4.0, rel=0.1)
