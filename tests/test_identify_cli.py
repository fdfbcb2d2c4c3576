"""``gcs-ilc identify`` on run folders, and ``model: identify`` / ``compensator: auto`` in a
simulated campaign (no sockets): the fit, the model block, --write, bad input, the run folder,
the report and resume."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from gcs_ilc.cli import main
from gcs_ilc.mission import FilterSpec, load_mission
from gcs_ilc.runs import AUTO_COMPENSATOR, IDENTIFIED_MODEL, RunFolder

ROOT = Path(__file__).resolve().parent.parent
SCENARIO2 = ROOT / "missions" / "paper_scenario2.yaml"
EQ20_NUM = np.array([0.0, 0.01241]) / 0.9829
EQ20_DEN = np.array([0.9829, -1.775, 0.8041]) / 0.9829
FRESH_NOISE = ["--set", "sitl.noise_std_deg=0.1", "--set", "sitl.noise_frozen=false"]


def _identify_mission(tmp_path: Path, compensator: str = "auto") -> Path:
    text = SCENARIO2.read_text()
    text = re.sub(r"model:.*?\n  num.*?\n  den.*?\n", "model: identify\n", text, flags=re.S)
    text = text.replace("compensator: {design: 1}", f"compensator: {compensator}")
    path = tmp_path / "scenario2-identify.yaml"
    path.write_text(text)
    return path


@pytest.fixture(scope="module")
def noisy_run(tmp_path_factory) -> Path:
    """Scenario 2 (L, Δ on eq. (21)), 3 trials, fresh 0.1 deg noise."""
    out = tmp_path_factory.mktemp("runs") / "s2"
    argv = ["simulate", str(SCENARIO2), "--out", str(out), "--trials", "3", "--quiet"]
    assert main(argv + FRESH_NOISE) == 0
    return out


@pytest.fixture
def few_refits(monkeypatch):
    """For the tests whose assertions do not read the residual bootstrap: 20 refits instead of
    200 (the bootstrap is most of a fit's cost; the tests that read its band keep 200)."""
    from gcs_ilc.core import identify as idf

    monkeypatch.setattr(idf, "BOOTSTRAP_REPLICATES", 20)


def _printed_model(text: str):
    num = re.search(r"^  num: \[(.*)\]$", text, re.M).group(1)
    den = re.search(r"^  den: \[(.*)\]$", text, re.M).group(1)
    return np.array(num.split(","), float), np.array(den.split(","), float)


def test_identify_prints_a_model_block_close_to_eq20(noisy_run, capsys):
    assert main(["identify", str(noisy_run)]) == 0
    out = capsys.readouterr().out
    assert "<- chosen" in out and "held-out fit:" in out
    assert "residuals: white" in out and "linear model: no sign of nonlinearity" in out
    assert re.search(r"^model: +# identified by gcs-ilc identify from s2 \(trials 0-2\)", out, re.M)
    num, den = _printed_model(out)
    np.testing.assert_allclose(num, EQ20_NUM, rtol=1e-2, atol=1e-12)
    np.testing.assert_allclose(den, EQ20_DEN, rtol=1e-2)
    assert "(na=2, nb=1, nk=1; orders held-out fit)" in out
    assert "residual bootstrap: 200 refits of orders (2, 1, 1)" in out
    assert "|ΔP/P̂| 90 %" in out and "5-95 % band of |P̂| and phase" in out


def test_identify_prints_the_same_band_for_the_same_run(noisy_run, capsys, few_refits):
    """The bootstrap's seed comes from the data: two runs of identify print the same."""
    outs = []
    for _ in range(2):
        assert main(["identify", str(noisy_run), "--trials", "0"]) == 0
        outs.append(capsys.readouterr().out)
    assert outs[0] == outs[1] and "residual bootstrap" in outs[0]


def test_identify_with_given_orders_and_trials(noisy_run, capsys, few_refits):
    assert main(["identify", str(noisy_run), "--trials", "0-1", "--orders", "1,1,1"]) == 0
    out = capsys.readouterr().out
    assert "orders given" in out and "order selection" not in out
    num, den = _printed_model(out)
    assert den.size == 2 and num.size == 2


def test_write_replaces_only_the_model_block(noisy_run, tmp_path, capsys, few_refits):
    target = tmp_path / "m.yaml"
    original = SCENARIO2.read_text()
    target.write_text(original)
    assert main(["identify", str(noisy_run), "--write", str(target)]) == 0
    printed = capsys.readouterr().out
    new = target.read_text()
    before, after = original.splitlines(), new.splitlines()
    changed = [i for i, (a, b) in enumerate(zip(before, after, strict=True)) if a != b]
    assert len(before) == len(after) and len(changed) == 3  # model:, num:, den:
    assert after[changed[0]].startswith("model:") and "identified by gcs-ilc identify" in new
    m = load_mission(target)
    num, den = _printed_model(printed)
    assert m.model == FilterSpec(tuple(num), tuple(den))
    assert m.sitl == load_mission(SCENARIO2).sitl and m.ilc == load_mission(SCENARIO2).ilc


@pytest.mark.parametrize(
    "args, message",
    [
        (["--orders", "2,1"], "--orders: expected na,nb,nk"),
        (["--orders", "2,0,1"], "--orders: expected na,nb,nk"),
        (["--trials", "0,x"], "--trials: expected trial numbers like 0,1,5-8"),
        (["--trials", "7"], "--trials: expected trials of this run (0-2), got [7]"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(noisy_run, capsys, args, message):
    assert main(["identify", str(noisy_run), *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0]


def test_not_a_run_folder_is_bad_input(tmp_path, capsys):
    assert main(["identify", str(tmp_path)]) == 2
    assert "not a gcs-ilc run folder" in capsys.readouterr().err


def test_write_into_a_broken_mission_is_bad_input(noisy_run, tmp_path, capsys, few_refits):
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: x\nsample_time_s: fast\n")
    assert main(["identify", str(noisy_run), "--write", str(bad)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err and all(line.startswith(f"{bad}:") for line in err)
    assert bad.read_text() == "name: x\nsample_time_s: fast\n"


@pytest.fixture(scope="module")
def identified_run(tmp_path_factory) -> Path:
    """Scenario 2 with model: identify and compensator: auto, 6 trials."""
    tmp = tmp_path_factory.mktemp("ident")
    out = tmp / "run"
    mission = _identify_mission(tmp)
    assert main(["simulate", str(mission), "--out", str(out), "--trials", "6", "--quiet"]) == 0
    return out


def test_model_identify_fits_from_trial0_and_designs_on_the_fit(identified_run):
    run = RunFolder.open(identified_run)
    doc = json.loads((identified_run / IDENTIFIED_MODEL).read_text())
    assert doc["data"] == ["0"] and doc["orders"] == [2, 1, 1] and doc["stable"]
    np.testing.assert_allclose(doc["den"], EQ20_DEN, rtol=2e-3)
    np.testing.assert_allclose(doc["num"], EQ20_NUM, rtol=5e-3, atol=1e-12)
    assert len(doc["covariance"]) == 3 and doc["held_out_fit_percent"] > 99
    # a linear vehicle: the residual tests pass, the band is the white-noise one
    assert doc["residual_tests"]["white_p"] >= 0.01 and doc["band_inflation"] == 1.0
    assert doc["linear_range"]["holds_everywhere"] is True
    assert any("no sign of nonlinearity" in line for line in doc["linearity_text"])
    # the run's mission is the resolved one; its mission.yaml keeps what the user wrote
    assert run.mission.model == FilterSpec(tuple(doc["num"]), tuple(doc["den"]))
    assert "identify" in (identified_run / "mission.yaml").read_text()
    auto = json.loads((identified_run / AUTO_COMPENSATOR).read_text())
    assert auto["kmn"] == [1, 0, 1]  # design 2 on a model this close to the plant
    # the residual bootstrap's band is in the run, and auto judged robustness on it
    boot = doc["bootstrap"]
    assert boot["replicates"] == 200 and len(boot["thetas"]) == 200 - boot["failed"]
    assert 0 < boot["radius_max"] < 0.01
    assert len(boot["band"]) == len(doc["frequency_response"])
    assert all(b["abs_lo"] <= b["abs_hi"] and b["radius"] > 0 for b in boot["band"])
    assert all("robust" in c for c in auto["candidates"])
    assert any("residual-bootstrap models" in line for line in auto["explanation"])
    assert run.mission.ilc.compensator.design == 2
    trials = run.trials()
    assert [t.trial for t in trials] == list(range(6)) and all(t.valid for t in trials)
    np.testing.assert_array_equal(trials[0].command_deg, trials[0].reference_deg)
    assert trials[0].extra.get("identification") is True


def test_design_on_the_fit_beats_the_papers_model(identified_run, tmp_path):
    """Same plant, same noise: design 2 on the identified model ends far below design 2 on
    eq. (21) after 6 trials."""
    paper = tmp_path / "paper"
    argv = ["simulate", str(SCENARIO2), "--out", str(paper), "--trials", "6", "--quiet"]
    assert main(argv + ["--set", "ilc.compensator.design=2"]) == 0
    ident_final = RunFolder.open(identified_run).trials()[-1].error_norm
    paper_final = RunFolder.open(paper).trials()[-1].error_norm
    assert ident_final < 0.5 * paper_final


def test_resume_reuses_the_identified_model(identified_run, tmp_path, capsys):
    """An interrupted identify campaign resumes with the same model (no refit) and flies
    exactly what an uninterrupted one flies."""
    mission = _identify_mission(tmp_path)
    part = tmp_path / "part"
    assert main(["simulate", str(mission), "--out", str(part), "--trials", "4", "--quiet"]) == 0
    before = (part / IDENTIFIED_MODEL).read_bytes()
    meta = json.loads((part / "run.json").read_text())
    meta.update(status="interrupted", target_trials=6)
    (part / "run.json").write_text(json.dumps(meta))
    assert main(["resume", str(part)]) == 0
    said = capsys.readouterr().out
    assert "not refitted" in said and "2σ band at most" in said
    assert "linear model: no sign of nonlinearity" in said
    assert (part / IDENTIFIED_MODEL).read_bytes() == before
    resumed = [t.error_norm for t in RunFolder.open(part).trials()]
    whole = [t.error_norm for t in RunFolder.open(identified_run).trials()]
    assert resumed == whole


def test_report_shows_the_identified_model_and_the_choice(identified_run, tmp_path, monkeypatch):
    """The report's identify sections (every figure is built, none rasterised: drawing the
    report's nine PNGs was 50 of this test's 55 s, and tests/test_report.py draws them)."""
    from gcs_ilc import plots

    monkeypatch.setattr(plots, "figure_png", lambda fig: b"\x89PNG\r\n\x1a\n")
    out = tmp_path / "r.html"
    assert main(["report", str(identified_run), "-o", str(out)]) == 0
    html = out.read_text()
    assert 'id="identified-model"' in html and 'id="auto-compensator"' in html
    assert 'id="fig-identified-bode"' in html and 'id="identified-bootstrap"' in html
    linearity = re.search(r'<pre id="identified-linearity">(.*?)</pre>', html, re.S).group(1)
    assert "residuals: white" in linearity and "no sign of nonlinearity" in linearity
    assert "&lt;- chosen" in html or "<- chosen" in html


def test_check_of_an_identify_mission_uses_the_stand_in_and_explains_auto(tmp_path, capsys):
    mission = _identify_mission(tmp_path)
    assert main(["check", str(mission)]) == 0
    out = capsys.readouterr().out
    assert "uses sitl.plant in its place" in out
    assert "compensator auto:" in out and "<- chosen" in out
    assert "excluded: rho(T)" in out  # some candidates' updates expand the error


def test_excitation_is_flown_within_safety_and_used(tmp_path, few_refits):
    text = _identify_mission(tmp_path, compensator="{design: 2}").read_text()
    text = text.replace(
        "model: identify", "model: {identify: {excitation: {amplitude_deg: 4, duration_s: 8}}}"
    )
    mission = tmp_path / "exc.yaml"
    mission.write_text(text)
    out = tmp_path / "run"
    argv = ["simulate", str(mission), "--out", str(out), "--trials", "2", "--quiet"]
    assert main(argv + FRESH_NOISE) == 0
    doc = json.loads((out / IDENTIFIED_MODEL).read_text())
    assert doc["data"] == ["excitation", "0"] and "last of 2 trials" in doc["held_out"]
    with np.load(out / "identification" / "excitation.npz") as z:
        x = z["command_deg"] - z["reference_deg"][0]
    assert x.size == 80 and np.max(np.abs(x)) == pytest.approx(4.0)
    assert not (out / AUTO_COMPENSATOR).exists()
    np.testing.assert_allclose(doc["den"], EQ20_DEN, rtol=1e-2)  # 0.1 deg noise


def test_excitation_beyond_safety_is_bad_input(tmp_path, capsys):
    text = (
        _identify_mission(tmp_path)
        .read_text()
        .replace("model: identify", "model: {identify: {excitation: {amplitude_deg: 400}}}")
    )
    mission = tmp_path / "exc.yaml"
    mission.write_text(text)
    assert main(["simulate", str(mission), "--out", str(tmp_path / "x"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1
    assert "model.identify.excitation.amplitude_deg: expected an amplitude within safety" in err[0]
    assert not (tmp_path / "x").exists()


def test_a_design_that_fails_its_check_on_the_fit_is_not_flown(tmp_path, capsys, few_refits):
    """Odd padding of the zero-phase Q makes the finite-trial map diverge (README): the
    campaign identifies, prints the failing check, learns nothing and stops with exit 1;
    the fit is kept, and resume refuses the same way."""
    mission = _identify_mission(tmp_path, compensator="{design: 2}")
    out = tmp_path / "run"
    # noise_robust (scenario 2's) would pick the edge rule itself: keep the diverging odd one
    odd = ["--set", "ilc.Q.lowpass.edge=odd", "--set", "ilc.noise_robust=false"]
    argv = ["simulate", str(mission), "--out", str(out), *odd]
    assert main(argv) == 1
    captured = capsys.readouterr()
    assert "DIVERGES on this trial length" in captured.out
    assert "fails its check; not learning" in captured.err
    assert (out / IDENTIFIED_MODEL).is_file()
    run = RunFolder.open(out)
    assert run.load_state() is None and run.meta["status"].startswith("stopped")
    assert main(["resume", str(out), "--quiet"]) == 1
    assert RunFolder.open(out).load_state() is None


def test_auto_on_a_given_model_is_chosen_once_and_kept(tmp_path, capsys):
    """compensator: auto with the mission's own P̂ (no identification): chosen at the start
    on that model alone, written to the run, shown by check, reused by the run folder."""
    out = tmp_path / "run"
    argv = ["simulate", str(SCENARIO2), "--out", str(out), "--trials", "2"]
    assert main(argv + ["--set", "ilc.compensator=auto"]) == 0
    printed = capsys.readouterr().out
    assert "over 1 plant(s) (the model alone: no uncertainty known)" in printed
    auto = json.loads((out / AUTO_COMPENSATOR).read_text())
    assert not (out / IDENTIFIED_MODEL).exists()
    run = RunFolder.open(out)
    assert run.mission.ilc.compensator.design == 2 and auto["kmn"] == [1, 0, 1]
    assert "compensator: auto" in (out / "mission.yaml").read_text()


def test_plot_writes_the_band_figure(noisy_run, tmp_path, capsys, few_refits):
    assert main(["identify", str(noisy_run), "--plot", str(tmp_path / "p")]) == 0
    png = tmp_path / "p" / "identified-bode.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20_000
    assert f"wrote {png}" in capsys.readouterr().out


@pytest.mark.parametrize(
    "text, expected",
    [
        (
            "name: a\nmodel: {num: [0, 1], den: [1, -0.5]}  # flow\nilc: x\n",
            "name: a\nBLOCK\nilc: x\n",
        ),
        (
            "name: a\n# about the model\nmodel:\n  num: [0, 1]   # b\n\n  den: [1, -0.5]\n"
            "\n# about ilc\nilc: x\n",
            "name: a\n# about the model\nBLOCK\n\n# about ilc\nilc: x\n",
        ),
        ("name: a\nmodel: identify\n", "name: a\nBLOCK\n"),
    ],
)
def test_replace_model_block_keeps_every_other_line(text, expected):
    from gcs_ilc.identification import replace_model_block

    assert replace_model_block(text, "BLOCK\n") == expected


def test_identify_uses_only_reported_samples_of_the_trials_asked_for(
    noisy_run, tmp_path, capsys, few_refits
):
    """A copy of the run whose trial 1 lost 50 samples and was marked invalid: by default only
    the valid trials 0 and 2 are fitted; asked for, trial 1's 201 reported samples count."""
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(noisy_run, copy)
    stem = copy / "trials" / "0001"
    with np.load(stem.with_suffix(".npz")) as z:
        arrays = {k: z[k].copy() for k in z.files}
    arrays["response_deg"][100:150] = np.nan
    np.savez(stem.with_suffix(".npz"), **arrays)
    summary = json.loads(stem.with_suffix(".json").read_text())
    summary.update(valid=False, reason="samples missing")
    stem.with_suffix(".json").write_text(json.dumps(summary))
    assert main(["identify", str(copy)]) == 0
    assert "data: 2 trial(s) (0, 2), 502 samples reported" in capsys.readouterr().out
    assert main(["identify", str(copy), "--trials", "0-2"]) == 0
    out = capsys.readouterr().out
    assert "data: 3 trial(s) (0-2), 703 samples reported" in out
    num, den = _printed_model(out)
    np.testing.assert_allclose(den, EQ20_DEN, rtol=1e-2)


def test_a_run_with_no_trial_yet_is_bad_input(tmp_path, capsys):
    out = tmp_path / "empty"
    RunFolder.create(out, load_mission(SCENARIO2), {"command": "simulate"})
    assert main(["identify", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"gcs-ilc: {out}: expected a valid trial to identify from, got none"]
