"""Plots of a run and of a design: what is drawn is the run's data, the files are PNGs of a
readable size, and the run folder is never touched.

The run folders come from ``tests/data/make_runs.py`` (``short.yaml``, 8 trials, noise-free,
model = plant): ``short-design1`` (Table 1's design 1, two law updates) and ``short-tilc``
(traditional ILC).
"""

from __future__ import annotations

import hashlib
import json
import shutil
import struct
from pathlib import Path

import numpy as np
import pytest

from gcs_ilc import plots
from gcs_ilc.checks import predicted_final_errors
from gcs_ilc.cli import main
from gcs_ilc.errors import RunFolderError
from gcs_ilc.laws import build_design
from gcs_ilc.mission import load_mission
from gcs_ilc.runs import RunFolder

DATA = Path(__file__).parent / "data"
RUN_D1 = DATA / "run-folders" / "short-design1"
RUN_TILC = DATA / "run-folders" / "short-tilc"
MISSIONS = Path(__file__).parent.parent / "missions"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def tree_hash(folder: Path) -> str:
    """One digest over every file's relative path and bytes (and the folder's listing)."""
    h = hashlib.sha256()
    for p in sorted(folder.rglob("*")):
        h.update(str(p.relative_to(folder)).encode())
        if p.is_file():
            h.update(p.read_bytes())
    return h.hexdigest()


def png_size(path: Path) -> tuple[int, int]:
    data = Path(path).read_bytes()
    assert data[:8] == PNG_MAGIC, f"{path} is not a PNG"
    width, height = struct.unpack(">II", data[16:24])
    return width, height


def db(resp):
    """Magnitude in dB as the Bode plots draw it (floored at 1e-15, -300 dB)."""
    return 20 * np.log10(np.maximum(np.abs(resp), 1e-15))


def line(ax, gid):
    found = [ln for ln in ax.get_lines() if ln.get_gid() == gid]
    assert found, f"no line with gid {gid!r}; have {[ln.get_gid() for ln in ax.get_lines()]}"
    return found


def trials_of(run_dir):
    return RunFolder.open(run_dir).trials()


@pytest.fixture(scope="module")
def hashes_before():
    return {p: tree_hash(p) for p in (RUN_D1, RUN_TILC)}


# --- Fig. 4 -------------------------------------------------------------------------------
def test_error_norm_figure_draws_the_runs_norms_updates_and_converged_trials():
    trials = trials_of(RUN_D1)
    fig = plots.make_error_norm_figure(RUN_D1)
    ax = fig.axes[0]
    (measured,) = line(ax, "measured")
    np.testing.assert_array_equal(measured.get_xdata(), [t.trial for t in trials])
    np.testing.assert_array_equal(measured.get_ydata(), [t.error_norm for t in trials])
    (conv,) = line(ax, "converged")
    assert list(conv.get_xdata()) == [t.trial for t in trials if t.converged] == [3, 6]
    updates = line(ax, "law-updates")
    assert sorted(ln.get_xdata()[0] for ln in updates) == [3.5, 6.5]
    assert "short-design1" in ax.get_title() and "design 1" in ax.get_title()
    assert "trial" in ax.get_xlabel() and "(deg)" in ax.get_ylabel()


def test_traditional_prediction_line_is_the_nominal_traditional_ilc():
    """On this run the plant is the nominal model and there is no noise, so the predicted
    traditional-ILC norms equal the measured norms of the traditional-ILC run, and its last
    trial sits on ||Γe_0||."""
    fig = plots.make_error_norm_figure(RUN_D1)
    ax = fig.axes[0]
    (pred,) = line(ax, "traditional-ilc-prediction")
    tilc = [t.error_norm for t in trials_of(RUN_TILC)]
    np.testing.assert_allclose(pred.get_ydata(), tilc, rtol=1e-6)
    (gamma,) = line(ax, "gamma-e0")
    mission = RunFolder.open(RUN_D1).mission
    expected = np.linalg.norm(predicted_final_errors(mission, build_design(mission))[1])
    assert gamma.get_ydata()[0] == pytest.approx(expected, rel=1e-12)
    assert tilc[-1] == pytest.approx(expected, rel=1e-5)


