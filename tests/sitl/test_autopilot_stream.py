"""`gcs-ilc fly` against sitl-mock's px4 and ardupilot personalities (stream, lockstep).

Each campaign starts landed (``vehicle.start: takeoff``), so the link must arm, take off as the
firmware wants, hold the hover point with every setpoint and read the response from ATTITUDE
stamped on the vehicle's clock. A short mission keeps these fast."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from pymavlink import mavutil

from gcs_ilc.cli import main
from gcs_ilc.runs import RunFolder
from tests.sitl.mockproc import start_mock

pytestmark = pytest.mark.sitl

ROOT = Path(__file__).resolve().parents[2]
DEFAULT = ROOT / "missions" / "default.yaml"
TRIALS = 5


def _short_mission(tmp_path: Path) -> Path:
    """The default mission with a 4 s reference, a short rest and no yaw-rate limit (the
    paper's P(z) alone, which simulate models)."""
    text = DEFAULT.read_text()
    text = text.replace(
        "waypoints: [[0, 0], [5, 30], [10, 30], [15, -20], [25, 0]]",
        "waypoints: [[0, 10], [1, 25], [2, 25], [3, 0], [4, 10]]",
    )
    text = text.replace("rest_samples: 200", "rest_samples: 60")
    assert "[1, 25]" in text and "rest_samples: 60" in text
    path = tmp_path / "short.yaml"
    path.write_text(text)
    return path


def _fly(mission, url, out, *sets, backend="pymavlink") -> int:
    args = ["fly", str(mission), "--connect", url, "--out", str(out), "--quiet"]
    args += ["--backend", backend, "--trials", str(TRIALS)]
    for s in (
        "vehicle.transport=stream",
        "vehicle.lockstep=true",
        "ilc.convergence=paper",
        *sets,
    ):
        args += ["--set", s]
    return main(args)


def _positions(run_path: Path) -> list[tuple[float, float, float]]:
    """Every LOCAL_POSITION_NED the vehicle sent during the trials (from the .tlog files)."""
    out = []
    for tlog in sorted((run_path / "trials").glob("*.tlog")):
        f = mavutil.mavlink_connection(str(tlog))
        while (m := f.recv_match(type="LOCAL_POSITION_NED")) is not None:
            out.append((m.x, m.y, m.z))
        f.close()
    return out


@pytest.mark.parametrize(
    "autopilot,backend",
    [("px4", "pymavlink"), ("ardupilot", "pymavlink"), ("px4", "mavsdk")],
)
def test_campaign_from_the_ground_with_the_stream_transport(autopilot, backend, tmp_path):
    mission = _short_mission(tmp_path)
    sim = tmp_path / "sim"
    assert (
        main(
            [
                "simulate",
                str(mission),
                "--out",
                str(sim),
                "--quiet",
                "--trials",
                str(TRIALS),
                "--set",
                "vehicle.transport=stream",
                "--set",
                "ilc.convergence=paper",
            ]
        )
        == 0
    )
    with start_mock(
        "--lockstep",
        "--autopilot",
        autopilot,
        "--mission",
        str(mission),
        "--yaw-rate-limit-deg-s",
        "0",
        trace=False,
    ) as mock:
        url = mock.url_for_mavsdk if backend == "mavsdk" else mock.url_for_pymavlink
        out = tmp_path / "fly"
        rc = _fly(
            mission,
            url,
            out,
            "vehicle.start=takeoff",
            "vehicle.takeoff_altitude_m=3",
            backend=backend,
        )
        stats = mock.stop()
    assert rc == 0, mock.stderr_text()
    flown = RunFolder.open(out).trials()
    simulated = RunFolder.open(sim).trials()
    assert len(flown) == TRIALS and all(t.valid for t in flown), [t.reason for t in flown]
    # learning converges: the last error is a small fraction of the first
    assert flown[-1].error_norm < 0.1 * flown[0].error_norm
    # fly equals simulate within the alignment error each trial measured (+ float32 wire)
    for f, s in zip(flown, simulated, strict=True):
        link = f.extra["link"]
        assert link["autopilot"] == autopilot
        bound = link["alignment_error_deg_max"] + 5e-5
        assert np.max(np.abs(f.response_deg - s.response_deg)) <= bound
        assert link["alignment_error_deg_max"] < 0.05
    # the vehicle held the hover point within 0.5 m all along (LOCAL_POSITION_NED)
    hover = flown[0].extra["link"]
    h = (hover["hover_north_m"], hover["hover_east_m"], hover["hover_down_m"])
    assert h[2] < -2.5  # it is airborne, about 3 m up
    positions = _positions(out)
    assert len(positions) > 10 * TRIALS
    worst = max(math.dist(p, h) for p in positions)
    assert worst < 0.5
    assert stats is not None


def test_airborne_start_against_a_landed_vehicle_refuses_and_sends_no_motor_command(
    tmp_path, capsys
):
    mission = _short_mission(tmp_path)
    with start_mock("--lockstep", "--autopilot", "px4", "--mission", str(mission)) as mock:
        rc = _fly(mission, mock.url_for_pymavlink, tmp_path / "fly", "vehicle.start=airborne")
        stats = mock.stop()
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 1
    assert len(err) == 1 and "airborne" in err[0] and "nothing was commanded" in err[0], err
    assert stats.get("rx_msg_SET_POSITION_TARGET_LOCAL_NED", 0) == 0
    for key in ("rx_cmd_400", "rx_cmd_22", "rx_cmd_176"):  # arm, takeoff, set mode
        assert stats.get(key, 0) == 0, key
    assert RunFolder.open(tmp_path / "fly").committed_trials() == 0


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_upload_transport_against_a_real_autopilot_refuses_before_flying(
    autopilot, tmp_path, capsys
):
    mission = _short_mission(tmp_path)
    with start_mock("--lockstep", "--autopilot", autopilot, "--mission", str(mission)) as mock:
        rc = main(
            [
                "fly",
                str(mission),
                "--connect",
                mock.url_for_pymavlink,
                "--out",
                str(tmp_path / "fly"),
                "--quiet",
                "--set",
                "vehicle.transport=upload",
                "--set",
                "vehicle.start=takeoff",
                "--set",
                "vehicle.takeoff_altitude_m=3",
            ]
        )
        stats = mock.stop()
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 1
    assert len(err) == 1 and "transport: stream" in err[0], err
    assert stats.get("rx_msg_MISSION_COUNT", 0) == 0
    assert stats.get("rx_msg_SET_POSITION_TARGET_LOCAL_NED", 0) == 0
