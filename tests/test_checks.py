"""``gcs-ilc check`` tells the truth: exit 1 whenever a predicted final error grows, on the
nominal model and on sitl.plant; exit 0 on every shipped mission."""

from __future__ import annotations

from pathlib import Path

import pytest

from gcs_ilc.checks import growth_failures, run_checks, stagnation_warnings
from gcs_ilc.cli import main
from gcs_ilc.laws import build_design
from gcs_ilc.mission import load_mission

ROOT = Path(__file__).resolve().parent.parent
MISSIONS = sorted((ROOT / "missions").glob("*.yaml"))
SCENARIO1 = ROOT / "missions" / "paper_scenario1.yaml"
SCENARIO2 = ROOT / "missions" / "paper_scenario2.yaml"

# 2nd-order heading loop (1.5 rad/s, zeta 0.7) sampled by ZOH at 1 kHz: sampling zero at -0.9993
FAST = """\
name: fast
sample_time_s: 0.001
reference: {waypoints: [[0, 0], [0.5, 10], [1.0, 10], [1.5, 0]]}
model: {num: [0.0, 1.1242127e-06, 1.1234260e-06], den: [1.0, -1.99789996, 0.99790220]}
ilc:
  Q: {lowpass: {cutoff_hz: 2.0, order: 2, zero_phase: true, edge: even}}
  L: {inverse_of: model, method: METHOD}
  compensator: none
  convergence: plateau
"""


# The same vehicle at Ts = 0.01 s: eq. (20)'s poles as a continuous 2nd-order loop (DC gain
# 1.034), sampled by ZOH at 0.01 s (sampling zero at -0.9933; at 0.1 s this gives e_0 = 115.7
# on the default reference, eq. (20) itself 115.68)
TEN_MS = """\
name: ten-ms
sample_time_s: 0.01
reference: {waypoints: [[0, 0], [5, 30], [10, 30], [15, -20], [25, 0]]}
model: {num: [0.0, 6.929216513e-05, 6.882995488e-05], den: [1.0, -1.9799882948, 0.9801218536]}
ilc:
  Q: {lowpass: {cutoff_hz: 0.6, order: 2, zero_phase: true}}
  L: {inverse_of: model, method: METHOD}
  compensator: {design: 2}
  convergence: plateau
"""


@pytest.fixture(scope="module")
def shipped_check():
    """``gcs-ilc check MISSION`` of a shipped mission, run once per mission and module: its exit
    status and what it printed, for the tests that only read them (each test asks for the
    missions it reads, so a worker runs only those)."""
    import contextlib
    import io

    done: dict[Path, tuple[int, str]] = {}

    def check(mission: Path) -> tuple[int, str]:
        if mission not in done:
            buf = io.StringIO()
            with contextlib.redirect_stdout(buf):
                code = main(["check", str(mission)])
            done[mission] = (code, buf.getvalue())
        return done[mission]

    return check


@pytest.mark.parametrize("mission", MISSIONS, ids=lambda p: p.stem)
def test_shipped_missions_pass(mission, shipped_check):
    code, out = shipped_check(mission)
    assert code == 0
    assert "FAIL" not in out and "result: ok" in out


def test_design4_with_even_edges_predicted_worse_fails(capsys):
    """Design 4 with `edge: even` predicts e_b > e_a on the finite trial: exit 1."""
    args = ["check", str(SCENARIO1), "--set", "ilc.compensator.design=4"]
    assert main(args + ["--set", "ilc.Q.lowpass.edge=even"]) == 1
    out = capsys.readouterr().out
    assert "FAIL: predicted ||e_b||" in out and "is not below ||e_a||" in out
    assert "result: FAIL" in out
    assert main(args) == 0  # the same design with the hold rule improves


def test_eq12_213_is_bounded_and_passes(capsys):
    """(k, m, n) = (2, 1, 3) with the exact inverse: 4.71 -> 3.95 -> 3.91, not 6.5e5."""
    rep = run_checks(load_mission(SCENARIO1, ["ilc.compensator={k: 2, m: 1, n: 3}"]))
    assert rep.ok
    assert [round(v, 2) for v in rep.predicted_norms[1:]] == [4.71, 3.95, 3.91]


def test_the_plant_is_judged_too(capsys):
    """Scenario 2: the nominal map has ρ = 0.084, the true plant's map 0.276; a vehicle stronger
    as strong as its model (3.2x) diverges although the nominal checks pass."""
    rep = run_checks(load_mission(SCENARIO2, ["ilc.noise_robust=false"]))  # the hold edge rule
    assert rep.finite.spectral_radius == pytest.approx(0.0839, abs=1e-4)
    assert rep.finite_plant.spectral_radius == pytest.approx(0.2764, abs=1e-4)
    assert rep.predicted_plant_norms[0] > rep.predicted_plant_norms[1]
    strong = ["sitl.plant.num=[0, 0.04]", "ilc.compensator=none"]
    assert main(["check", str(SCENARIO2), "--set", strong[0], "--set", strong[1]]) == 1
    out = capsys.readouterr().out
    assert "finite trial on sitl.plant" in out and "DIVERGES" in out
    assert "finite trial (N = 251)" in out and "converges" in out  # nominal: fine


@pytest.mark.parametrize(("method", "code"), [("exact", 1), ("auto", 0)])
def test_inverting_a_sampling_zero_is_predicted_worse(method, code, tmp_path, capsys):
    """At Ts = 0.001 s the exact inverse cancels the sampling zero at -0.9993: traditional ILC
    is predicted to end above e_0 and check says so; auto leaves that zero alone."""
    path = tmp_path / "fast.yaml"
    path.write_text(FAST.replace("METHOD", method))
    assert main(["check", str(path)]) == code
    out = capsys.readouterr().out
    assert ("FAIL: predicted ||e_a||" in out) is (code == 1)


