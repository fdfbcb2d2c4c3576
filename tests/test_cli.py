"""The CLI over simulate / check / export / resume: exit codes, run folder, export columns."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
from scipy.io import loadmat

from gcs_ilc.cli import main
from gcs_ilc.runs import (
    EXPORT_RUN_FIELDS,
    EXPORT_SAMPLE_COLUMNS,
    EXPORT_TRIAL_COLUMNS,
    SAMPLE_COLUMNS,
    TRIAL_COLUMNS,
    UNITS,
    RunFolder,
)

ROOT = Path(__file__).resolve().parent.parent
DEFAULT = ROOT / "missions" / "default.yaml"


@pytest.fixture(scope="module")
def default_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("runs") / "default"
    assert main(["simulate", str(DEFAULT), "--out", str(out), "--quiet"]) == 0
    return out


def test_simulate_writes_every_trial_and_the_state(default_run):
    run = RunFolder.open(default_run)
    trials = run.trials()
    assert [t.trial for t in trials] == list(range(14))
    assert all(t.valid for t in trials)
    state, progress = run.load_state()
    assert progress.next_trial == 14 and state.iteration == 14
    assert run.meta["status"] == "done"
    # trial convention: e_j = r - y_j, command u_j = r + s_j, s_0 = 0
    t0 = trials[0]
    np.testing.assert_array_equal(t0.command_deg, t0.reference_deg)
    np.testing.assert_allclose(t0.error_deg, t0.reference_deg - t0.response_deg, atol=0)
    assert t0.error_norm == pytest.approx(np.linalg.norm(t0.error_deg), rel=1e-15)


def test_default_mission_design2_reaches_zero_after_the_update(default_run):
    """Exact inverse + design 2 on the nominal plant: error ~0 one trial after the update,
    up to the float32 resolution of the MAVLink wire that simulate models (~1e-6 deg)."""
    trials = RunFolder.open(default_run).trials()
    updated = [t.trial for t in trials if t.law_updated]
    assert updated, "the law was never updated"
    after = trials[updated[0] + 1].error_norm
    assert after < 1e-3 * trials[updated[0]].error_norm


def test_export_csv_has_the_spec_columns_first(default_run, tmp_path):
    assert main(["export", str(default_run), "--format", "csv", "-o", str(tmp_path)]) == 0
    with open(tmp_path / "trials.csv") as f:
        rows = list(csv.reader(f))
    assert tuple(rows[0][: len(TRIAL_COLUMNS)]) == TRIAL_COLUMNS
    assert tuple(rows[0]) == EXPORT_TRIAL_COLUMNS
    assert len(rows) == 15
    with open(tmp_path / "samples.csv") as f:
        rows = list(csv.reader(f))
    assert tuple(rows[0][: 2 + len(SAMPLE_COLUMNS)]) == ("trial", "sample") + SAMPLE_COLUMNS
    assert tuple(rows[0]) == ("trial", "sample") + EXPORT_SAMPLE_COLUMNS
    assert len(rows) == 1 + 14 * 251
    trials = RunFolder.open(default_run).trials()
    last = rows[-1]
    assert float(last[5]) == trials[-1].response_deg[-1]  # repr round-trips exactly
    assert int(last[7]) == int(trials[-1].vehicle_time_ms[-1])
    with open(tmp_path / "run.csv") as f:
        run = dict(list(csv.reader(f))[1:])
    assert tuple(run) == EXPORT_RUN_FIELDS
    assert run["status"] == "done" and run["command"] == "simulate"
    assert run["sample_time_s"] == "0.1" and run["convergence_rule"] == "plateau"


def test_every_export_column_has_a_unit_and_the_readme_lists_it():
    readme = (ROOT / "README.md").read_text()
    for c in ("sample",) + EXPORT_TRIAL_COLUMNS + EXPORT_SAMPLE_COLUMNS:
        assert c in UNITS, c
        assert f"`{c}`" in readme, c


@pytest.fixture(scope="module")
def exports(default_run, tmp_path_factory) -> Path:
    """The default run exported once in each format (csv folder ``c``, ``c.json``, ``c.mat``),
    for the tests that only read the exports."""
    out = tmp_path_factory.mktemp("exports")
    for fmt, name in (("csv", "c"), ("json", "c.json"), ("mat", "c.mat")):
        assert main(["export", str(default_run), "--format", fmt, "-o", str(out / name)]) == 0
    return out


def test_exports_agree_on_every_trial_field(default_run, exports):
    """csv, json and mat carry the same schema and the same values; converged is eq. (6)."""
    with open(exports / "c" / "trials.csv") as f:
        rows = list(csv.DictReader(f))
    doc = json.loads((exports / "c.json").read_text())
    mat = loadmat(exports / "c.mat")
    trials = RunFolder.open(default_run).trials()
    for i, t in enumerate(trials):
        row, js = rows[i], doc["trials"][i]
        assert set(EXPORT_TRIAL_COLUMNS) <= set(js)
        assert int(row["converged"]) == js["converged"] == mat["converged"][0, i] == t.eq6
        assert int(row["rule_converged"]) == js["rule_converged"] == t.converged
        assert int(row["law_updated"]) == js["law_updated"] == mat["law_updated"][0, i]
        rms = t.error_norm / np.sqrt(251)
        assert float(row["rms_error_deg"]) == pytest.approx(rms, rel=1e-12)
        assert js["rms_error_deg"] == pytest.approx(mat["rms_error_deg"][0, i], rel=1e-15)
        assert float(row["max_error_deg"]) == np.max(np.abs(t.error_deg))
        assert js["max_error_deg"] == mat["max_error_deg"][0, i]
    assert doc["run"]["status"] == "done" and doc["units"]["error_norm"].startswith("deg")
    assert any(t.law_updated and not t.eq6 for t in trials)  # the plateau rule fired alone


def test_export_json_and_mat(exports):
    doc = json.loads((exports / "c.json").read_text())
    assert doc["mission"]["name"] == "default"
    assert len(doc["trials"]) == 14
    first = doc["trials"][0]
    assert set(TRIAL_COLUMNS) <= set(first)
    assert set(first["samples"]) == {"sample", *EXPORT_SAMPLE_COLUMNS}  # samples.csv less trial
    mat = loadmat(exports / "c.mat")
    assert mat["error_norm"].size == 14
    assert mat["response_deg"].shape == (14, 251)
    np.testing.assert_allclose(mat["error_norm"].ravel(), [t["error_norm"] for t in doc["trials"]])


def test_check_passes_the_default_and_fails_a_divergent_design(capsys):
    assert main(["check", str(DEFAULT)]) == 0
    out = capsys.readouterr().out
    assert "spectral radius" in out and "result: ok" in out
    # scipy's odd padding with the one-step-lead inverse diverges on a finite trial
    assert main(["check", str(DEFAULT), "--set", "ilc.Q.lowpass.edge=odd"]) == 1
    out = capsys.readouterr().out
    assert "DIVERGES" in out and "result: FAIL" in out
    assert "(5)   ||Lambda|| = 0.0000" in out  # ... although (5) holds


def test_check_warns_on_fresh_noise_with_the_paper_rule(capsys):
    main(
        ["check", str(DEFAULT), "--set", "sitl.noise_std_deg=0.1", "--set", "ilc.convergence=paper"]
    )
    assert "eq. (6)" in capsys.readouterr().out


def test_bad_mission_exits_2_with_one_line_no_traceback(tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text(DEFAULT.read_text().replace("sample_time_s: 0.1", "sample_time_s: fast"))
    assert main(["simulate", str(bad), "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"{bad}:")
    assert "sample_time_s" in err and "Traceback" not in err
    assert not (tmp_path / "r").exists()


def test_bad_override_exits_2(tmp_path, capsys):
    assert (
        main(
            [
                "simulate",
                str(DEFAULT),
                "--set",
                "ilc.compensator.design=7",
                "--out",
                str(tmp_path / "r"),
            ]
        )
        == 2
    )
    assert "--set" in capsys.readouterr().err


def test_not_a_run_folder_exits_2(tmp_path, capsys):
    assert main(["export", str(tmp_path), "--format", "csv"]) == 2
    assert "not a gcs-ilc run folder" in capsys.readouterr().err


def test_resume_of_an_interrupted_simulation_equals_an_uninterrupted_one(tmp_path):
    """Stop after 5 trials (as if killed after trial 4 was committed), resume to 14: the
    learning state is bit-for-bit the uninterrupted run's, noise included."""
    noisy = ["--set", "sitl.noise_std_deg=0.05", "--set", "ilc.convergence=plateau"]
    full, part = tmp_path / "full", tmp_path / "part"
    assert main(["simulate", str(DEFAULT), "--out", str(full), "--quiet", *noisy]) == 0
    assert (
        main(["simulate", str(DEFAULT), "--out", str(part), "--quiet", "--trials", "5", *noisy])
        == 0
    )
    run = RunFolder.open(part)
    run.meta["target_trials"] = 14
    run.set_status("interrupted")
    assert main(["resume", str(part), "--quiet"]) == 0
    a, _ = RunFolder.open(full).load_state()
    b, _ = RunFolder.open(part).load_state()
    np.testing.assert_array_equal(a.s, b.s)
    np.testing.assert_array_equal(a.compensation, b.compensation)
    assert a.norms == b.norms and a.converged == b.converged and a.law_terms == b.law_terms


