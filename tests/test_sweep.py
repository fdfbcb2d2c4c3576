"""``gcs-ilc sweep``: grid parsing, bad input, determinism across --jobs, agreement with
``gcs-ilc simulate`` point by point, the summary's spread."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest

from gcs_ilc.cli import main
from gcs_ilc.runs import RunFolder
from gcs_ilc.sweep import grid_points, parse_grid

ROOT = Path(__file__).resolve().parent.parent
SCENARIO2 = ROOT / "missions" / "paper_scenario2.yaml"
GRID = ["--grid", "ilc.compensator.design=1,2", "--grid", "sitl.seed=1..3"]
FEW = ["--trials", "5", "--set", "sitl.noise_frozen=false", "--set", "ilc.convergence=plateau"]


def test_parse_grid_values_and_ranges():
    grid = parse_grid(["ilc.compensator.design=1, 2,4", "sitl.seed=3..5"])
    assert grid == [("ilc.compensator.design", ["1", "2", "4"]), ("sitl.seed", ["3", "4", "5"])]
    points = grid_points(grid)
    assert len(points) == 9 and [p.index for p in points] == list(range(9))
    assert points[1].overrides == ["ilc.compensator.design=1", "sitl.seed=4"]  # last fastest


@pytest.mark.parametrize(
    "item, message",
    [
        ("design", "expected dotted.key=v1,v2"),
        ("a..b=1", "expected dotted.key=v1,v2"),
        ("sitl.seed=5..1", "increasing range"),
        ("sitl.seed=1,,2", "separated by commas"),
    ],
)
def test_parse_grid_rejects(item, message):
    with pytest.raises(ValueError, match=message):
        parse_grid([item])


def _read(path):
    with open(path) as f:
        return list(csv.reader(f))


def _overlay_built_not_drawn(real):
    """sweep.overlay_figure for the sweeps whose PNG no test reads: the figure is still built
    from the rows, its savefig writes a bare PNG signature (the jobs-2 sweep draws it)."""

    def build(rows, title):
        fig = real(rows, title)
        fig.savefig = lambda path, **kwargs: Path(path).write_bytes(b"\x89PNG\r\n\x1a\n")
        return fig

    return build


@pytest.fixture(scope="module")
def sweeps(tmp_path_factory):
    from gcs_ilc import sweep

    tmp = tmp_path_factory.mktemp("sweep")
    out = {}
    for jobs in (1, 2):
        d = tmp / f"jobs{jobs}"
        argv = ["sweep", str(SCENARIO2), *GRID, *FEW, "--jobs", str(jobs), "-o", str(d)]
        with pytest.MonkeyPatch.context() as mp:
            if jobs == 1:
                mp.setattr(sweep, "overlay_figure", _overlay_built_not_drawn(sweep.overlay_figure))
            assert main(argv + ["--keep-runs"]) == 0
        out[jobs] = d
    d = tmp / "in-memory"
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(sweep, "overlay_figure", _overlay_built_not_drawn(sweep.overlay_figure))
        assert main(["sweep", str(SCENARIO2), *GRID, *FEW, "--jobs", "2", "-o", str(d)]) == 0
    out["memory"] = d
    return out


def test_the_same_grid_gives_the_same_tables_at_any_jobs(sweeps):
    for name in ("sweep.csv", "summary.csv"):
        assert _read(sweeps[1] / name) == _read(sweeps[2] / name)
    rows = _read(sweeps[2] / "sweep.csv")
    assert rows[0][:3] == ["index", "ilc.compensator.design", "sitl.seed"]
    assert [r[1:3] for r in rows[1:]] == [[d, s] for d in "12" for s in "123"]
    assert (sweeps[2] / "error-norms-overlay.png").stat().st_size > 10_000


def test_in_memory_runs_give_the_same_results_and_write_no_trials(sweeps):
    kept, memory = _read(sweeps[2] / "sweep.csv"), _read(sweeps["memory"] / "sweep.csv")
    assert [r[:-1] for r in kept] == [r[:-1] for r in memory]  # all but the run folder column
    assert all(r[-1] == "" for r in memory[1:])
    assert not list((sweeps["memory"] / "runs").rglob("*.npz"))


def test_each_point_is_what_simulate_gives(sweeps, tmp_path):
    rows = _read(sweeps[2] / "sweep.csv")
    header = rows[0]
    for row in (rows[2], rows[4]):
        rec = dict(zip(header, row, strict=True))
        out = tmp_path / rec["index"]
        argv = ["simulate", str(SCENARIO2), "--out", str(out), "--quiet", *FEW]
        argv += ["--set", f"ilc.compensator.design={rec['ilc.compensator.design']}"]
        argv += ["--set", f"sitl.seed={rec['sitl.seed']}"]
        assert main(argv) == 0
        final = [t.error_norm for t in RunFolder.open(out).trials()][-1]
        assert float(rec["final_error"]) == final
        swept = RunFolder.open(sweeps[2] / rec["run"]).trials()
        assert [t.error_norm for t in swept][-1] == final


def test_summary_spread_is_over_the_seeds(sweeps):
    rows = _read(sweeps[1] / "sweep.csv")[1:]
    summary = {r[0]: r for r in _read(sweeps[1] / "summary.csv")[1:]}
    for design in "12":
        finals = np.array([float(r[3]) for r in rows if r[1] == design])
        s = summary[design]
        assert int(s[1]) == 3
        assert float(s[3]) == pytest.approx(np.median(finals), rel=1e-12)
        assert float(s[5]) == pytest.approx(np.std(finals, ddof=1), rel=1e-12)
        assert float(s[5]) > 0  # fresh noise: the seeds differ


def test_bad_grid_is_one_line_exit_2(tmp_path, capsys):
    out = tmp_path / "s"
    assert main(["sweep", str(SCENARIO2), "--grid", "sitl.seed=9..1", "-o", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--grid: expected an increasing range" in err[0]
    assert not out.exists()


def test_a_bad_value_in_the_grid_is_bad_input_before_anything_runs(tmp_path, capsys):
    out = tmp_path / "s"
    argv = ["sweep", str(SCENARIO2), "--grid", "ilc.compensator.design=2,7", "-o", str(out)]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [
        "--grid ilc.compensator.design=7: ilc.compensator.design: "
        "expected an integer from 1 to 4, got 7"
    ]
    assert not out.exists()


def test_points_that_differ_only_in_seed_or_noise_share_one_design():
    """The sweep builds (and validates) a design once per design_key: seeds and noise do not
    enter it, the compensator and the model do."""
    from gcs_ilc.mission import load_mission
    from gcs_ilc.sweep import design_key

    def key(*sets):
        return design_key(load_mission(SCENARIO2, list(sets)))

    base = key("sitl.seed=1")
    assert key("sitl.seed=2") == base
    assert key("sitl.noise_std_deg=0.1", "sitl.noise_frozen=false") == base
    assert key("ilc.compensator.design=2") != base
    assert key("model.den=[0.9829, -1.775, 0.8041]") != base


def test_workers_run_one_blas_thread_each_and_the_parent_keeps_its_own(monkeypatch):
    """N workers on N cores: each worker's BLAS/OpenMP pools have one thread (the variables
    are set in the worker and threadpoolctl limits the pools already loaded); the parent's
    environment is as it was."""
    from gcs_ilc.sweep import THREAD_VARS, worker_pool, worker_threads

    monkeypatch.setenv("OPENBLAS_NUM_THREADS", "7")
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    with worker_pool(2) as pool:
        seen = [pool.submit(worker_threads).result() for _ in range(4)]
    for s in seen:
        assert all(s[var] == "1" for var in THREAD_VARS)
        assert s["pools"] and all(n == 1 for n in s["pools"])
    import os

    assert os.environ["OPENBLAS_NUM_THREADS"] == "7" and "OMP_NUM_THREADS" not in os.environ
