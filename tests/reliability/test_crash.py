"""kill -9 of gcs-ilc at chosen points, then resume: the run is whole, says it was interrupted,
keeps the interrupted flight's raw traffic, and ends where the uninterrupted run ends.

A few of the 50 seeded points of ``python benchmarks/reliability.py kill`` (RELIABILITY.md)."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from gcs_ilc.cli import main
from gcs_ilc.runs import RunFolder

pytestmark = pytest.mark.sitl

ROOT = Path(__file__).resolve().parents[2]
SHORT = ROOT / "tests" / "data" / "short.yaml"
CHILD = ROOT / "benchmarks" / "crash_child.py"
TRIALS = 2
# 300 rest samples: a trial flown after a fresh mock (resume) starts where one flown after the
# previous trial starts, to float32 precision (what is left of the previous trial is below
# 0.05 * 17 * 0.9045**300 = 7e-14 deg: tests/sitl/test_fly.py, TIGHT_REST)
ARGS = ["--trials", str(TRIALS), "--quiet", "--set", "vehicle.rest_samples=300"]


def _fly_args(out: Path, *extra: str) -> list[str]:
    return ["fly", str(SHORT), "--out", str(out), *ARGS, *extra]


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("ref") / "run"
    assert main(_fly_args(out)) == 0
    return out


def _assert_same_end(a: Path, b: Path) -> None:
    (sa, _), (sb, _) = RunFolder.open(a).load_state(), RunFolder.open(b).load_state()
    assert sb.iteration == sa.iteration == TRIALS
    assert sa.law_terms == sb.law_terms and sa.converged == sb.converged
    np.testing.assert_allclose(sb.s, sa.s, rtol=0, atol=1e-6)
    np.testing.assert_allclose(sb.norms, sa.norms, rtol=1e-7)


def _killed_at_write(out: Path, n: int, mode: str) -> None:
    """Fly, dying by SIGKILL at the n-th run-folder file write (benchmarks/crash_child.py)."""
    res = subprocess.run(
        [sys.executable, str(CHILD), str(n), mode, "--", *_fly_args(out)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert res.returncode == -signal.SIGKILL, res.stderr[-2000:]


def test_kill_while_committing_a_trial(reference, tmp_path, capsys):
    """Killed half-way through writing trial 1's state.npz (the 9th write: mission.yaml,
    run.json, run.json running, then 3 a trial: 0000.npz, 0000.json, state.npz, 0001.npz,
    0001.json, state.npz): trial 1's files exist but are not committed."""
    out = tmp_path / "run"
    _killed_at_write(out, 9, "torn")
    run = RunFolder.open(out)
    assert run.meta["target_trials"] == TRIALS  # --trials, not the mission's 8
    assert run.committed_trials() == 1
    assert run.status == "interrupted" and run.meta["status"] == "running"
    assert (out / "trials" / "0001.tlog").exists()  # renamed from .partial at the commit
    assert main(["export", str(out), "--format", "csv", "-o", str(tmp_path / "x")]) == 0
    assert "interrupted (killed while running)" in capsys.readouterr().err
    with open(tmp_path / "x" / "run.csv") as f:
        rows = dict(csv.reader(f))
    assert rows["status"] == "interrupted"
    with open(tmp_path / "x" / "trials.csv") as f:
        assert len(f.readlines()) == 1 + 1  # the committed trial only

    assert main(["resume", str(out), "--quiet"]) == 0
    assert "was interrupted" in capsys.readouterr().err
    _assert_same_end(reference, out)
    names = sorted(p.name for p in (out / "trials").iterdir() if not p.name.startswith("."))
    assert {"0001.interrupted-1.json", "0001.interrupted-1.npz", "0001.interrupted-1.tlog"} < set(
        names
    )
    assert RunFolder.open(out).status == "done"


def test_kill_before_the_folder_is_whole_leaves_none(reference, tmp_path, capsys):
    """Killed writing mission.yaml inside the folder being built: nothing at --out (the folder
    appears whole or not at all); resume says why; the same fly again completes."""
    out = tmp_path / "run"
    _killed_at_write(out, 1, "torn")
    assert not out.exists()
    assert main(["resume", str(out)]) == 2
    assert "flew nothing" in capsys.readouterr().err
    assert list(tmp_path.glob(".run.creating-*")), "the half-built folder beside --out"
    assert main(_fly_args(out)) == 0
    _assert_same_end(reference, out)
    assert not list(tmp_path.glob(".run.creating-*")), "the next fly removes what a kill left"


def test_kill_while_flying_keeps_the_partial_tlog_beside_the_retry(reference, tmp_path):
    out, events = tmp_path / "run", tmp_path / "events.jsonl"
    proc = subprocess.Popen(
        [sys.executable, "-m", "gcs_ilc.cli", *_fly_args(out, "--events", str(events))],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    try:
        deadline = time.monotonic() + 600
        while time.monotonic() < deadline and proc.poll() is None:
            lines = events.read_text().splitlines() if events.exists() else []
            if any(
                (d := json.loads(x))["event"] == "phase"
                and d["phase"] == "resting"
                and d.get("trial") == 1
                for x in lines
            ):
                break
            time.sleep(0.005)
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    run = RunFolder.open(out)
    k = run.committed_trials()
    assert k < TRIALS, "the campaign ended before the kill"
    # (its last few kB may still have been in the writer's buffer: kill -9 loses those)
    assert (out / "trials" / f"{k:04d}.tlog.partial").exists()
    assert not (out / "trials" / f"{k:04d}.tlog").exists()
    assert run.status == "interrupted"
    assert main(["resume", str(out), "--quiet"]) == 0
    _assert_same_end(reference, out)
    kept = out / "trials" / f"{k:04d}.interrupted-1.tlog"
    assert kept.exists() and (out / "trials" / f"{k:04d}.tlog").stat().st_size > 0


def test_resume_refuses_a_run_another_gcs_ilc_is_writing(reference, tmp_path, capsys):
    import shutil

    out = tmp_path / "run"
    shutil.copytree(reference, out)
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import fcntl, os, sys, time; fd = os.open(sys.argv[1], os.O_RDWR);"
            " fcntl.lockf(fd, fcntl.LOCK_EX); print('held', flush=True); time.sleep(60)",
            str(out / ".lock"),
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout.readline().strip() == "held"
        RunFolder.open(out).set_status("running")
        assert RunFolder.open(out).status == "running"  # held: not interrupted
        assert main(["resume", str(out), "--trials", str(TRIALS + 1)]) == 2
        assert "another gcs-ilc process is writing this run folder" in capsys.readouterr().err
    finally:
        holder.kill()
        holder.communicate()
    assert RunFolder.open(out).status == "interrupted"
