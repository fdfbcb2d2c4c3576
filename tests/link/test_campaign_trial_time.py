"""benchmarks/campaign.py's trial time: what it reads from a run folder's trials."""

import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
from benchmarks.campaign import trial_time  # noqa: E402


def _trial(folder: Path, k: int, samples: int, duration_s: float, wall_s: float | None) -> None:
    extra = {"trial": k, "duration_s": duration_s}
    if wall_s is not None:
        extra["link"] = {"wall_s": wall_s, "lockstep": True}
    (folder / f"{k:04d}.json").write_text(json.dumps(extra))
    np.savez(folder / f"{k:04d}.npz", time_s=np.arange(samples) * 0.1)


def test_sums_each_trials_duration_flight_and_samples(tmp_path):
    trials = tmp_path / "trials"
    trials.mkdir()
    flown = [(251, 0.21, 0.11), (251, 0.18, 0.095), (100, 0.07, 0.04)]
    for k, (n, d, w) in enumerate(flown):
        _trial(trials, k, n, d, w)
    (trials / "0003.tlog").write_bytes(b"")  # other files of the folder are not trials
    got = trial_time(tmp_path)
    assert got["trials_duration"] == pytest.approx(sum(d for _, d, _ in flown))
    assert got["trials_flight"] == pytest.approx(sum(w for _, _, w in flown))
    assert got["trials_vehicle"] == pytest.approx(sum(n for n, _, _ in flown) * 0.1)


def test_a_trial_without_the_links_wall_time_leaves_the_flights_sum_unknown(tmp_path):
    trials = tmp_path / "trials"
    trials.mkdir()
    _trial(trials, 0, 251, 0.2, 0.1)
    _trial(trials, 1, 251, 0.2, None)  # a backend that does not time its flight
    got = trial_time(tmp_path)
    assert got["trials_duration"] == pytest.approx(0.4)
    assert math.isnan(got["trials_flight"])


@pytest.mark.parametrize(
    "argv, runs",
    [
        (["--quick"], 1),
        (["--quick", "--repeat", "4"], 4),
        ([], 3),
        (["--repeat", "2"], 2),
        (["--case", "px4,stream,pymavlink", "--repeat", "5"], 5),
    ],
)
def test_the_runs_per_case_follow_repeat_with_or_without_quick(monkeypatch, capsys, argv, runs):
    import benchmarks.campaign as campaign

    seen = []
    monkeypatch.setattr(campaign, "measure", lambda cases, repeat: seen.append(repeat) or [])
    assert campaign.main(argv) == 0
    assert seen == [runs]
