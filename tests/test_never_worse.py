"""No update leaves the vehicle worse: the sharp-waypoint case of the guard, simulated (no
sockets), with the default (conservative) safety bounds."""

from __future__ import annotations

import csv

import numpy as np
import pytest

from gcs_ilc.cli import main
from gcs_ilc.runs import RunFolder

SHARP = """\
name: sharp
sample_time_s: 0.1
reference:
  waypoints: [[0, 170], [5, 195], [10, 160], [15, 185], [20, 170], [30, 170]]
model: {num: [0, 0.01241], den: [0.9829, -1.775, 0.8041]}
ilc:
  Q: {lowpass: {cutoff_hz: 0.6, order: 2, zero_phase: true}}
  L: {inverse_of: model}
  compensator: {design: 2}
  convergence: plateau
  trials: 14
"""


@pytest.fixture(scope="module")
def sharp_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("sharp")
    (d / "sharp.yaml").write_text(SHARP)
    assert main(["simulate", str(d / "sharp.yaml"), "--out", str(d / "run"), "--quiet"]) == 0
    return RunFolder.open(d / "run")


def test_sharp_waypoints_never_above_the_converged_error(sharp_run):
    """170 -> 195 -> 160 -> 185 -> 170 deg, design 2, safety defaults (45 deg, 180 deg/s):
    traditional ILC converges to 3.41; the exact inverse's Δ{e_a} would need 92 deg per
    sample, so the term is added at the largest gain the rate bound allows (not rate-clamped
    into a 26-deg error as before); no trial after trial 3 is above 3.41, the last is below."""
    trials = sharp_run.trials()
    assert sharp_run.mission.safety.max_learning_rate_deg_s == 180.0  # the defaults
    converged = next(t for t in trials if t.law_updated)
    assert converged.error_norm == pytest.approx(3.41, abs=0.01)
    after = [t.error_norm for t in trials if t.trial > converged.trial]
    assert max(after) <= converged.error_norm * (1 + 1e-6)
    assert after[-1] < 0.8 * converged.error_norm
    assert any("shrunk to gain" in n for n in converged.notes)
    assert not any("learning signal clamped" in n and "term" in n for t in trials for n in t.notes)


def test_the_decision_is_on_disk_with_the_trial(sharp_run, tmp_path):
    """The shrink is in the trial's own record (trials/NNNN.json notes) and the law_terms
    column of trials.csv shows the term from the next trial on."""
    rec = sharp_run.load_trial(3)
    assert any("shrunk to gain" in n for n in rec.notes)
    main(["export", str(sharp_run.path), "--format", "csv", "-o", str(tmp_path)])
    with open(tmp_path / "trials.csv") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["law_terms"]) for r in rows][:5] == [0, 0, 0, 0, 1]


NOISY = ["--set", "ilc.noise_robust=true", "--set", "sitl.noise_std_deg=0.02"]


@pytest.fixture(scope="module")
def noisy_full_run(tmp_path_factory):
    """The sharp-waypoint campaign with noise_robust and fresh noise, uninterrupted (read only)."""
    d = tmp_path_factory.mktemp("sharp-noisy")
    (d / "sharp.yaml").write_text(SHARP)
    assert (
        main(["simulate", str(d / "sharp.yaml"), "--out", str(d / "full"), "--quiet", *NOISY]) == 0
    )
    return d / "full"


@pytest.mark.parametrize("stop_after", [4, 5])
def test_resume_keeps_the_guard_and_averaging_state(tmp_path, stop_after, noisy_full_run):
    """Interrupted right after the term was added (4) or after the judged trial (5), then
    resumed: the sharp-waypoint campaign with noise_robust and fresh noise is bit-for-bit the
    uninterrupted one (term gains, the pending judgement, the errors being averaged)."""
    (tmp_path / "sharp.yaml").write_text(SHARP)
    part = tmp_path / "part"
    m = str(tmp_path / "sharp.yaml")
    args = ["simulate", m, "--out", str(part), "--quiet", "--trials", str(stop_after), *NOISY]
    assert main(args) == 0
    run = RunFolder.open(part)
    run.meta["target_trials"] = 14
    run.set_status("interrupted")
    assert main(["resume", str(part), "--quiet"]) == 0
    a, _ = RunFolder.open(noisy_full_run).load_state()
    b, _ = RunFolder.open(part).load_state()
    np.testing.assert_array_equal(a.s, b.s)
    assert a.norms == b.norms and a.law_terms == b.law_terms and a.term_gains == b.term_gains
    assert a.n_terms >= 1