def test_invalid_trials_are_marked(tmp_path):
    run = tmp_path / "with-invalid"
    shutil.copytree(RUN_D1, run)
    summary = run / "trials" / "0002.json"
    doc = json.loads(summary.read_text())
    doc.update(valid=False, reason="link lost", error_norm=None)
    summary.write_text(json.dumps(doc))
    fig = plots.make_error_norm_figure(run)
    ax = fig.axes[0]
    (invalid,) = line(ax, "invalid")
    assert list(invalid.get_xdata()) == [2]
    (measured,) = line(ax, "measured")
    assert 2 not in list(measured.get_xdata())
    assert any("link lost" in t.get_text() for t in ax.texts)


def _all_invalid_copy(tmp_path) -> Path:
    run = tmp_path / "all-invalid"
    shutil.copytree(RUN_D1, run)
    for summary in (run / "trials").glob("*.json"):
        doc = json.loads(summary.read_text())
        doc.update(valid=False, reason="samples missing", error_norm=None)
        summary.write_text(json.dumps(doc))
    return run


def test_an_all_invalid_run_marks_its_trials_at_the_foot_on_whole_trial_ticks(tmp_path):
    """No trial has a norm: the markers sit at the bottom of the axes (axes coordinates), not
    at a made-up y = 1, and the trial axis ticks whole trials only."""
    fig = plots.make_error_norm_figure(_all_invalid_copy(tmp_path))
    ax = fig.axes[0]
    (invalid,) = line(ax, "invalid")
    assert list(invalid.get_xdata()) == list(range(8))
    assert invalid.get_transform() == ax.get_xaxis_transform()
    assert set(invalid.get_ydata()) == {0.04}
    ticks = ax.get_xticks()
    assert np.all(ticks == np.round(ticks))
    plots.figure_png(fig)  # draws


def test_rms_max_figure_draws_each_trials_rms_and_max_error():
    fig = plots.make_rms_max_figure(RUN_D1)
    ax = fig.axes[0]
    trials = trials_of(RUN_D1)
    (rms,) = line(ax, "rms")
    (mx,) = line(ax, "max")
    np.testing.assert_allclose(
        rms.get_ydata(), [np.linalg.norm(t.error_deg) / np.sqrt(t.error_deg.size) for t in trials]
    )
    np.testing.assert_array_equal(mx.get_ydata(), [np.max(np.abs(t.error_deg)) for t in trials])
    assert ax.get_ylabel() == "error (deg)"


def test_command_figure_shows_the_learned_command_against_the_safety_bounds():
    run = RunFolder.open(RUN_D1)
    m = run.mission
    s_next = run.load_state()[0].s
    fig = plots.make_command_figure(RUN_D1)
    ax_u, ax_s, ax_rate = fig.axes[:3]
    (u,) = line(ax_u, "command-learned")
    np.testing.assert_array_equal(u.get_ydata(), m.reference + s_next)
    (s_line,) = line(ax_s, "s-learned")
    np.testing.assert_array_equal(s_line.get_ydata(), s_next)
    bounds = sorted(b.get_ydata()[0] for b in line(ax_s, "bound-s"))
    assert bounds == [-m.safety.max_learning_signal_deg, m.safety.max_learning_signal_deg]
    (rate,) = line(ax_rate, "rate-learned")
    np.testing.assert_allclose(rate.get_ydata(), np.abs(np.diff(s_next)) / m.sample_time_s)
    (rb,) = line(ax_rate, "bound-rate")
    assert rb.get_ydata()[0] == m.safety.max_learning_rate_deg_s
    last = trials_of(RUN_D1)[-1]
    (u_last,) = line(ax_u, "command-last")
    np.testing.assert_array_equal(u_last.get_ydata(), last.command_deg)


def test_a_custom_compensator_title_has_one_pair_of_parentheses():
    m = load_mission(MISSIONS / "default.yaml", ["ilc.compensator={k: 1, m: 1, n: 2}"])
    label = build_design(m).label
    assert label == "custom Δ k=1, m=1, n=2"
    assert "design 2 (k=1, m=0, n=1)" == build_design(load_mission(MISSIONS / "default.yaml")).label


