"""``gcs-ilc report``: one self-contained HTML file of a run.

The file holds the mission (YAML), the per-trial table, the run's figures and the design's Bode
plots as base64 PNG data URIs, the ``check`` results for the mission's design and, for a
simulated or SITL run, the measured final errors next to the predicted ones. No script, no
network, no server: it opens from disk in any browser. The run folder is only read; the report
goes to ``<run_dir>.report.html`` beside the run folder unless a path is given.
"""

from __future__ import annotations

import base64
import html
import math
from pathlib import Path

import numpy as np

from gcs_ilc import plots
from gcs_ilc.checks import CheckReport, format_report, run_checks
from gcs_ilc.errors import RunFolderError
from gcs_ilc.mission import mission_to_yaml
from gcs_ilc.runs import RunFolder, TrialResult

_CSS = """
body{font-family:system-ui,-apple-system,"Segoe UI",sans-serif;margin:2em auto;max-width:62em;
padding:0 1em;color:#222;line-height:1.4}
h1{font-size:1.5em}h2{font-size:1.2em;margin-top:1.8em;border-bottom:1px solid #ccc}
table{border-collapse:collapse;font-size:.9em}
th,td{border:1px solid #ccc;padding:.2em .6em;text-align:right}
th{background:#f0f0f0}td.l{text-align:left}
tr.invalid td{background:#fde8e8}tr.updated td{background:#fff4dc}
pre{background:#f7f7f7;padding:.8em;overflow-x:auto;font-size:.85em}
figure{margin:1em 0}figure img{max-width:100%;height:auto;border:1px solid #eee}
figcaption{font-size:.9em;color:#555}.ok{color:#176c2a}.fail{color:#b00020;font-weight:bold}
"""

_CAPTIONS = {
    "error-norms": "Error 2-norm per trial (cf. the paper's Fig. 4).",
    "error-rms-max": "RMS and max error per trial, in degrees.",
    "command": "The learned command (the next trial's) and the last flown one against the"
    " mission's safety bounds: command u with r ± max_command_deviation_deg, learning signal"
    " s = u - r with ± max_learning_signal_deg, and its rate with max_learning_rate_deg_s."
    " Look at this before flying a learned command.",
    "tracking": "Reference and response of the first, converged and last trials (Fig. 5).",
    "errors": "Tracking error of the same trials (Fig. 6).",
    "error-spectrum": "Amplitude spectrum of the error against Q's cutoff.",
    "bode-P-Q-L": "Bode plots of P, Q, L (Fig. 2).",
    "bode-Lambda-Gamma-Omega": "Bode plots of Λ, Γ and Ω (Fig. 7).",
    "identified-bode": "The identified P̂ with its 2σ band from the fit's residuals.",
}


def default_report_path(run_dir) -> Path:
    """``<run_dir>.report.html``, beside the run folder (never inside it)."""
    p = Path(run_dir).resolve()
    return p.with_name(p.name + ".report.html")


def is_simulated(run: RunFolder) -> bool:
    """A ``simulate`` run, or a ``fly`` against the embedded sitl-mock."""
    meta = run.meta
    if meta.get("command") == "simulate":
        return True
    connection = meta.get("connection") or meta.get("connect") or run.mission.vehicle.connection
    return meta.get("command") == "fly" and connection == "sitl"


def measured_stage_norms(trials: list[TrialResult]) -> list[tuple[str, float | None, bool]]:
    """Measured counterparts of the predicted e_0, e_a, e_b, e_c: the first valid trial's
    norm, then for each number of Δ terms i = 0, 1, 2 the last valid trial flown with i terms
    (and whether that trial had converged)."""
    valid = [t for t in trials if t.valid]
    out: list[tuple[str, float | None, bool]] = []
    out.append(("e_0", valid[0].error_norm if valid else None, False))
    for i, name in enumerate(("e_a = Γe_0", "e_b = ΩΓe_a", "e_c = ΩΓe_b")):
        stage = [t for t in valid if t.law_terms == i and t.trial > 0]
        out.append(
            (name, stage[-1].error_norm if stage else None, bool(stage and stage[-1].converged))
        )
    return out


def _e(x) -> str:
    return html.escape(str(x), quote=True)


def _num(x) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "–"
    return f"{x:.6g}"