def test_two_runs_decide_alike(tmp_path):
    """The same noisy mission simulated twice: identical norms and decisions."""
    (tmp_path / "sharp.yaml").write_text(SHARP)
    extra = ["--set", "ilc.noise_robust=true", "--set", "sitl.noise_std_deg=0.05"]
    runs = []
    for name in ("a", "b"):
        assert (
            main(
                [
                    "simulate",
                    str(tmp_path / "sharp.yaml"),
                    "--out",
                    str(tmp_path / name),
                    "--quiet",
                    *extra,
                ]
            )
            == 0
        )
        runs.append(RunFolder.open(tmp_path / name).trials())
    a, b = runs
    assert [t.error_norm for t in a] == [t.error_norm for t in b]
    assert [(t.converged, t.law_updated, t.notes) for t in a] == [
        (t.converged, t.law_updated, t.notes) for t in b
    ]


def _final_norm(tmp_path, name, *sets):
    args = ["simulate", "missions/default.yaml", "--out", str(tmp_path / name), "--quiet"]
    for s in sets:
        args += ["--set", s]
    assert main(args) == 0
    return [t.error_norm for t in RunFolder.open(tmp_path / name).trials()]


FRESH_002 = [
    "sitl.noise_std_deg=0.02",
    "sitl.noise_frozen=false",
    "sitl.seed=15",
    "ilc.trials=20",
    "ilc.convergence=plateau",
]


def test_plateau_design2_no_longer_ends_above_traditional_ilc(tmp_path, monkeypatch):
    """docs/noise-floor.md's one 0.02-deg plateau seed where design 2 ended above traditional
    ILC (default mission, seed 15: 10.30 x the noise floor against 9.19): its second term was
    built from one trial whose error was noise only (the first term had removed the bias).
    Judged for its noise, that term goes in at a lower gain and design 2 ends at 8.75."""
    root = __import__("pathlib").Path(__file__).resolve().parent.parent
    monkeypatch.chdir(root)
    floor = 0.02 * np.sqrt(251)
    trad = _final_norm(tmp_path, "trad", *FRESH_002, "ilc.compensator=none")
    d2 = _final_norm(tmp_path, "d2", *FRESH_002)
    assert trad[-1] / floor == pytest.approx(9.19, abs=0.01)
    assert d2[-1] / floor == pytest.approx(8.75, abs=0.01)


def test_traditional_ilc_under_noise_robust_keeps_the_zero_edge_rules_bias():
    """Why traditional ILC ends at 17.3 x the 0.02-deg noise floor under noise_robust and at
    14.4 under plateau: the edge rule is chosen by noise gain (zero: 0.32, hold: 0.95), and
    the zero rule's converged error on the default mission is 5.49 deg against hold's 4.71
    (17.3 and 14.9 x 0.02 sqrt(251)); nothing removes that bias in traditional ILC. Noise does
    not enter: these are the noise-free fixed points."""
    from gcs_ilc.core import design
    from gcs_ilc.laws import build_design, initial_error
    from gcs_ilc.mission import load_mission

    root = __import__("pathlib").Path(__file__).resolve().parent.parent
    m = load_mission(root / "missions" / "default.yaml", ["ilc.compensator=none"])
    d = build_design(m)
    e0 = initial_error(m, d)
    bias = {}
    for edge in ("hold", "zero"):
        Q = design.butterworth_q(0.6, 2, 0.1, True, edge)
        bias[edge] = np.linalg.norm(
            design.fixed_point_errors(d.model, d.model, Q, d.L, None, e0)[1]
        )
    assert bias["hold"] == pytest.approx(4.7148, abs=1e-4)
    assert bias["zero"] == pytest.approx(5.4863, abs=1e-4)
    robust = build_design(
        load_mission(
            root / "missions" / "default.yaml", ["ilc.compensator=none", "ilc.noise_robust=true"]
        )
    )
    assert robust.Q.edge == "zero"
