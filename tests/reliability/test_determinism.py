"""The same mission flown twice in lockstep, with the other core kept busy: byte-identical
samples and identical decisions (lockstep makes the vehicle's clock ours, so wall-clock load
must change nothing but wall time), loss-free and through sitl-mock's seeded ``--loss``."""

from __future__ import annotations

import json
import random
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from gcs_ilc.cli import main
from gcs_ilc.runs import DECISIONS
from sitl_mock.loss import LossDraw
from tests.reliability.own_vehicle import start_mocks
from tests.reliability.stalls import Stalls

ROOT = Path(__file__).resolve().parents[2]
SHORT = ROOT / "tests" / "data" / "short.yaml"


def _fly(out: Path, *extra: str) -> None:
    assert main(["fly", str(SHORT), "--out", str(out), "--quiet", "--trials", "3", *extra]) == 0


def _assert_identical(a: Path, b: Path) -> None:
    names = sorted(p.name for p in (a / "trials").glob("*.npz"))
    assert names == sorted(p.name for p in (b / "trials").glob("*.npz")) and names
    for name in names:
        with np.load(a / "trials" / name) as za, np.load(b / "trials" / name) as zb:
            assert za.files == zb.files
            for k in za.files:
                assert za[k].tobytes() == zb[k].tobytes(), f"{name}: {k} differs"
        ja = json.loads((a / "trials" / name).with_suffix(".json").read_text())
        jb = json.loads((b / "trials" / name).with_suffix(".json").read_text())
        assert {k: ja.get(k) for k in DECISIONS} == {k: jb.get(k) for k in DECISIONS}
    with np.load(a / "state.npz") as sa, np.load(b / "state.npz") as sb:
        for k in sa.files:
            assert sa[k].tobytes() == sb[k].tobytes(), f"state.npz: {k} differs"


def _busy():
    return subprocess.Popen([sys.executable, "-c", "while True: pass"])


@pytest.mark.sitl
@pytest.mark.parametrize("transport", ["stream"])  # the setpoint-per-step transport
def test_two_lockstep_flights_under_load_are_byte_identical(tmp_path, transport):
    busy = _busy()
    try:
        runs = [tmp_path / "a", tmp_path / "b"]
        for out in runs:
            _fly(out, "--set", f"vehicle.transport={transport}")
    finally:
        busy.kill()
        busy.wait()
    _assert_identical(*runs)


def _start_lossy_mocks(autopilot: str, count: int = 1) -> list:
    """``count`` lockstep mocks of ``autopilot`` through ``--loss 0.05 --seed 1``."""
    args = ("--lockstep", "--mission", str(SHORT), "--loss", "0.05", "--seed", "1")
    args += ("--autopilot", autopilot)
    # ready_timeout_s: a hang guard: its imports take seconds on a loaded machine
    return start_mocks(*[args] * count, trace=False, ready_timeout_s=120)


def _fly_lossy(out: Path, autopilot: str, mock=None) -> dict:
    """The short mission in lockstep through ``--loss 0.05 --seed 1`` (px4: a takeoff to 3 m
    first), 2 stream trials, on ``mock`` (from ``_start_lossy_mocks``) or a mock started here;
    the mock's counters."""
    start = ["--set", "vehicle.start=takeoff", "--set", "vehicle.takeoff_altitude_m=3"]
    if mock is None:
        (mock,) = _start_lossy_mocks(autopilot)
    # the 1.5 s listen for other vehicles kept (tests/reliability/own_vehicle.py): its
    # heartbeats, both ways, are wall-timed packets in flights whose samples must not depend
    # on the wall clock
    with mock:
        rc = main(
            ["fly", str(SHORT), "--connect", mock.url_for_pymavlink, "--out", str(out)]
            + ["--quiet", "--trials", "2", "--set", "vehicle.lockstep=true"]
            + ["--set", "vehicle.transport=stream", "--set", "vehicle.trial_retries=6"]
            + (start if autopilot != "ideal" else [])
        )
        stats = mock.stop() or {}
    mock.cleanup()
    assert rc == 0
    return stats


def _fly_lossy_busy(out: Path, autopilot: str, mock=None) -> dict:
    """_fly_lossy beside a busy core (the other one)."""
    busy = _busy()
    try:
        return _fly_lossy(out, autopilot, mock)
    finally:
        busy.kill()
        busy.wait()


@pytest.fixture(scope="module")
def ideal_lossy(tmp_path_factory) -> tuple[Path, dict]:
    """One lossy flight of the ideal vehicle beside a busy core, and the mock's counters: the
    first of the ideal vehicle's pair below and the flight the stalled one must equal (each
    test flies its own second flight, so the two assert different things on the same
    reference)."""
    out = tmp_path_factory.mktemp("ideal-lossy") / "run"
    return out, _fly_lossy_busy(out, "ideal")