def _img(stem: str, png: bytes) -> str:
    data = base64.b64encode(png).decode("ascii")
    return (
        f'<figure id="fig-{stem}"><img alt="{_e(stem)}" src="data:image/png;base64,{data}">'
        f"<figcaption>{_e(_CAPTIONS.get(stem, stem))}</figcaption></figure>"
    )


def _trial_table(trials: list[TrialResult], rule: str = "paper") -> str:
    """The export schema's columns: ``converged`` is eq. (6) as in every export; with the
    plateau rule its own decision has a column of its own."""
    plateau = rule == "plateau"
    rows = [
        '<table id="trials"><thead><tr><th>trial</th><th>valid</th><th>reason</th>'
        "<th>error norm (deg)</th><th>RMS error (deg)</th><th>max error (deg)</th>"
        "<th>law terms</th><th>converged (eq. 6)</th>"
        + ("<th>plateau reached</th>" if plateau else "")
        + "<th>law updated</th><th>notes</th></tr></thead><tbody>"
    ]
    for t in trials:
        cls = "invalid" if not t.valid else ("updated" if t.law_updated else "")
        rows.append(
            f'<tr class="{cls}"><td>{t.trial}</td><td>{"yes" if t.valid else "no"}</td>'
            f'<td class="l">{_e(t.reason)}</td><td>{_num(t.error_norm)}</td>'
            f"<td>{_num(t.rms_error_deg)}</td><td>{_num(t.max_error_deg)}</td>"
            f"<td>{t.law_terms}</td><td>{'yes' if t.eq6 else ''}</td>"
            + (f"<td>{'yes' if t.converged else ''}</td>" if plateau else "")
            + f"<td>{'yes' if t.law_updated else ''}</td>"
            f'<td class="l">{_e("; ".join(t.notes))}</td></tr>'
        )
    rows.append("</tbody></table>")
    return "\n".join(rows)


def _check_table(rep: CheckReport) -> str:
    rows = [
        '<table id="checks"><thead><tr><th>check</th><th>equation</th><th>peak</th>'
        "<th>at (Hz)</th><th>bound</th><th>margin</th><th>result</th></tr></thead><tbody>"
    ]
    for c in rep.band:
        ok = '<span class="ok">ok</span>' if c.ok else '<span class="fail">FAIL</span>'
        op = "&lt; 1" if c.strict else "&le; 1"
        rows.append(
            f'<tr><td class="l">||{_e(c.name)}||</td><td>{c.equation}</td><td>{c.peak:.4f}</td>'
            f"<td>{c.peak_hz:.3f}</td><td>{op}</td><td>{c.margin:+.4f}</td><td>{ok}</td></tr>"
        )
    rows.append("</tbody></table>")
    return "\n".join(rows)


def _comparison_table(rep: CheckReport, trials: list[TrialResult], plant_differs: bool) -> str:
    measured = measured_stage_norms(trials)
    predicted = list(rep.predicted_norms)
    rows = [
        '<table id="predicted-vs-measured"><thead><tr><th>error</th><th>predicted (deg)</th>'
        "<th>measured (deg)</th><th>measured / predicted</th><th>measured trial converged</th>"
        "</tr></thead><tbody>"
    ]
    for i, (name, meas, conv) in enumerate(measured):
        pred = predicted[i] if i < len(predicted) else None
        if pred is None and meas is None:
            continue
        ratio = meas / pred if (pred and meas is not None) else None
        rows.append(
            f'<tr><td class="l">||{_e(name)}||</td><td>{_num(pred)}</td><td>{_num(meas)}</td>'
            f"<td>{_num(ratio)}</td><td>{'yes' if conv else ('' if i else '–')}</td></tr>"
        )
    rows.append("</tbody></table>")
    note = (
        "<p>Predicted: the fixed points of the finite-trial learning on the nominal model "
        "(<code>gcs-ilc check</code>). Measured: the first trial, then the last trial flown "
        "with 0, 1, 2 compensation terms.</p>"
    )
    if plant_differs:
        note += (
            "<p>The sitl plant differs from the nominal model, so the prediction is not expected "
            "to match exactly: the difference is the price of the modelling error.</p>"
        )
    return "\n".join(rows) + note


