"""`gcs-ilc fly` end to end against a real sitl-mock process over UDP loopback."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from gcs_ilc.cli import main
from gcs_ilc.mission import load_mission
from gcs_ilc.runs import RunFolder, pending_mission_file
from tests.missions import IDEAL_DEFAULT
from tests.sitl.mockproc import start_mock

pytestmark = pytest.mark.sitl

ROOT = Path(__file__).resolve().parents[2]
DEFAULT = IDEAL_DEFAULT  # the default mission on the ideal vehicle, upload transport

# Per-sample equality to 1e-6 deg goes through float32 yaw on the wire (ulp 1.7e-6 deg at
# 21 deg): a 1e-9 deg residual of the previous trial can flip one rounding. A rest ends once
# the heading moved less than rest_tolerance_deg (0.05) over its last rest_samples samples;
# P's poles have radius sqrt(0.8041 / 0.9829) = 0.9045, so after 300 such samples what is left
# of the previous trial is below 0.05 * 17 * 0.9045**300 = 7e-14 deg (17 = 1 / sin of the
# poles' angle, 0.058 rad, allows for the oscillation's envelope), far below that.
TIGHT_REST = ["--set", "vehicle.rest_samples=300"]
# The equality tests decide convergence by eq. (6): once design 2 has taken the error to the
# float32 floor (~1e-4 deg), the plateau rule fires on that floor's jitter, which a one-ulp
# difference (MAVSDK's own float32 yaw conversion) can tip; eq. (6) at sigma = 1e-5 never fires
# there, so both sides decide alike.
PAPER_RULE = ["--set", "ilc.convergence=paper"]
# Four of the mission's 14 trials: under eq. (6) trial 2 converges and its law update gives
# trial 3 the Δ term at the float32 floor (`gcs-ilc simulate` of the mission with
# --set ilc.convergence=paper --trials 6: norms 115.68, 4.71, 4.71 converged, then 1.39e-4,
# 1.51e-4, 1.52e-4 under the term); the later trials repeat that floor and add only wall time.
FEW_TRIALS = 4
# The plateau rule after one flat trial instead of two: the law is updated after trial 2 (-0.00 %
# against trial 1's -95.92 %, the tolerance 2 %), so trial 3 is the first under the Δ term, as
# trial 4 is with the mission's two flat trials; the extra trial before it added only time.
ONE_FLAT = ["--set", "ilc.plateau_trials=1"]
SHORT_REST = ["--set", "vehicle.rest_samples=20"]


def _mock_pids(marker: str) -> list[int]:
    """sitl-mock processes whose command line mentions ``marker`` (a run's mission path)."""
    pids = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                cmd = (d / "cmdline").read_bytes().split(b"\0")
            except OSError:
                continue
            if any(b"sitl" in c for c in cmd) and marker.encode() in cmd:
                pids.append(int(d.name))
    return pids


def _wait_gone(marker: str, timeout_s: float = 60.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while _mock_pids(marker):
        if time.monotonic() > deadline:
            return False
        time.sleep(0.05)
    return True


def _fly_args(mock, out, *args) -> list[str]:
    """``fly`` of the default mission against a mock this test started (lockstep)."""
    return [
        "fly",
        str(DEFAULT),
        "--connect",
        mock.url_for_pymavlink,
        "--out",
        str(out),
        "--quiet",
        "--set",
        "vehicle.lockstep=true",
        *args,
    ]


def _fly_against(mock, out, *args) -> int:
    return main(_fly_args(mock, out, *args))


def _trials(path):
    return RunFolder.open(path).trials()


@pytest.fixture(scope="module")
def simulated(tmp_path_factory):
    """simulate of the default mission, per transport (it models that transport's wire)."""
    out = {}
    for transport in ("upload", "stream"):
        path = tmp_path_factory.mktemp("sim") / transport
        args = [
            "simulate",
            str(DEFAULT),
            "--out",
            str(path),
            "--quiet",
            "--set",
            f"vehicle.transport={transport}",
            "--trials",
            str(FEW_TRIALS),
            *PAPER_RULE,
        ]
        assert main(args) == 0
        out[transport] = _trials(path)
    return out


@pytest.mark.parametrize(
    "backend,transport",
    [("pymavlink", "upload"), ("pymavlink", "stream"), ("mavsdk", "upload"), ("mavsdk", "stream")],
)
def test_fly_equals_simulate_in_lockstep(backend, transport, simulated, tmp_path):
    """Noise-free lockstep: the same per-sample responses (1e-6 deg) and law updates, every
    trial valid (no step the trial never commanded, however loaded the machine).

    simulate models the pymavlink link's wire formats exactly; in lockstep the mavsdk backend
    sends the same setpoints (float32 radians, through MavlinkDirect) and mission items."""
    out = tmp_path / "fly"
    rc = main(
        [
            "fly",
            str(DEFAULT),
            "--out",
            str(out),
            "--quiet",
            "--backend",
            backend,
            "--set",
            f"vehicle.transport={transport}",
            "--trials",
            str(FEW_TRIALS),
            *TIGHT_REST,
            *PAPER_RULE,
        ]
    )
    assert rc == 0
    every = _trials(out)
    invalid = [t for t in every if not t.valid]
    assert not invalid, [t.reason for t in invalid]
    flown, sim = [t for t in every if t.valid], simulated[transport]
    assert len(flown) == FEW_TRIALS
    assert [t.law_updated for t in flown] == [t.law_updated for t in sim]
    assert [t.converged for t in flown] == [t.converged for t in sim]
    for f, s in zip(flown, sim, strict=True):
        np.testing.assert_allclose(f.response_deg, s.response_deg, rtol=0, atol=1e-6)
    assert any(t.law_updated for t in flown)
    assert (out / "trials" / "0000.tlog").stat().st_size > 0


def _shifted_mission(tmp_path, shift_deg: float) -> Path:
    text = DEFAULT.read_text().replace(
        "waypoints: [[0, 0], [5, 30], [10, 30], [15, -20], [25, 0]]",
        "waypoints: [[0, {0}], [5, {1}], [10, {1}], [15, {2}], [25, {0}]]".format(
            shift_deg, shift_deg + 30, shift_deg - 20
        ),
    )
    assert str(shift_deg) in text
    path = tmp_path / f"shift{shift_deg:g}.yaml"
    path.write_text(text)
    return path


def test_a_reference_through_180_behaves_like_the_same_shifted_by_90(tmp_path):
    """170 -> 200 -> 150 -> 170 deg crosses ±180; shifted by -90 it does not.

    The plateau rule decides convergence: the float32 wire resolves 170 deg and 80 deg
    differently, and L amplifies that into norm jitter of ~1e-5 relative, enough to tip eq. (6)
    (σ = 1e-5, and its "no increase" condition) one trial either way. After the law update both
    errors sit at that floor (~1e-4 deg), hence the absolute tolerance."""
    norms = {}
    for shift in (170.0, 80.0):
        out = tmp_path / f"run{shift:g}"
        assert (
            main(
                [
                    "fly",
                    str(_shifted_mission(tmp_path, shift)),
                    "--out",
                    str(out),
                    "--quiet",
                    "--trials",
                    "4",  # the law is updated after trial 2 (ONE_FLAT): trial 3 has the term
                    "--set",
                    "ilc.convergence=plateau",
                    *ONE_FLAT,
                    # the mission's own rest (200 samples), not TIGHT_REST: the property is
                    # the two campaigns alike, and each leaves its trials the same residual
                    # motion (shift-invariant dynamics); 400 added 20 s of vehicle time a trial
                ]
            )
            == 0
        )
        trials = _trials(out)
        norms[shift] = np.array([t.error_norm for t in trials])
        assert all(t.valid for t in trials)
        assert trials[0].response_deg.max() > 180.0 if shift == 170.0 else True
    np.testing.assert_allclose(norms[170.0], norms[80.0], rtol=1e-5, atol=1e-3)
    assert norms[170.0][-1] < 1e-3 * norms[170.0][0]


# kill -9 once trial 3 has started, so during trial 3 or 4 of 5: after the law update of trial
# 2, so the state resumed from carries the Δ term and the trials it was judged on, and the
# resumed trial flies under it. Two trials after the kill point give the kill two trials' time
# to land: with one, a campaign at load 22 ended before the kill did.
KILL_TRIALS = ["--trials", "5", *ONE_FLAT]
KILL_DURING = 3


def test_kill_9_from_trial_3_then_resume_gives_the_uninterrupted_state(tmp_path):
    full, part = tmp_path / "full", tmp_path / "part"

    def fly(out):
        with open(tmp_path / f"{out.name}.stderr", "w") as err:
            return subprocess.Popen(
                [sys.executable, "-m", "gcs_ilc.cli", "fly", str(DEFAULT), "--out", str(out),
                 "--quiet", *KILL_TRIALS, *TIGHT_REST],
                start_new_session=True, stdout=subprocess.DEVNULL, stderr=err,
            )  # fmt: skip

    # the run-folder reader's first call imports the mission validator: 23 s at load 16 in a
    # fresh worker, longer than the trials left after trial 3 starts; made once before the flights
    warm = tmp_path / "warm"
    RunFolder.create(warm, load_mission(DEFAULT), {"command": "simulate"})
    assert RunFolder.open(warm).committed_trials() == 0
    # the uninterrupted campaign flies meanwhile, on its own embedded mock: a lockstep campaign
    # is a ping-pong between two processes and leaves a core idle, so the two overlap
    uninterrupted = fly(full)
    try:
        _kill_9_from_trial_3_then_resume(fly(part), part)
        uninterrupted.wait(timeout=300)
        assert uninterrupted.returncode == 0, (tmp_path / "full.stderr").read_text()
    finally:
        if uninterrupted.poll() is None:
            os.killpg(uninterrupted.pid, signal.SIGKILL)
            uninterrupted.wait()
    a, _ = RunFolder.open(full).load_state()
    b, _ = RunFolder.open(part).load_state()
    assert b.iteration == a.iteration == 5
    assert a.law_terms  # the interrupted state had a Δ term to carry over
    assert a.law_terms == b.law_terms and a.converged == b.converged
    np.testing.assert_allclose(b.s, a.s, rtol=0, atol=1e-6)
    np.testing.assert_allclose(b.norms, a.norms, rtol=1e-7, atol=1e-7)


def _kill_9_from_trial_3_then_resume(proc, part):
    # the mock is started before the run folder exists (made once the vehicle answers), under
    # a mission path known from the run folder's; it is found first, so that the kill follows
    # the check for trial 3 at once: a scan of /proc between the two gave a loaded machine time
    # to end the campaign, which stops the mock
    marker = str(pending_mission_file(part))
    try:
        deadline = time.monotonic() + 600  # a hang guard, not a speed limit
        while not _mock_pids(marker):
            assert proc.poll() is None, "fly ended before its sitl-mock was seen"
            assert time.monotonic() < deadline, "the embedded sitl-mock is not found"
            time.sleep(0.05)
        while time.monotonic() < deadline:
            if (
                (part / "trials" / f"{KILL_DURING - 1:04d}.json").exists()
                and (part / "state.npz").exists()
                and RunFolder.open(part).committed_trials() >= KILL_DURING
            ):
                break
            assert proc.poll() is None, f"fly ended before trial {KILL_DURING}"
            time.sleep(0.005)
        else:
            pytest.fail(f"trial {KILL_DURING} never started")
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    run = RunFolder.open(part)
    # killed mid-campaign (before the last commit), so its mock was still running: it has to go
    assert KILL_DURING <= run.committed_trials() < 5
    assert _wait_gone(marker), "the embedded sitl-mock outlived kill -9"
    assert main(["resume", str(part), "--quiet"]) == 0


@pytest.mark.parametrize("transport", ["stream", "upload"])
def test_campaign_survives_loss_and_an_outage(transport, tmp_path):
    """--loss 0.1 each way plus a 2 s outage when the vehicle clock reaches 40 s (trial 0),
    through which the vehicle flies on by itself (--outage-clock vehicle: 2 s of its own time).

    stream: the setpoints stop, after 1 s of vehicle time the vehicle falls back to hold, the
    trial is kept on disk marked invalid and flown again with the same command. upload: the
    vehicle flies the uploaded trial on through the outage and the link asks for the reports it
    missed, so the trial is whole. Either way the campaign completes with every valid trial
    complete."""
    with start_mock(
        *("--lockstep", "--mission", str(DEFAULT), "--loss", "0.1", "--seed", "7"),
        *("--outage", "40,2", "--outage-clock", "vehicle"),
    ) as mock:
        out = tmp_path / "lossy"
        rc = _fly_against(
            mock,
            out,
            "--trials",
            "2",  # the outage hits trial 0; trial 1 is the one learned from it
            "--set",
            f"vehicle.transport={transport}",
            "--set",
            "vehicle.trial_retries=10",
        )
        stats = mock.stop()
    trials = _trials(out)
    assert rc == 0, [(t.trial, t.reason) for t in trials]
    assert stats["outages"] == 1 and stats["tx_dropped_outage"] > 0
    valid = [t for t in trials if t.valid]
    invalid = [t for t in trials if not t.valid]
    assert len(valid) == 2
    assert all(np.all(np.isfinite(t.response_deg)) for t in valid)
    if transport == "stream":
        assert invalid, "the outage should have spoiled the trial it hit"
    assert all(t.reason for t in invalid)
    for t in invalid:  # flown again with the same learning signal
        again = next(v for v in trials if v.trial > t.trial and v.iteration == t.iteration)
        np.testing.assert_array_equal(again.command_deg, t.command_deg)
    # what was learned from equals the loss-free campaign's first trials
    np.testing.assert_allclose([t.error_norm for t in valid], [115.678040, 4.714838], rtol=1e-6)


def test_pilot_takeover_stops_the_campaign_with_exit_1_and_keeps_every_trial(tmp_path, capsys):
    with start_mock("--lockstep", "--mission", str(DEFAULT), "--takeover-at-s", "75") as mock:
        out = tmp_path / "takeover"
        rc = _fly_against(mock, out)
    assert rc == 1
    assert "stopped" in capsys.readouterr().err
    trials = _trials(out)
    assert trials and not trials[-1].valid
    assert all(t.valid for t in trials[:-1])
    assert RunFolder.open(out).meta["status"].startswith("stopped")


def test_fly_with_mavlink2_signing_and_refusals(tmp_path, capsys):
    """The embedded mock gets the mission's key; a wrong key never connects; mavsdk, which has
    no signing, is refused as bad input before anything flies."""
    key = tmp_path / "key.hex"
    key.write_text("ab" * 32 + "\n")
    signed = ["--set", f"vehicle.signing_key_file={key}"]
    out = tmp_path / "signed"
    # one trial: every packet of it is signed; a second adds a learning signal, not signing
    assert main(["fly", str(DEFAULT), "--out", str(out), "--quiet", "--trials", "1", *signed]) == 0
    assert all(t.valid for t in _trials(out))
    assert "ab" * 32 not in (out / "run.json").read_text() + (out / "mission.yaml").read_text()

    with start_mock(
        "--lockstep", "--mission", str(DEFAULT), "--signing-key-file", str(key)
    ) as mock:
        wrong = tmp_path / "wrong.hex"
        wrong.write_text("cd" * 32)
        rc = _fly_against(
            mock,
            tmp_path / "wrong",
            "--set",
            f"vehicle.signing_key_file={wrong}",
            "--set",
            "vehicle.connect_timeout_s=2",
        )
        stats = mock.stop()
    assert rc == 1
    assert stats["forged_refused"] > 0  # the mock saw our packets and refused every one
    capsys.readouterr()
    rc = main(["fly", str(DEFAULT), "--backend", "mavsdk", "--out", str(tmp_path / "m"), *signed])
    assert rc == 2
    assert "MAVSDK has no MAVLink 2 signing" in capsys.readouterr().err
    assert not (tmp_path / "m").exists()


def _sigint_default() -> None:  # runs in the child between fork and exec
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def test_ctrl_c_sends_the_vehicle_to_hold_and_the_run_resumes(tmp_path):
    """SIGINT (Ctrl-C) during the campaign: exit 1, status interrupted, every committed trial
    on disk, the vehicle left in AUTO.LOITER; resume on the same vehicle completes it."""
    from pymavlink import mavutil

    with start_mock("--lockstep", "--mission", str(DEFAULT)) as mock:
        out = tmp_path / "ctrlc"
        # 3 trials: stopped during trial 1, resume flies 1 and 2; rests of 20 samples, not the
        # mission's 200: nothing here compares a trial with another
        args = _fly_args(mock, out, "--trials", "3", *SHORT_REST)
        proc = subprocess.Popen(
            [sys.executable, "-m", "gcs_ilc.cli", *args],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
            # as from a terminal: a suite started in the background (nohup, a CI runner without
            # job control) inherits SIGINT ignored, and a program rightly keeps it so
            preexec_fn=_sigint_default,
        )
        deadline = time.monotonic() + 600  # a hang guard, not a speed limit
        while not (out / "state.npz").exists() or RunFolder.open(out).committed_trials() < 1:
            assert proc.poll() is None and time.monotonic() < deadline
            time.sleep(0.01)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=120)
        assert proc.returncode == 1, err
        assert "Traceback" not in err
        conn = mavutil.mavlink_connection(mock.url_for_pymavlink, source_system=250)
        try:
            conn.mav.heartbeat_send(6, 8, 0, 0, 0)
            hb = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=30)
        finally:
            conn.close()
        assert hb is not None and hb.custom_mode == 0x03040000  # PX4 AUTO.LOITER
        run = RunFolder.open(out)
        assert run.meta["status"] == "interrupted"
        assert 1 <= run.committed_trials() < 3
        # the same vehicle, still holding: resume takes it from there
        assert main(["resume", str(out), "--connect", mock.url_for_pymavlink, "--quiet"]) == 0
    assert len([t for t in _trials(out) if t.valid]) == 3