def test_uncommitted_trial_files_are_ignored_and_reflown(tmp_path):
    """Trial files past the commit point (a kill between writing them and state.npz) do not
    count; resume flies that trial again."""
    part = tmp_path / "part"
    assert main(["simulate", str(DEFAULT), "--out", str(part), "--quiet", "--trials", "3"]) == 0
    run = RunFolder.open(part)
    stem = run.trial_stem(3)
    stem.with_suffix(".json").write_text('{"trial": 3, "garbage": true}')
    assert run.committed_trials() == 3
    assert len(run.trials()) == 3
    run.meta["target_trials"] = 5
    run.set_status("interrupted")
    assert main(["resume", str(part), "--quiet"]) == 0
    assert [t.trial for t in RunFolder.open(part).trials()] == [0, 1, 2, 3, 4]


def test_safety_abort_when_the_error_grows_past_the_bound(tmp_path, capsys):
    """A design that diverges on the finite trial (odd padding) is stopped once ||e_j|| passes
    abort_error_growth x the best so far (the learning-signal bounds slow it, they do not stop
    it); every trial flown is on disk; exit 1."""
    out = tmp_path / "diverging"
    rc = main(
        [
            "simulate",
            str(DEFAULT),
            "--out",
            str(out),
            "--quiet",
            "--set",
            "ilc.Q.lowpass.edge=odd",
            "--set",
            "ilc.compensator=none",
            "--set",
            "safety.abort_error_growth=1.5",
            "--set",
            "ilc.trials=30",
        ]
    )
    assert rc == 1
    assert "grew past 1.5 x the best so far" in capsys.readouterr().err
    run = RunFolder.open(out)
    trials = run.trials()
    best = min(t.error_norm for t in trials[:-1])
    assert trials[-1].error_norm > 1.5 * best
    assert all(
        t.error_norm <= 1.5 * min(u.error_norm for u in trials[: t.trial + 1]) for t in trials[:-1]
    )
    assert run.meta["status"].startswith("stopped")