def diagnosis(run: RunFolder, trials: list[TrialResult], rep: CheckReport) -> list[str]:
    """A few plain observations a controls engineer would draw next."""
    out = []
    valid = [t for t in trials if t.valid]
    invalid = [t for t in trials if not t.valid]
    if not valid:
        return ["no valid trial: nothing was learned"]
    first, last = valid[0], valid[-1]
    if first.error_norm > 0:
        out.append(
            f"error 2-norm {first.error_norm:.4g} deg at trial {first.trial} → "
            f"{last.error_norm:.4g} deg at trial {last.trial} "
            f"({first.error_norm / max(last.error_norm, 1e-300):.3g}x lower)"
        )
    fc = plots.q_cutoff_hz(run.mission)
    if fc is not None and np.all(np.isfinite(last.error_deg)):
        f, a = plots.amplitude_spectrum(last.error_deg, run.mission.sample_time_s)
        energy = a**2
        total = float(np.sum(energy))
        if total > 0:
            share = float(np.sum(energy[f > fc])) / total
            out.append(
                f"{100 * share:.1f} % of the last trial's error energy lies above Q's cutoff "
                f"({fc:.3g} Hz), where Q-filtered learning cannot reach; the compensation "
                "terms Δ act on what is left"
            )
    updates = [t.trial for t in trials if t.law_updated]
    out.append(
        "law updated (Δ term added) after trial(s) " + ", ".join(map(str, updates))
        if updates
        else "the law was never updated (no convergence, or traditional ILC)"
    )
    guard = [t for t in trials if any(n.startswith("guard:") for n in t.notes)]
    if guard:
        out.append(
            f"the guard withdrew a compensation term at trial {guard[0].trial}: this Δ made the "
            "converged error worse (check ||Ω|| over the band where the error lives)"
        )
    if invalid:
        out.append(
            f"{len(invalid)} invalid trial(s), not learned from: "
            + ", ".join(f"{t.trial} ({t.reason})" for t in invalid)
        )
    if not rep.ok:
        out.append("the design checks FAIL for this mission: see the checks above")
    return out


def _identified_section(run: RunFolder) -> list[str]:
    """``model: identify`` / ``compensator: auto``: the fitted model, its fit, its uncertainty
    band, and why (k, m, n) was chosen, from the files the campaign wrote."""
    import json

    from gcs_ilc.runs import AUTO_COMPENSATOR, IDENTIFIED_MODEL

    out = []
    p = run.path / IDENTIFIED_MODEL
    if p.is_file():
        doc = json.loads(p.read_text())
        na, nb, nk = doc["orders"]
        rows = "".join(
            f"<tr><td>{r['f_hz']:g}</td><td>{r['abs']:.5g}</td><td>{r['abs_2sigma']:.2g}</td>"
            f"<td>{r['phase_deg']:.4g}</td></tr>"
            for r in doc["frequency_response"]
        )
        out += [
            '<h2 id="identified-model">Identified model (<code>model: identify</code>)</h2>',
            f"<p>Output-error fit of orders na={na}, nb={nb}, nk={nk} ({_e(doc['chosen_by'])})"
            f" to {doc['n_samples']} reported samples of {_e(', '.join(doc['data']))}; held-out "
            f"fit {doc['held_out_fit_percent']:.3f} % on {_e(doc['held_out'])}; residual std "
            f"{doc['noise_std_deg']:.4g} deg; pole radius {doc['pole_radius']:.5f}; the 2σ band "
            f"of |P̂| is at most {100 * doc['band_relative_2sigma_max']:.3g} % wide over "
            f"0 - {doc['band_hz']:g} Hz.</p>",
            f'<pre id="identified-yaml">num: {_e(doc["num"])}\nden: {_e(doc["den"])}</pre>',
            f'<pre id="identified-linearity">{_e(chr(10).join(doc.get("linearity_text", [])))}'
            "</pre>",
            "<table><tr><th>f (Hz)</th><th>|P̂|</th><th>±2σ</th><th>phase (deg)</th></tr>"
            + rows
            + "</table>",
        ]
        from gcs_ilc.identification import bode_figure, bootstrap_from_doc, model_from_doc

        boot = doc.get("bootstrap")
        if boot and boot.get("band"):
            out.append(
                f'<p id="identified-bootstrap">Residual bootstrap ({boot["replicates"]} refits, '
                f"residual blocks of {boot['block_samples']} samples): the radius |ΔP/P̂| that "
                f"holds {100 * boot['level']:g} % of the refits is at most "
                f"{100 * boot['radius_max']:.3g} % over 0 - {doc['band_hz']:g} Hz (at "
                f"{boot['radius_max_at_hz']:.3g} Hz).</p>"
            )
        m = run.mission
        others = [("sitl.plant", m.sitl.plant.num, m.sitl.plant.den)] if is_simulated(run) else []
        fig = bode_figure(
            model_from_doc(doc),
            m.sample_time_s,
            doc["band_hz"],
            others,
            boot=bootstrap_from_doc(doc),
        )
        out.append(_img("identified-bode", plots.figure_png(fig)))
    p = run.path / AUTO_COMPENSATOR
    if p.is_file():
        doc = json.loads(p.read_text())
        out += [
            '<h2 id="auto-compensator">Compensator chosen (<code>compensator: auto</code>)</h2>',
            f'<pre id="auto-text">{_e(chr(10).join(doc["explanation"]))}</pre>',
        ]
    return out