# --- Figs. 5 and 6 ------------------------------------------------------------------------
def test_selected_trials_are_first_converged_and_last():
    assert [t.trial for t in plots.selected_trials(trials_of(RUN_D1))] == [0, 3, 6, 7]


def test_tracking_figure_draws_reference_and_the_selected_responses():
    trials = trials_of(RUN_D1)
    fig = plots.make_tracking_figure(RUN_D1)
    ax = fig.axes[0]
    (ref,) = line(ax, "reference")
    np.testing.assert_array_equal(ref.get_ydata(), RunFolder.open(RUN_D1).mission.reference)
    for k in (0, 3, 6, 7):
        (ln,) = line(ax, f"response-{k}")
        np.testing.assert_array_equal(ln.get_xdata(), trials[k].time_s)
        np.testing.assert_array_equal(ln.get_ydata(), trials[k].response_deg)
    assert ax.get_xlabel() == "time (s)" and "(deg)" in ax.get_ylabel()


def test_error_figure_draws_the_selected_errors():
    trials = trials_of(RUN_D1)
    ax = plots.make_error_figure(RUN_D1).axes[0]
    gids = [ln.get_gid() for ln in ax.get_lines() if (ln.get_gid() or "").startswith("error-")]
    assert gids == ["error-0", "error-3", "error-6", "error-7"]
    for k in (0, 3, 6, 7):
        (ln,) = line(ax, f"error-{k}")
        np.testing.assert_array_equal(ln.get_ydata(), trials[k].error_deg)


# --- the spectrum -------------------------------------------------------------------------
def test_amplitude_spectrum_recovers_a_sine():
    ts, n = 0.1, 200
    t = np.arange(n) * ts
    f, a = plots.amplitude_spectrum(3.0 * np.sin(2 * np.pi * 1.0 * t) + 0.5, ts)
    assert f[-1] == pytest.approx(5.0)
    assert a[np.argmin(abs(f - 1.0))] == pytest.approx(3.0)
    assert a[0] == pytest.approx(0.5)


def test_spectrum_figure_shows_converged_trials_against_q_cutoff():
    trials = trials_of(RUN_D1)
    fig = plots.make_spectrum_figure(RUN_D1)
    ax = fig.axes[0]
    (cut,) = line(ax, "q-cutoff")
    assert cut.get_xdata()[0] == pytest.approx(0.6)
    for k in (3, 6):
        (ln,) = line(ax, f"spectrum-{k}")
        f, a = plots.amplitude_spectrum(trials[k].error_deg, 0.1)
        np.testing.assert_allclose(ln.get_ydata(), a[1:])
        np.testing.assert_allclose(ln.get_xdata(), f[1:])
    (absq,) = line(fig.axes[1], "abs-Q")
    assert absq.get_ydata()[0] == pytest.approx(1.0)
    assert ax.get_xlabel() == "frequency (Hz)"


def test_q_cutoff_of_an_explicit_q_is_its_minus_3_db_frequency():
    """Q = 0.2 / (1 - 0.8 z^-1): |Q|^2 = 1/2 at cos(w) = 0.975, f = w / (2π Ts)."""
    m = load_mission(DATA / "short.yaml", ["ilc.Q={num: [0.2], den: [1, -0.8]}"])
    expected = np.arccos(0.975) / (2 * np.pi * 0.1)
    assert plots.q_cutoff_hz(m) == pytest.approx(expected, rel=1e-4)


# --- several runs -------------------------------------------------------------------------
def test_overlay_has_one_line_per_run_with_its_name():
    fig = plots.make_overlay_figure([RUN_D1, RUN_TILC])
    ax = fig.axes[0]
    for run in (RUN_D1, RUN_TILC):
        (ln,) = line(ax, f"run-{run.name}")
        np.testing.assert_array_equal(ln.get_ydata(), [t.error_norm for t in trials_of(run)])
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert any("short-design1" in s and "design 1" in s for s in labels)
    assert any("short-tilc" in s and "traditional ILC" in s for s in labels)


