"""`gcs-ilc fly` with `vehicle.transport: upload` against real-autopilot personalities and their
onboard players, each a separate process on loopback: ArduPilot + the Lua player
(`sitl-mock --autopilot ardupilot --lua-script`, lockstep) and PX4 + the companion player
(`sitl-mock --autopilot px4`, `gcs-ilc onboard`, real time, with faults on the ground link)."""

from __future__ import annotations

from importlib.resources import files
from pathlib import Path

import numpy as np
import pytest

from gcs_ilc.cli import main
from gcs_ilc.runs import RunFolder
from tests.sitl.mockproc import start_mock

from .companion_proc import CompanionProcess

pytestmark = pytest.mark.sitl

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = str(files("gcs_ilc.onboard") / "ilc_player.lua")


def _mission(tmp_path: Path, trials: int, extra: str = "") -> Path:
    """tests/data/short.yaml with no yaw-rate limit on the mock (P(z) alone, as simulate)."""
    text = (ROOT / "tests" / "data" / "short.yaml").read_text()
    text = text.replace("  trials: 8\n", f"  trials: {trials}\n")
    text = text.replace("  seed: 1\n", "  seed: 1\n  yaw_rate_limit_deg_s: 0\n")
    text = text.replace(
        "vehicle: {connection: sitl, backend: pymavlink, transport: upload}",
        "vehicle: {connection: sitl, backend: pymavlink, transport: upload, start: takeoff, "
        f"takeoff_altitude_m: 3{extra}}}",
    )
    assert "yaw_rate_limit_deg_s: 0" in text and "start: takeoff" in text
    path = tmp_path / "short.yaml"
    path.write_text(text)
    return path


def _fly(mission: Path, url: str, out: Path, *sets: str) -> int:
    args = ["fly", str(mission), "--connect", url, "--out", str(out), "--quiet"]
    for s in sets:
        args += ["--set", s]
    return main(args)


def _predicted(mission_path: Path, trial) -> np.ndarray:
    """simulate's response to this trial's commands (P(z) about r[0], float32 wire)."""
    from gcs_ilc.laws import build_design
    from gcs_ilc.link.simulated import SimulatedVehicle
    from gcs_ilc.mission import load_mission

    mission = load_mission(mission_path, ["vehicle.transport=stream"])
    vehicle = SimulatedVehicle.for_mission(mission, build_design(mission).plant, trial.trial)
    vehicle.rest_at(float(trial.reference_deg[0]), 0.0, 1, 1.0)
    return vehicle.fly_trial(trial.command_deg, mission.sample_time_s).heading_deg


def test_ardupilot_lua_player_campaign_equals_simulate(tmp_path):
    """Takeoff, every trial played by the Lua script on the vehicle clock and valid, learning
    converges, each response equals simulate's within the alignment error the trial measured."""
    pytest.importorskip("lupa")
    mission = _mission(tmp_path, 5)
    with start_mock(
        "--lockstep", "--autopilot", "ardupilot", "--mission", str(mission),
        "--lua-script", SCRIPT, trace=False,
    ) as mock:  # fmt: skip
        rc = _fly(mission, mock.url_for_pymavlink, tmp_path / "fly", "vehicle.lockstep=true")
        stats = mock.stop()
    assert rc == 0, mock.stderr_text()
    assert stats.get("rx_msg_SET_POSITION_TARGET_LOCAL_NED", 0) > 0  # the rests only
    trials = RunFolder.open(tmp_path / "fly").trials()
    assert len(trials) == 5 and all(t.valid for t in trials), [t.reason for t in trials]
    assert trials[-1].error_norm < 0.1 * trials[0].error_norm
    for t in trials:
        link = t.extra["link"]
        assert link["player"] == "lua" and link["autopilot"] == "ardupilot"
        assert link["player_command_late_ms_max"] <= 2.5  # one 400 Hz loop at most
        bound = link["alignment_error_deg_max"]
        assert 0 < bound < 0.2
        d = (t.response_deg - _predicted(mission, t) + 180.0) % 360.0 - 180.0
        assert np.max(np.abs(d)) <= bound + 2e-5  # + the float32 wire


@pytest.mark.parametrize("autopilot", ["ardupilot", "px4"])
def test_no_player_refuses_before_flying_in_one_line(autopilot, tmp_path, capsys):
    mission = _mission(tmp_path, 2)
    with start_mock("--lockstep", "--autopilot", autopilot, "--mission", str(mission)) as mock:
        rc = _fly(mission, mock.url_for_pymavlink, tmp_path / "fly", "vehicle.lockstep=true")
        stats = mock.stop()
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 1
    assert len(err) == 1 and "nothing was flown" in err[0] and "player" in err[0], err
    assert stats.get("rx_msg_MISSION_COUNT", 0) == 0
    assert stats.get("rx_msg_SET_POSITION_TARGET_LOCAL_NED", 0) == 0
    assert stats.get("arms", 0) == 0 and stats.get("takeoffs", 0) == 0


def test_px4_companion_player_rides_through_a_lossy_ground_link_and_an_outage(tmp_path):
    """Real time, three processes: the ground link (companion <-> gcs-ilc) loses 20 % of the
    frames each way and is cut for 3 s in the middle of trial 0; every record comes back whole
    (the companion flew on and sent its record again), and learning converges."""
    mission = _mission(tmp_path, 2, ", rest_samples: 30, lockstep: false")
    with start_mock(
        "--autopilot", "px4", "--mission", str(mission), "--rt-priority", "20", trace=False
    ) as mock:  # fmt: skip
        comp = CompanionProcess(mock.port, "--gcs-loss", "0.2", "--gcs-outage", "2,3")
        try:
            rc = _fly(mission, f"udpout:127.0.0.1:{comp.port}", tmp_path / "fly")
        finally:
            comp.cleanup()
        mock.stop()
    assert rc == 0, mock.stderr_text()
    every = RunFolder.open(tmp_path / "fly").trials()
    # a record is never lost; a trial is flown again only when the player itself stopped it
    # (on this loaded machine its real-time loop can miss a deadline: reason 8)
    assert all("player stopped" in t.reason for t in every if not t.valid), [
        t.reason for t in every
    ]
    trials = [t for t in every if t.valid]
    assert len(trials) == 2
    assert any(t.extra["link"]["player_resends"] >= 1 for t in every)  # records re-sent
    assert trials[-1].error_norm < 0.15 * trials[0].error_norm
    for t in trials:
        assert t.extra["link"]["player"] == "companion"
        assert t.extra["link"]["samples_not_reported"] == 0