def render_report(run_dir) -> str:
    """The report's HTML text."""
    run = RunFolder.open(run_dir)
    view = plots.load_run(run)
    trials = list(view.trials)
    rep = run_checks(run.mission)
    figs = plots.run_figures(view)
    figs["bode-P-Q-L"] = plots.make_bode_pql_figure(run.mission)
    figs["bode-Lambda-Gamma-Omega"] = plots.make_bode_operators_figure(run.mission)
    images = {stem: plots.figure_png(fig) for stem, fig in figs.items()}

    meta = run.meta
    title = f"gcs-ilc report: {view.name} ({view.design.label})"
    parts = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        '<meta name="viewport" content="width=device-width, initial-scale=1">',
        f"<title>{_e(title)}</title><style>{_CSS}</style></head><body>",
        f"<h1>{_e(title)}</h1>",
        "<p>"
        + " · ".join(
            _e(x)
            for x in (
                f"mission {run.mission.name}",
                f"command {meta.get('command', '?')}",
                *(
                    f"{k} {meta[k]}"
                    for k in ("backend", "transport", "autopilot", "connection")
                    if meta.get(k)
                ),
                f"status {meta.get('status', '?')}",
                f"{len(trials)} trial{'' if len(trials) == 1 else 's'}"
                f" ({sum(t.valid for t in trials)} valid)",
                f"created {meta.get('created_utc', '?')}",
                f"run folder {run.path.resolve()}",
            )
        )
        + "</p>",
        '<h2 id="diagnosis">Diagnosis</h2><ul>'
        + "".join(f"<li>{_e(s)}</li>" for s in diagnosis(run, trials, rep))
        + "</ul>",
        '<h2 id="figures">Figures</h2>',
        *(_img(stem, images[stem]) for stem in plots.RUN_FIGURES),
        '<h2 id="trial-table">Trials</h2>',
        _trial_table(trials, run.mission.ilc.convergence),
        '<h2 id="check">Design checks (<code>gcs-ilc check</code>)</h2>',
        _check_table(rep),
        f'<pre id="check-text">{_e(format_report(rep))}</pre>',
        *(_img(stem, images[stem]) for stem in plots.BODE_FIGURES),
    ]
    if is_simulated(run):
        d = view.design
        plant_differs = plots.filters_differ(d.plant, d.model)
        parts += [
            '<h2 id="prediction">Measured against predicted final errors</h2>',
            _comparison_table(rep, trials, plant_differs)
            if rep.predicted_norms
            else "<p>No prediction: the finite-trial analysis was skipped or diverges.</p>",
        ]
    parts += _identified_section(run)
    parts += [
        '<h2 id="mission">Mission</h2>',
        f'<pre id="mission-yaml">{_e(mission_to_yaml(run.mission))}</pre>',
        "</body></html>",
    ]
    return "\n".join(parts) + "\n"


def write_report(run_dir, out_path=None) -> Path:
    """Write the report to ``out_path`` or ``<run_dir>.report.html``; return its path."""
    run_dir = Path(run_dir)
    out = Path(out_path) if out_path is not None else default_report_path(run_dir)
    if plots.is_inside(out, run_dir):
        raise RunFolderError(
            f"{out}: expected a report path outside the run folder {run_dir}, got one inside it "
            "(the report never changes a run folder)"
        )
    text = render_report(run_dir)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text, encoding="utf-8")
    return out