def _cjk_copy(folder: Path) -> Path:
    """A copy of the traditional-ILC run (same folder name) whose mission is named in CJK."""
    run = folder / RUN_TILC.name
    shutil.copytree(RUN_TILC, run)
    mission = run / "mission.yaml"
    mission.write_text(mission.read_text().replace("name: short", "name: vol 試験"))
    return run


@pytest.fixture(scope="module")
def cli_plotted(tmp_path_factory, hashes_before):
    """``gcs-ilc plot RUN_D1 TILC -o DIR`` (in-process) once: 13 figures, the most costly thing
    in this file, shared by the tests that read them. TILC is a copy of RUN_TILC whose mission
    is named in CJK, so the same drawing also shows that glyphs the font lacks never warn (the
    suite turns warnings into errors). Returns (exit code, printed, DIR, the TILC copy, its
    tree hash before, the figures drawn by (run name, figure name))."""
    import contextlib
    import io

    tmp = tmp_path_factory.mktemp("cli-plot")
    tilc = _cjk_copy(tmp / "runs")
    tilc_before = tree_hash(tilc)
    out = tmp / "figs"
    drawn = {}
    render = plots._render

    def keep(fig, target):
        render(fig, target)
        drawn[(Path(target).parent.name, Path(target).stem)] = fig

    buf = io.StringIO()
    with pytest.MonkeyPatch.context() as mp, contextlib.redirect_stdout(buf):
        mp.setattr(plots, "_render", keep)
        code = main(["plot", str(RUN_D1), str(tilc), "-o", str(out)])
    return code, buf.getvalue(), out, tilc, tilc_before, drawn


def test_plot_runs_writes_pngs_of_readable_size_and_leaves_runs_alone(cli_plotted, hashes_before):
    code, printed, out, tilc, tilc_before, _ = cli_plotted
    assert code == 0
    paths = [Path(p) for p in printed.split()]  # what plots.plot_runs returned, one per line
    expected = {out / r.name / f"{s}.png" for r in (RUN_D1, tilc) for s in plots.RUN_FIGURES}
    expected.add(out / "error-norms-overlay.png")
    assert set(paths) == expected and len(paths) == len(expected)
    for p in paths:
        w, h = png_size(p)
        assert (w, h) == ((800, 720) if p.stem == "command" else (800, 480)), p
        assert p.stat().st_size > 10_000  # not blank
    assert tree_hash(RUN_D1) == hashes_before[RUN_D1] and tree_hash(tilc) == tilc_before


def test_glyphs_the_font_lacks_never_warn(cli_plotted):
    """The CJK-named run of ``cli_plotted``: every figure was drawn (no 'Glyph ... missing from
    font' warning, which the suite would have raised in the fixture) and says '?' where the
    font has no glyph. The title is read off the error-norm figure plot_runs drew."""
    _, _, out, tilc, _, drawn = cli_plotted
    mine = sorted(name for run, name in drawn if run == tilc.name)
    assert mine == sorted(plots.RUN_FIGURES)
    assert all(png_size(out / tilc.name / f"{name}.png") for name in mine)  # really drawn
    assert "vol ??" in drawn[(tilc.name, "error-norms")].axes[0].get_title()