def test_commands_are_clamped_before_they_are_sent(tmp_path):
    out = tmp_path / "clamped"
    assert (
        main(
            [
                "simulate",
                str(DEFAULT),
                "--out",
                str(out),
                "--quiet",
                "--set",
                "safety.max_command_deviation_deg=20",
                "--set",
                "safety.max_learning_rate_deg_s=100",
            ]
        )
        == 0
    )
    trials = RunFolder.open(out).trials()
    deviation = np.array([t.command_deg - t.reference_deg for t in trials])
    assert np.abs(deviation).max() <= 20.0
    assert np.abs(np.diff(deviation, axis=1)).max() <= 100.0 * 0.1 + 1e-9
    assert np.abs(deviation).max() == pytest.approx(20.0)  # the bound did bind
    assert any("clamped" in n for t in trials for n in t.notes)


@pytest.mark.parametrize("value", ["0", "-3", "two", "10001", "99999999999999999999"])
def test_trials_must_be_a_bounded_positive_integer(value, tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["simulate", str(DEFAULT), "--trials", value, "--out", str(tmp_path / "r")])
    assert exc.value.code == 2
    assert "--trials: expected an integer from 1 to 10000" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()


def test_zpetc_on_a_minimum_phase_model_is_the_exact_inverse(capsys):
    """With no zero outside the unit circle ZPETC has nothing to approximate."""
    assert main(["check", str(DEFAULT), "--set", "ilc.L.method=zpetc"]) == 0
    assert "spectral radius 0.0861" in capsys.readouterr().out


