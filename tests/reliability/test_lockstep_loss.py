"""Lockstep stream trials on the px4 and ardupilot personalities through 20 % loss each way:
the trial learned from equals the loss-free flight's, sample for sample. A lost report at a
sample instant is asked for again (never interpolated), a lost probe answer is asked for again
(never read as a lost setpoint) and the step count is read without a retried TIMESYNC."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from gcs_ilc.cli import main
from gcs_ilc.runs import RunFolder
from tests.sitl.mockproc import start_mock

pytestmark = pytest.mark.sitl

SHORT = Path(__file__).resolve().parents[2] / "tests" / "data" / "short.yaml"
START = ["--set", "vehicle.start=takeoff", "--set", "vehicle.takeoff_altitude_m=3"]


def _fly(out: Path, autopilot: str, *mock_args: str) -> list:
    with start_mock(
        "--lockstep", "--mission", str(SHORT), "--autopilot", autopilot, *mock_args
    ) as mock:
        rc = main(
            ["fly", str(SHORT), "--connect", mock.url_for_pymavlink, "--out", str(out)]
            + ["--quiet", "--trials", "1", "--set", "vehicle.lockstep=true"]
            + ["--set", "vehicle.transport=stream", "--set", "vehicle.trial_retries=6", *START]
        )
    trials = RunFolder.open(out).trials()
    assert rc == 0, [(t.trial, t.reason) for t in trials]
    return trials


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_lossy_lockstep_stream_learns_what_the_loss_free_one_does(tmp_path, autopilot):
    clean = [t for t in _fly(tmp_path / "clean", autopilot) if t.valid]
    flown = _fly(tmp_path / "lossy", autopilot, "--loss", "0.2", "--seed", "3")
    lossy = [t for t in flown if t.valid]
    assert len(clean) == len(lossy) == 1  # trial 0: the response to r, after a 200-step rest
    for a, b in zip(clean, lossy, strict=True):
        np.testing.assert_allclose(b.response_deg, a.response_deg, rtol=0, atol=1e-6)
        assert b.error_norm == pytest.approx(a.error_norm, rel=1e-7)
        assert b.extra["link"]["alignment"] == "reports at the sample instants"
    asked = sum(t.extra["link"].get("reports_requested_again", 0) for t in flown)
    assert asked > 0, "20 % loss lost no report at a sample instant"
    assert not any("steps for" in (t.reason or "") for t in flown)  # no doubled setpoint
