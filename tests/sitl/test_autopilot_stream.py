"""`gcs-ilc fly` against sitl-mock's px4 and ardupilot personalities (stream, lockstep).

Each campaign starts landed (``vehicle.start: takeoff``), so the link must arm, take off as the
firmware wants, hold the hover point with every setpoint and read the response from ATTITUDE
stamped on the vehicle's clock. Five trials of the default mission, in lockstep, keep them fast:
the plateau rule updates the law after trial 3, so trial 4 flies the Δ term. The campaigns that
learn fly the default mission with a 6 s reference and take the plateau after one flat trial
instead of two (``ilc.plateau_trials=1``): the law is updated after trial 2 (+0.01 % against
trial 1's -88.99 %, the tolerance 2 %) and trial 3, the last of four, flies the Δ term; a fifth
trial would repeat trial 3's floor."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from gcs_ilc.cli import main
from gcs_ilc.runs import RunFolder
from tests.sitl.mockproc import start_mock

pytestmark = pytest.mark.sitl

ROOT = Path(__file__).resolve().parents[2]
DEFAULT = ROOT / "missions" / "default.yaml"
TRIALS = 5
# the stream campaigns: four trials, the plateau after one flat trial (module docstring)
LEARN_TRIALS = 4
ONE_FLAT = "ilc.plateau_trials=1"


def _short_mission(tmp_path: Path) -> Path:
    """The default mission with no yaw-rate limit on the mock (the paper's P(z) alone, which is
    what simulate models). Its 200 rest samples leave P(z) within 1e-9 deg of rest, so each
    trial starts from the zero state simulate assumes, however many rest steps it took."""
    text = DEFAULT.read_text()
    text = text.replace("  seed: 1\n", "  seed: 1\n  yaw_rate_limit_deg_s: 0\n")
    assert "yaw_rate_limit_deg_s: 0" in text
    path = tmp_path / "short.yaml"
    path.write_text(text)
    return path


def _six_second_mission(tmp_path: Path) -> Path:
    """:func:`_short_mission` with tests/data/short.yaml's 6 s reference (61 samples, not 251):
    the same law, Q, L, design 2 and 200 rest samples, so the same decisions come a quarter of
    the trial steps sooner (`gcs-ilc simulate` of it, --set vehicle.transport=stream --set
    ilc.plateau_trials=1 --trials 4: norms 64.93, 7.147, 7.148 plateau and law updated, then
    0.00537 under the Δ term)."""
    path = _short_mission(tmp_path)
    text = path.read_text()
    waypoints = "waypoints: [[0, 0], [5, 30], [10, 30], [15, -20], [25, 0]]"
    assert waypoints in text
    path.write_text(text.replace(waypoints, "waypoints: [[0, 0], [2, 20], [4, 20], [6, 0]]"))
    return path


def _fly(mission, url, out, *sets, backend="pymavlink", trials=TRIALS) -> int:
    args = ["fly", str(mission), "--connect", url, "--out", str(out), "--quiet"]
    args += ["--backend", backend, "--trials", str(trials)]
    for s in (
        "vehicle.transport=stream",
        "vehicle.lockstep=true",
        *sets,
    ):
        args += ["--set", s]
    return main(args)


def _positions(run_path: Path) -> list[tuple[float, float, float]]:
    """Every LOCAL_POSITION_NED the vehicle sent during the trials (from the .tlog files)."""
    from gcs_ilc.link.mav import mavutil  # MAVLink 2, as the link set it up

    out = []
    for tlog in sorted((run_path / "trials").glob("*.tlog")):
        f = mavutil.mavlink_connection(str(tlog))
        while (m := f.recv_match(type="LOCAL_POSITION_NED")) is not None:
            out.append((m.x, m.y, m.z))
        f.close()
    return out


def _predicted(mission_path: Path, trial) -> np.ndarray:
    """What simulate says the vehicle does with this trial's commands: P(z) about r[0], the
    commands and the heading through the stream's float32 radians."""
    from gcs_ilc.laws import build_design
    from gcs_ilc.link.simulated import SimulatedVehicle
    from gcs_ilc.mission import load_mission

    mission = load_mission(mission_path, ["vehicle.transport=stream"])
    vehicle = SimulatedVehicle.for_mission(mission, build_design(mission).plant, trial.trial)
    vehicle.rest_at(float(trial.reference_deg[0]), 0.0, 1, 1.0)
    rec = vehicle.fly_trial(trial.command_deg, mission.sample_time_s)
    return rec.heading_deg


def _assert_simulate_decides_alike(mission, autopilot, flown, tmp_path, *sets) -> None:
    """`simulate` of the same mission, campaign-wide: the same law updates, convergence and
    terms trial by trial, and the same error norms (float32 wire, stamp resolution)."""
    sim = tmp_path / "sim"
    args = ["simulate", str(mission), "--out", str(sim), "--quiet", "--trials", str(len(flown))]
    for s in ("vehicle.transport=stream", f"sitl.autopilot={autopilot}", *sets):
        args += ["--set", s]
    assert main(args) == 0
    predicted = RunFolder.open(sim).trials()

    def decisions(trials):
        return [(t.law_updated, t.converged, t.law_terms) for t in trials]

    assert decisions(flown) == decisions(predicted)
    np.testing.assert_allclose(
        [t.error_norm for t in flown], [t.error_norm for t in predicted], rtol=1e-3, atol=1e-4
    )