def test_noise_robust_picks_the_quietest_edge_rule(shipped_check):
    """Scenario 2 ships noise_robust: the zero edge rule has the smallest noise gain (0.32, the
    LTI value) against hold's 0.83, and check says which rule it chose and why."""
    code, out = shipped_check(SCENARIO2)
    assert code == 0
    assert "noise_robust: Q edge rule zero" in out and "hold 0.83" in out


def test_growth_failures_ignore_the_numerical_floor():
    assert growth_failures([100.0, 4.0, 1e-13, 2e-13], "m") == []
    assert len(growth_failures([100.0, 4.0, 4.0 * (1 + 1e-6)], "m")) == 1
    # equal to rounding: a Δ term that gains nothing, said, but not growth
    assert growth_failures([100.0, 4.0, 4.0 * (1 + 1e-14)], "m") == []
    assert len(stagnation_warnings([100.0, 4.0, 4.0 * (1 + 1e-14)], "m")) == 1
    assert stagnation_warnings([100.0, 4.0, 1e-13, 1e-13], "m") == []
    assert len(growth_failures([100.0, 120.0, 3.0, 5.0], "m")) == 2


@pytest.mark.parametrize("method", ["exact", "auto"])
def test_a_ten_ms_sample_time_with_the_exact_inverse_is_predicted_worse(method, tmp_path, capsys):
    """Ts = 0.01 s, exact inverse of the sampling zero at -0.9933: e_a = 493 > e_0 = 366, exit 1;
    auto leaves the zero to ZPETC and improves (366 -> 128 -> 53)."""
    path = tmp_path / "ten_ms.yaml"
    path.write_text(TEN_MS.replace("METHOD", method))
    rep = run_checks(load_mission(path))
    assert rep.predicted_norms[0] == pytest.approx(366.43, abs=0.01)
    if method == "exact":
        assert rep.predicted_norms[1] == pytest.approx(493.18, abs=0.01)
        assert not rep.ok and "predicted ||e_a|| = 493.18" in rep.failures[0]
    else:
        assert rep.ok and rep.predicted_norms[0] > rep.predicted_norms[1] > rep.predicted_norms[2]


def test_a_written_edge_rule_wins_over_noise_robust(capsys):
    """Scenario 2 ships noise_robust with edge: auto (zero chosen); a written hold is kept."""
    written = load_mission(SCENARIO2, ["ilc.Q.lowpass.edge=hold"])
    d = build_design(written)
    assert d.Q.edge == "hold" and written.ilc.noise_robust
    assert any("Q edge rule hold as written" in note for note in d.notes)
    assert build_design(load_mission(SCENARIO2)).Q.edge == "zero"
    assert build_design(load_mission(SCENARIO2, ["ilc.noise_robust=false"])).Q.edge == "hold"
    assert main(["check", str(SCENARIO2), "--set", "ilc.Q.lowpass.edge=hold"]) == 0
    assert "Q edge rule hold as written" in capsys.readouterr().out


def test_the_edge_rule_is_judged_once_for_every_compensator_of_one_model(monkeypatch):
    """Choosing a compensator builds a design per candidate; the noise-robust edge rule depends
    on P̂, L, Q and N only, so it is judged once, and a design with another model is judged
    anew (the cache never hands one model's edge rule to another)."""
    from gcs_ilc.core import design as core_design
    from gcs_ilc.laws import _quietest_edge

    _quietest_edge.cache_clear()
    calls = []
    real = core_design.finite_trial_check
    monkeypatch.setattr(
        core_design, "finite_trial_check", lambda *a, **k: calls.append(1) or real(*a, **k)
    )
    first = build_design(load_mission(SCENARIO2))
    judged = len(calls)
    assert judged == 4  # the four edge rules
    for number in (1, 2, 3, 4):
        other = build_design(load_mission(SCENARIO2, [f"ilc.compensator={{design: {number}}}"]))
        assert other.notes == first.notes and other.Q is first.Q
    assert len(calls) == judged
    slower = build_design(load_mission(SCENARIO2, ["model.den=[1.0, -0.9]"]))
    assert len(calls) == 2 * judged and slower.notes != first.notes


def test_check_prints_whether_learning_is_monotone(capsys):
    """The default mission: ||M||_2 = 0.0943 < 1, monotone; scipy's odd padding: 2.45, not."""
    assert main(["check", str(ROOT / "missions" / "default.yaml")]) == 0
    out = capsys.readouterr().out
    assert "    monotone: yes (2-norm 0.0943 < 1): every trial brings the learned signal" in out
    assert main(["check", str(ROOT / "missions" / "default.yaml"), "--set", ODD]) == 1
    out = capsys.readouterr().out
    assert "monotone: no (2-norm 2.4501 >= 1)" in out and "here it diverges" in out


ODD = "ilc.Q.lowpass.edge=odd"


@pytest.mark.parametrize(
    ("rho", "norm", "upper", "says"),
    [
        (0.27, 0.3278, 0.3279, "monotone: yes (2-norm 0.3278 (at most 0.3279) < 1)"),
        (0.5, 1.2, 1.2, "monotone: no (2-norm 1.2000 >= 1): the learned signal can move away"),
        (0.5, 0.4, float("nan"), "monotone: unknown (the 2-norm has no upper value here"),
    ],
)
def test_monotone_line_says_what_the_upper_value_decides(rho, norm, upper, says):
    from gcs_ilc.checks import monotone_line
    from gcs_ilc.core.design import FiniteTrialCheck

    line = monotone_line(FiniteTrialCheck(500, rho, norm, norm_2_upper=upper))
    assert line.startswith(says)
    assert "diverges" not in line  # every one of these converges (ρ < 1)