def test_plot_runs_default_output_is_plots_in_the_working_directory(tmp_path, monkeypatch):
    """Where the files go (their pixels: ``cli_plotted`` above): each figure is built, and
    written as a bare PNG signature."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(plots, "_render", lambda fig, path: Path(path).write_bytes(PNG_MAGIC))
    paths = plots.plot_runs([RUN_TILC])
    assert sorted(p.name for p in paths) == sorted(f"{s}.png" for s in plots.RUN_FIGURES)
    assert all(p.parent == Path("plots") / "short-tilc" for p in paths)
    assert all(p.is_file() for p in paths)


def test_output_inside_a_run_folder_is_refused(tmp_path):
    run = tmp_path / "run"
    shutil.copytree(RUN_TILC, run)
    before = tree_hash(run)
    with pytest.raises(RunFolderError, match="outside the run folder"):
        plots.plot_runs([run], run / "plots")
    assert tree_hash(run) == before


def test_cli_plot(cli_plotted, hashes_before):
    code, printed, *_ = cli_plotted
    assert code == 0
    printed = printed.split()
    assert len(printed) == 2 * len(plots.RUN_FIGURES) + 1  # two runs and their overlay
    assert all(Path(p).is_file() for p in printed)
    assert tree_hash(RUN_D1) == hashes_before[RUN_D1]


# --- Bode plots (Figs. 2 and 7) -----------------------------------------------------------
def test_bode_pql_draws_the_designs_frequency_responses():
    m = load_mission(MISSIONS / "paper_scenario2.yaml")
    d = build_design(m)
    fig = plots.make_bode_pql_figure(m)
    ax_mag, ax_ph = fig.axes
    for gid, filt in (("model", d.model), ("plant", d.plant), ("Q", d.Q), ("L", d.L)):
        (ln,) = line(ax_mag, f"mag-{gid}")
        f = ln.get_xdata()
        resp = filt.freqresp_hz(f, m.sample_time_s)
        np.testing.assert_allclose(ln.get_ydata(), db(resp), atol=1e-9)
        line(ax_ph, f"phase-{gid}")
    assert f[-1] == pytest.approx(5.0)  # up to Nyquist
    assert ax_ph.get_xlabel() == "frequency (Hz)"
    assert "(dB)" in ax_mag.get_ylabel() and "(deg)" in ax_ph.get_ylabel()


def test_bode_pql_has_no_plant_line_where_plant_is_the_model():
    ax_mag = plots.make_bode_pql_figure(load_mission(MISSIONS / "paper_scenario1.yaml")).axes[0]
    assert not [ln for ln in ax_mag.get_lines() if ln.get_gid() == "mag-plant"]


def test_bode_operators_have_lambda_gamma_and_table1_omegas_with_the_band_shaded():
    from gcs_ilc.core import design as dz

    m = load_mission(DATA / "short.yaml", ["ilc.L.gain=0.8"])  # Λ, Ω non-zero
    d = build_design(m)
    fig = plots.make_bode_operators_figure(m)
    ax_mag = fig.axes[0]
    (lam,) = line(ax_mag, "mag-Lambda")
    f = lam.get_xdata()
    w = 2 * np.pi * f * m.sample_time_s
    np.testing.assert_allclose(lam.get_ydata(), db(dz.lambda_op(d.model, d.Q, d.L).freqresp(w)))
    (gam,) = line(ax_mag, "mag-Gamma")
    np.testing.assert_allclose(gam.get_ydata(), db(dz.gamma_freqresp(d.model, d.Q, d.L, w)))
    for k in (2, 3, 4):
        (om,) = line(ax_mag, f"mag-Omega-design-{k}")
        resp = dz.omega(d.model, d.Q, d.L, *dz.TABLE1[k]).freqresp(w)
        np.testing.assert_allclose(om.get_ydata(), db(resp))
    spans = [p for p in ax_mag.patches]
    assert spans and max(p.get_x() + p.get_width() for p in spans) == pytest.approx(1.0)


def test_bode_operators_mark_the_missions_own_compensator():
    m = load_mission(MISSIONS / "paper_scenario1.yaml", ["ilc.compensator.design=3"])
    ax_mag = plots.make_bode_operators_figure(m).axes[0]
    (mine,) = line(ax_mag, "mag-Omega-mission")
    assert "design 3" in mine.get_label() and "this mission" in mine.get_label()
    assert not [ln for ln in ax_mag.get_lines() if ln.get_gid() == "mag-Omega-design-3"]


def test_design_bode_plots_and_check_plot(tmp_path, capsys):
    """``check --plot DIR`` writes design_bode_plots' two figures (its only caller) and says so."""
    code = main(["check", str(MISSIONS / "paper_scenario1.yaml"), "--plot", str(tmp_path / "b")])
    assert code == 0
    paths = [tmp_path / "b" / "bode-P-Q-L.png", tmp_path / "b" / "bode-Lambda-Gamma-Omega.png"]
    out = capsys.readouterr().out
    assert [ln for ln in out.splitlines() if ln.startswith("wrote ")] == [
        f"wrote {p}" for p in paths
    ]
    for p in paths:
        assert png_size(p) == (800, 640)