def test_a_csv_reference_travels_with_the_run(tmp_path):
    """The run folder keeps its own copy: export and resume work after the source CSV is
    edited or deleted."""
    ref = tmp_path / "ref.csv"
    t = np.arange(0, 61) * 0.1
    ref.write_text(
        "time_s,heading_deg\n" + "".join(f"{float(a)!r},{float(10 * np.sin(a))!r}\n" for a in t)
    )
    mission = tmp_path / "m.yaml"
    text = DEFAULT.read_text().replace(
        "  waypoints: [[0, 0], [5, 30], [10, 30], [15, -20], [25, 0]]", "  csv: ref.csv"
    )
    mission.write_text(text)
    out = tmp_path / "run"
    assert main(["simulate", str(mission), "--out", str(out), "--quiet", "--trials", "2"]) == 0
    ref.unlink()
    run = RunFolder.open(out)
    assert (out / "reference.csv").exists()
    np.testing.assert_array_equal(run.mission.reference, 10 * np.sin(t))
    run.meta["target_trials"] = 4
    run.set_status("interrupted")
    assert main(["resume", str(out), "--quiet"]) == 0
    assert len(RunFolder.open(out).trials()) == 4
    assert main(["export", str(out), "--format", "csv", "-o", str(tmp_path / "x")]) == 0