@pytest.mark.sitl
@pytest.mark.parametrize(
    "autopilot",
    # ideal: its rest ended a step later in one flight of some pairs beside a busy core until
    # the lockstep rest stopped taking the wall clock as an input (RELIABILITY.md, "Determinism")
    ["px4", "ideal"],
)
def test_two_lossy_lockstep_flights_under_load_are_byte_identical(request, tmp_path, autopilot):
    """Through 5 % loss each way. sitl-mock drew its loss from one random stream per
    direction, and its heartbeats (wall-timed packets) took draws from it, so load changed
    which setpoints and reports were lost: on that mock px4 flights like these differed in 2
    pairs of 2 (``benchmarks/lossy_determinism.py --autopilot px4 --trials 2``). Now a
    packet's draw is keyed by what it is (sitl_mock/loss.py). Two trials, not one: the rest
    before trial 1 brings the heading back from where trial 0 ended, so a rest step judged on
    the wrong report moves the rest's end (the rest before trial 0 starts at r[0])."""
    first, second = tmp_path / "a", tmp_path / "b"
    if autopilot == "ideal":
        first, first_stats = request.getfixturevalue("ideal_lossy")
        stats = [first_stats, _fly_lossy_busy(second, autopilot)]
    else:
        mocks = _start_lossy_mocks(autopilot, 2)
        try:
            stats = [_fly_lossy_busy(first, autopilot, mocks[0])]
            stats.append(_fly_lossy_busy(second, autopilot, mocks[1]))
        finally:
            for mock in mocks:
                mock.cleanup()
    for s in stats:  # the loss was there, both ways
        assert s.get("tx_dropped_loss", 0) > 20 and s.get("rx_dropped_loss", 0) > 20, s
    _assert_identical(first, second)


@pytest.mark.sitl
def test_two_lossy_lockstep_flights_with_the_ground_stalled_are_byte_identical(
    tmp_path, ideal_lossy
):
    """The lossy pair again, the second flight with the ground station paused at seeded random
    points (tests/reliability/stalls.py: its reader, its flying thread) and every trial
    started 0.6-1.2 s after its rest: a loaded machine on demand. Before the rest's decisions
    left the wall clock, the ideal vehicle's pair differed: a trial that started more than
    0.5 s after its rest took one more rest step (OFFBOARD "may have lapsed"), and a rest
    step whose report was lost counted or not as a clock probe's answer (sent by wall time)
    brought its heading instead, so the rest ended a step apart (on main this failed, the px4
    case passed: its rest already asked again for a lost step-start report). The first flight
    is the ideal vehicle's of the pair above (flown beside a busy core)."""
    stalls = Stalls(1, trial_p=1.0, trial_s=(0.6, 1.2))  # every trial 0.6-1.2 s late
    undo = stalls.install()
    try:
        _fly_lossy(tmp_path / "b", "ideal")
    finally:
        undo()
    assert stalls.reader_pauses > 0, "the reader thread was never paused"
    _assert_identical(ideal_lossy[0], tmp_path / "b")


# ---------------------------------------------------------------------- the draw itself
MAV = mavlink.MAVLink(None)


def _report(k: int):
    return MAV.attitude_encode(100 * k, 0.0, 0.0, 0.01 * k, 0.0, 0.0, 0.0)


@pytest.mark.parametrize("loss", [0.05, 0.2, 0.4])
def test_the_loss_rate_is_what_loss_says(loss):
    """Over 10 000 packets, distinct ones, copies of one, and PINGs differing only in their
    stamp and count, the fraction dropped is ``--loss`` (within 0.025: 5 standard deviations
    at 0.4)."""
    n = 10_000
    draw = LossDraw(loss, 1, "tx")
    distinct = sum(draw.drops(_report(k), 100_000 * k) for k in range(n)) / n
    beat = MAV.heartbeat_encode(2, 12, 0, 0, 4)
    copies = sum(draw.drops(beat, 0) for _ in range(n)) / n
    rx = LossDraw(loss, 1, "rx")
    pings = sum(rx.drops(MAV.ping_encode(k, k, 0, 0), 7) for k in range(n)) / n
    for fraction in (distinct, copies, pings):
        assert abs(fraction - loss) < 0.025, (distinct, copies, pings)


def test_a_reports_draw_does_not_move_with_wall_timed_packets():
    """The same reports with heartbeats and wall-stamped PINGs at other places between them
    (as load moves them): each report is lost or kept alike. One random stream per direction
    gave another pattern for every heartbeat moved."""
    rng = random.Random(5)

    def fates(seed_of_interleaving: int) -> list[bool]:
        draw, rx = LossDraw(0.2, 3, "tx"), LossDraw(0.2, 3, "rx")
        order = random.Random(seed_of_interleaving)
        out = []
        for k in range(2000):
            while order.random() < 0.3:  # heartbeats, a PING and its answer, wall-timed
                draw.drops(MAV.heartbeat_encode(2, 12, 0, 0, 4), 100_000 * k)
                ping = MAV.ping_encode(rng.getrandbits(40), rng.getrandbits(16), 0, 0)
                rx.drops(ping, 100_000 * k)
                draw.drops(MAV.ping_encode(ping.time_usec, ping.seq, 255, 0), 100_000 * k)
            out.append(draw.drops(_report(k), 100_000 * k))
        return out

    a, b = fates(1), fates(2)
    assert a == b and 300 < sum(a) < 500


def test_a_copy_sent_again_has_its_own_draw():
    """A lost setpoint sent again is not lost again for being the same packet: its n-th copy
    has its own draw, the same in every run."""
    sp = MAV.set_position_target_local_ned_encode(
        0, 1, 1, 1, 0xDF8, 0.0, 0.0, -3.0, 0, 0, 0, 0, 0, 0, 0.5, 0
    )
    runs = []
    for _ in range(2):
        rx = LossDraw(0.5, 1, "rx")
        runs.append([rx.drops(sp, 5_000_000) for _ in range(64)])
    assert runs[0] == runs[1] and 16 < sum(runs[0]) < 48
