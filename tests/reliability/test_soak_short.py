"""Soak, CI-sized: what a campaign writes per trial does not grow with the trial's index.

benchmarks/soak.py flies 1000 lockstep trials and measures memory and time; here the run
folder's writes are counted (not timed) over a 40-trial campaign: each commit writes its own
trial's files once and the state, never an earlier trial's file nor run.json, and its bytes stay
the same at trial 39 as at trial 1 but for the 17 bytes per trial the state must carry
(state.npz is rewritten whole at each commit: 22 kB at trial 1000)."""

from __future__ import annotations

import os
from collections import Counter
from pathlib import Path

from gcs_ilc import runs
from gcs_ilc.cli import main

ROOT = Path(__file__).resolve().parents[2]
SHORT = ROOT / "tests" / "data" / "short.yaml"
TRIALS = 40
#: what state.npz gains per trial: that trial's error norm (float64), convergence flag (bool)
#: and law-term count (int64), which resume needs (the rest of the state has a fixed size)
STATE_BYTES_PER_TRIAL = 8 + 1 + 8


def test_run_folder_writes_per_trial_do_not_grow_with_the_trial_index(tmp_path, monkeypatch):
    writes: list[tuple[str, int]] = []  # (name inside the run folder, bytes), in order
    atomic_write = runs._atomic_write

    def counting(path, data):
        path = Path(path)
        writes.append(
            (f"trials/{path.name}" if path.parent.name == "trials" else path.name, len(data))
        )
        atomic_write(path, data)

    monkeypatch.setattr(runs, "_atomic_write", counting)
    monkeypatch.setattr(os, "fsync", lambda fd: None)  # durability is not what is counted here
    out = tmp_path / "run"
    args = ["simulate", str(SHORT), "--trials", str(TRIALS), "--out", str(out), "--quiet"]
    assert main([*args, "--set", "ilc.compensator=none"]) == 0

    times = Counter(name for name, _ in writes)
    for k in range(TRIALS):  # each trial's files are written once: never rewritten later
        assert times[f"trials/{k:04d}.npz"] == 1 and times[f"trials/{k:04d}.json"] == 1
    assert len([n for n in times if n.startswith("trials/")]) == 2 * TRIALS
    assert times["state.npz"] == TRIALS  # the commit point, once per trial
    assert times["run.json"] <= 3  # created, running, done: not once per trial

    def sizes(name_of):
        return [next(b for n, b in writes if n == name_of(k)) for k in range(TRIALS)]

    npz = sizes(lambda k: f"trials/{k:04d}.npz")
    assert len(set(npz)) == 1, npz  # the same arrays of the same 61 samples
    summary = sizes(lambda k: f"trials/{k:04d}.json")
    assert max(summary) - min(summary) <= 32, summary  # the digits of error_norm and duration_s
    state = [b for n, b in writes if n == "state.npz"]
    # less those 17 bytes a trial, the state's size stays put once its window of recent errors
    # is full (the first trials), up to the digits of its JSON meta (4 bytes a character)
    fixed = [b - STATE_BYTES_PER_TRIAL * k for k, b in enumerate(state)][4:]
    assert max(fixed) - min(fixed) <= 4 * 32, fixed