def test_unwritable_export_path_is_bad_input(default_run, capsys):
    assert main(["export", str(default_run), "--format", "csv", "-o", "/proc/no/such"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("gcs-ilc: -o: expected a writable path") and "Traceback" not in err


def test_a_learning_state_that_does_not_fit_the_mission_is_bad_input(tmp_path, capsys):
    out = tmp_path / "r"
    assert main(["simulate", str(DEFAULT), "--out", str(out), "--quiet", "--trials", "2"]) == 0
    short = tmp_path / "short.yaml"
    short.write_text(DEFAULT.read_text().replace("[15, -20], [25, 0]", "[15, -20], [24, 0]"))
    (out / "mission.yaml").write_text(short.read_text())
    assert main(["export", str(out), "--format", "json", "-o", str(tmp_path / "c.json")]) == 2
    assert "expected arrays of 241 samples" in capsys.readouterr().err


def test_the_converged_column_is_eq6_also_under_the_plateau_rule(default_run, tmp_path):
    """SPEC: trials.csv `converged` is whether eq. (6) held at that trial, its "<=" decided
    within the norm's float32 measurement resolution (so that rounding cannot decide it)."""
    from gcs_ilc.laws import norm_resolution

    main(["export", str(default_run), "--format", "csv", "-o", str(tmp_path)])
    with open(tmp_path / "trials.csv") as f:
        rows = list(csv.DictReader(f))
    norms = [float(r["error_norm"]) for r in rows]
    res = norm_resolution(RunFolder.open(default_run).mission)
    assert 0 < res < 1e-3
    eq6 = [False] + [
        b <= a + res and abs(b - a) / a < 1e-5 for a, b in zip(norms[:-1], norms[1:], strict=True)
    ]
    assert [r["converged"] == "1" for r in rows] == eq6
    assert RunFolder.open(default_run).mission.ilc.convergence == "plateau"
    assert any(t.law_updated for t in RunFolder.open(default_run).trials())


def test_a_malformed_connection_url_is_bad_input_before_anything_is_created(tmp_path, capsys):
    out = tmp_path / "r"
    assert main(["fly", str(DEFAULT), "--connect", "garbage:xyz", "--out", str(out)]) == 2
    assert "--connect: expected a mavutil URL" in capsys.readouterr().err
    assert (
        main(
            [
                "fly",
                str(DEFAULT),
                "--backend",
                "mavsdk",
                "--connect",
                "udpout:1.2.3.4:5",
                "--out",
                str(out),
            ]
        )
        == 2
    )
    assert "expected a MAVSDK URL" in capsys.readouterr().err
    assert not out.exists()


def test_an_unreadable_signing_key_is_bad_input_with_its_line(tmp_path, capsys):
    assert (
        main(["check", str(DEFAULT), "--set", f"vehicle.signing_key_file={tmp_path}/no.hex"]) == 2
    )
    err = capsys.readouterr().err
    assert err.startswith("--set:1: vehicle.signing_key_file: expected a readable file")


# --- words: --help, --version, grammar, follow-up commands ------------------------------------
def _subparsers():
    import argparse

    from gcs_ilc.cli import _parser

    p = _parser()
    sub = next(a for a in p._actions if isinstance(a, argparse._SubParsersAction))
    return p, sub.choices


def test_every_option_and_command_has_help():
    p, commands = _subparsers()
    assert "thin" not in p.description and "library" not in p.description
    assert "iterative learning control" in p.description
    for name, sp in commands.items():
        assert sp.description, name
        for action in sp._actions:
            assert action.help, f"{name} {action.option_strings or action.dest}"


def test_version(capsys):
    from importlib.metadata import version

    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    assert capsys.readouterr().out.strip() == f"gcs-ilc {version('gcs-ilc')}"


def test_one_trial_one_term_in_the_singular(tmp_path, capsys):
    out = tmp_path / "one"
    assert main(["simulate", str(DEFAULT), "--out", str(out), "--quiet", "--trials", "1"]) == 0
    text = capsys.readouterr().out
    assert "done: 1 trial learned from" in text and "(0 compensation terms" in text
    run = RunFolder.open(out)
    assert main(["resume", str(out), "--trials", "5", "--quiet"]) == 0
    text = capsys.readouterr().out
    assert "done: 5 trials learned from" in text and "(1 compensation term," in text
    assert RunFolder.open(out).committed_trials() == 5 and run.meta["status"] == "done"


def test_resume_extends_a_finished_campaign_only_when_asked(default_run, tmp_path, capsys):
    import shutil

    run_dir = tmp_path / "copy"
    shutil.copytree(default_run, run_dir)
    assert main(["resume", str(run_dir)]) == 0
    assert "campaign already done (14 trials learned from)" in capsys.readouterr().err
    assert main(["resume", str(run_dir), "--trials", "16", "--quiet"]) == 0
    run = RunFolder.open(run_dir)
    assert run.committed_trials() == 16 and run.meta["status"] == "done"
    assert run.meta["target_trials"] == 16


def test_follow_up_commands_are_shell_quoted(tmp_path, capsys):
    import shlex

    out = tmp_path / "a run; rm -rf x"
    assert main(["simulate", str(DEFAULT), "--out", str(out), "--quiet", "--trials", "1"]) == 0
    lines = capsys.readouterr().out.splitlines()
    export = next(ln for ln in lines if ln.strip().startswith("export:"))
    argv = shlex.split(export.split(":", 1)[1])
    assert argv == ["gcs-ilc", "export", str(out), "--format", "csv"]


# --- keeping the result: the learned command, and flying it without learning -------------------
def test_export_command_is_the_learned_command(default_run, tmp_path):
    path = tmp_path / "u.csv"
    assert main(["export", str(default_run), "--format", "command", "-o", str(path)]) == 0
    rows = list(csv.reader(path.read_text().splitlines()))
    assert rows[0] == ["time_s", "command_deg"] and len(rows) == 252
    run = RunFolder.open(default_run)
    u = np.array([float(r[1]) for r in rows[1:]])
    np.testing.assert_array_equal(u, run.mission.reference + run.load_state()[0].s)


def test_replay_refuses_a_command_outside_the_missions_safety_bounds(default_run, capsys):
    """The default mission's learned command peaks at 81 deg: the built-in 45 deg bound of a
    mission without a safety section refuses to replay it (exit 2, before any connection)."""
    rc = main(
        [
            "fly",
            "--replay",
            str(default_run),
            "--set",
            "safety.max_command_deviation_deg=45",
            "--set",
            "safety.max_learning_signal_deg=45",
            "--set",
            "safety.max_learning_rate_deg_s=180",
        ]
    )
    assert rc == 2
    err = capsys.readouterr().err.splitlines()
    assert err[0].endswith(
        "safety: expected the replayed command within |u - r| <= 45 deg, got 81.3 deg"
    )
    assert "rate <= 180 deg/s" in err[1]


def test_quick_start_is_two_commands_and_installs_what_ci_installs():
    """mavsdk is an extra; the Quick start and .ci/run install the same extras."""
    import re
    import tomllib

    readme = (ROOT / "README.md").read_text()
    quick = readme.split("## Quick start", 1)[1].split("```sh\n", 1)[1].split("```", 1)[0]
    commands = [ln for ln in quick.splitlines() if ln.strip()]
    assert len(commands) == 2
    spec = re.search(r"pip install -e '(\.\[[a-z,]+\])'", commands[0]).group(1)
    assert spec == ".[test,mavsdk]"
    assert f"pip install -q -e '{spec}'" in (ROOT / ".ci" / "run").read_text()
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert not any(d.startswith("mavsdk") for d in project["dependencies"])
    assert any(d.startswith("mavsdk") for d in project["optional-dependencies"]["mavsdk"])