def test_a_binding_yaw_rate_limit_is_what_simulate_models(tmp_path):
    """ArduCopter with its yaw slew limit at 8 deg/s, below the 10 deg/s the default mission's
    response reaches: the limit binds in every trial (the learning suffers), and simulate,
    which applies the same limit, still makes the campaign's decisions."""
    mission = _short_mission(tmp_path)
    limit = "sitl.yaw_rate_limit_deg_s=8"
    with start_mock(
        "--lockstep", "--autopilot", "ardupilot", "--mission", str(mission),
        "--yaw-rate-limit-deg-s", "8", trace=False,
    ) as mock:  # fmt: skip
        args = ["fly", str(mission), "--connect", mock.url_for_pymavlink, "--quiet"]
        args += ["--out", str(tmp_path / "fly"), "--trials", "3"]
        for s in ("vehicle.transport=stream", "vehicle.lockstep=true", "vehicle.start=takeoff"):
            args += ["--set", s]
        assert main(args) == 0, mock.stderr_text()
    flown = RunFolder.open(tmp_path / "fly").trials()
    assert len(flown) == 3 and all(t.valid for t in flown)
    _assert_simulate_decides_alike(mission, "ardupilot", flown, tmp_path, limit)
    unlimited = _predicted(mission, flown[1])  # the mission's own limit is 0
    assert np.max(np.abs(unlimited - flown[1].response_deg)) > 0.1  # the limit did bind


@pytest.mark.parametrize(
    "autopilot,backend",
    [("px4", "pymavlink"), ("ardupilot", "pymavlink"), ("px4", "mavsdk")],
)
def test_campaign_from_the_ground_with_the_stream_transport(autopilot, backend, tmp_path):
    """Takeoff, every trial valid, learning converges, each trial's response equals what
    simulate predicts for its commands within the alignment error the trial measured, and the
    vehicle stays within 0.5 m of the hover point throughout (LOCAL_POSITION_NED)."""
    mission = _six_second_mission(tmp_path)
    with start_mock(
        "--lockstep", "--autopilot", autopilot, "--mission", str(mission), trace=False
    ) as mock:
        url = mock.url_for_mavsdk if backend == "mavsdk" else mock.url_for_pymavlink
        out = tmp_path / "fly"
        rc = _fly(
            mission,
            url,
            out,
            "vehicle.start=takeoff",
            "vehicle.takeoff_altitude_m=3",
            ONE_FLAT,
            backend=backend,
            trials=LEARN_TRIALS,
        )
        stats = mock.stop()
    assert rc == 0, mock.stderr_text()
    assert stats["takeoffs"] == 1 and stats.get("setpoints_invalid", 0) == 0
    every = RunFolder.open(out).trials()
    flown = [t for t in every if t.valid]
    assert len(flown) == LEARN_TRIALS
    # no trial flown twice, MAVSDK included: in lockstep its stream goes out once per setpoint
    # (MavlinkDirect), never re-sent by MAVSDK's 50 ms timer into an extra step
    assert len(every) == LEARN_TRIALS, [t.reason for t in every]
    assert any(t.law_updated for t in flown)
    assert flown[-1].error_norm < 0.01 * flown[0].error_norm  # learning converges
    for t in flown:
        link = t.extra["link"]
        assert link["autopilot"] == autopilot
        bound = link["alignment_error_deg_max"]
        assert 0 < bound < 0.2
        wrapped = (t.response_deg - _predicted(mission, t) + 180.0) % 360.0 - 180.0
        assert np.max(np.abs(wrapped)) <= bound + 2e-5  # + the float32 wire
    assert flown[-1].law_terms and not flown[-2].law_terms  # the last trial flew the Δ term
    _assert_simulate_decides_alike(mission, autopilot, flown, tmp_path, ONE_FLAT)  # campaign-wide
    hover = flown[0].extra["link"]
    h = (hover["hover_north_m"], hover["hover_east_m"], hover["hover_down_m"])
    assert -3.2 < h[2] < -2.8  # airborne, about 3 m up
    positions = _positions(out)
    assert len(positions) > 10 * LEARN_TRIALS
    assert max(math.dist(p, h) for p in positions) < 0.5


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
    for cmd in (400, 22, 176):  # arm, takeoff, set mode: never sent
        assert not [k for k in stats if k.startswith(f"command_{cmd}_")], cmd  # (refusals)
    for counter in ("arms", "takeoffs", "mode_changes", "setpoints"):
        assert stats.get(counter, 0) == 0, counter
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


@pytest.mark.parametrize("autopilot,mode", [("px4", "POSCTL"), ("ardupilot", "LOITER")])
def test_a_pilot_taking_over_stops_the_campaign_and_names_it(autopilot, mode, tmp_path, capsys):
    """The mock's pilot switches modes at 60 s of vehicle time (during trial 1 or its rest):
    read with the firmware's failsafe rules that is a pilot, not a lost link; exit 1, every
    trial flown kept, control never taken back."""
    mission = _short_mission(tmp_path)
    with start_mock(
        "--lockstep", "--autopilot", autopilot, "--mission", str(mission), "--takeover-at-s", "60"
    ) as mock:
        rc = _fly(
            mission,
            mock.url_for_pymavlink,
            tmp_path / "fly",
            "vehicle.start=takeoff",
            "vehicle.takeoff_altitude_m=3",
        )
        stats = mock.stop()
    err = capsys.readouterr().err
    assert rc == 1
    assert stats["takeovers"] == 1
    assert f"pilot took over: vehicle switched to {mode}" in err, err
    trials = RunFolder.open(tmp_path / "fly").trials()
    assert 1 <= len(trials) < TRIALS
