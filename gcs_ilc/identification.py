"""Identification of P̂ from a run folder, and the identification phase of a campaign.

``gcs-ilc identify RUN_DIR`` fits P̂ to the recorded (command, response) pairs of a run's trials
(:func:`identify_run`) and prints a ``model:`` block (or writes it into a mission).

With ``model: identify`` a campaign (:func:`prepare_campaign`, before the learning loop)
flies the reference (trial 0, s_0 = 0) and, if asked, an excitation trial bounded by
``safety:``; fits P̂ on them; writes ``identified_model.json``; designs L and Δ on it
(``compensator: auto`` chooses (k, m, n), ``auto_compensator.json``); prints the ``check`` of
that design; and learns from trial 0, committing it as the campaign's first trial. A resumed
campaign reads both files back (runs.resolved_mission) and never refits.
"""

from __future__ import annotations

import json
import re
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

from gcs_ilc.campaign import fly_one
from gcs_ilc.core import identify as idf
from gcs_ilc.core.learning import initial_state, learn, limit_learning_signal
from gcs_ilc.errors import IdentificationError, LinkError, MissionError, SafetyAbort
from gcs_ilc.mission import (
    TABLE1_DESIGNS,
    AutoCompensatorSpec,
    CompensatorSpec,
    FilterSpec,
    IdentifySpec,
    Mission,
    parse_mission_text,
)
from gcs_ilc.runs import (
    AUTO_COMPENSATOR,
    IDENTIFIED_MODEL,
    CampaignProgress,
    RunFolder,
    TrialResult,
    _atomic_write,
    resolved_mission,
    write_json,
)

REPORT_FREQS_HZ = (0.05, 0.1, 0.2, 0.5, 1.0, 2.0)


# --- data from a run folder ---------------------------------------------------------------
def trial_data(t: TrialResult) -> idf.TrialData:
    """A trial in deviation coordinates (rest at r[0]): u - r[0], y - r[0]."""
    r0 = float(t.reference_deg[0])
    return idf.TrialData(t.command_deg - r0, t.response_deg - r0)


def parse_trials(text: str) -> list[int]:
    """``0,1,5-8`` -> [0, 1, 5, 6, 7, 8]; bad text is a ValueError saying what was expected."""
    out: list[int] = []
    for part in text.split(","):
        m = re.fullmatch(r"\s*(\d+)\s*(?:(?:-|\.\.)\s*(\d+)\s*)?", part)
        if not m:
            raise ValueError(f"expected trial numbers like 0,1,5-8, got {text!r}")
        lo, hi = int(m.group(1)), int(m.group(2) or m.group(1))
        if hi < lo:
            raise ValueError(f"expected an increasing range, got {part.strip()!r}")
        out.extend(range(lo, hi + 1))
    return sorted(set(out))


def identify_run(run: RunFolder, trials=None, orders=None):
    """Fit P̂ to ``trials`` of the run (default: every valid committed trial, and the
    excitation flight when the run has one). Returns (Identification, labels of the data)."""
    committed = run.committed_trials()
    if trials is not None and any(k >= committed for k in trials):
        bad = [k for k in trials if k >= committed]
        raise IdentificationError(
            f"--trials: expected trials of this run (0-{committed - 1}), got {bad}"
        )
    if trials is None:
        chosen = [t for t in run.trials() if t.valid]
        excitation = _load_flight(run, "excitation")
    else:
        chosen = [run.load_trial(k) for k in trials]
        excitation = None
    data = [trial_data(t) for t in chosen]
    labels = [str(t.trial) for t in chosen]
    if excitation is not None:
        data.insert(0, excitation)
        labels.insert(0, "excitation")
    if not data:
        raise IdentificationError("expected a valid trial to identify from, got none")
    return idf.identify(data, orders=orders, replicates=idf.BOOTSTRAP_REPLICATES), labels


# --- reporting ----------------------------------------------------------------------------
def _g(x: float) -> str:
    return f"{x:.10g}"


def compact(labels) -> str:
    """'0, 1, 2, 3, 7' -> '0-3, 7' (other labels kept as they are)."""
    out, run = [], []
    for lab in list(labels) + [None]:
        if lab is not None and lab.isdigit() and (not run or int(lab) == run[-1] + 1):
            run.append(int(lab))
            continue
        if run:
            out.append(str(run[0]) if len(run) == 1 else f"{run[0]}-{run[-1]}")
        run = [int(lab)] if lab is not None and lab.isdigit() else []
        if lab is not None and not lab.isdigit():
            out.append(lab)
    return ", ".join(out)


def model_block(model: idf.OeModel, comment: str) -> str:
    """A ``model:`` block ready to paste into a mission."""
    num = ", ".join(_g(v) for v in model.num)
    den = ", ".join(_g(v) for v in model.den)
    return f"model:                        # {comment}\n  num: [{num}]\n  den: [{den}]\n"


def frequency_table(model: idf.OeModel, sample_time_s: float, band_hz: float):
    """Rows (f_hz, |G|, 2σ of |G| (from the covariance), phase_deg) over the band."""
    nyq = 0.5 / sample_time_s
    f = np.array([x for x in REPORT_FREQS_HZ if x <= min(band_hz, nyq)] or [band_hz])
    G, sd = idf.freqresp_band(model, 2.0 * np.pi * f * sample_time_s)
    return [
        (float(fi), float(abs(g)), float(2 * s), float(np.degrees(np.angle(g))))
        for fi, g, s in zip(f, G, sd, strict=True)
    ]


def bootstrap_table(model: idf.OeModel, boot, sample_time_s: float, band_hz: float):
    """Rows (f_hz, |G|, |G| 5 %, |G| 95 %, phase_deg, phase 5 %, phase 95 %, radius) of the
    residual bootstrap's band (core.identify.bootstrap_band) over the band."""
    nyq = 0.5 / sample_time_s
    f = np.array([x for x in REPORT_FREQS_HZ if x <= min(band_hz, nyq)] or [band_hz])
    b = idf.bootstrap_band(model, boot, 2.0 * np.pi * f * sample_time_s)
    return [
        tuple(float(v) for v in row)
        for row in zip(
            f,
            np.abs(b.G),
            b.mag_lo,
            b.mag_hi,
            np.degrees(np.angle(b.G)),
            b.phase_lo_deg,
            b.phase_hi_deg,
            b.radius,
            strict=True,
        )
    ]


def bootstrap_widest(model: idf.OeModel, boot, sample_time_s: float, band_hz: float):
    """(max over the band of the bootstrap radius |ΔP / P̂|, where)."""
    f = np.linspace(band_hz / 400, band_hz, 400)
    b = idf.bootstrap_band(model, boot, 2.0 * np.pi * f * sample_time_s)
    if not np.any(np.isfinite(b.radius)):
        return float("nan"), float("nan")
    i = int(np.nanargmax(b.radius))
    return float(b.radius[i]), float(f[i])


def band_uncertainty(model: idf.OeModel, sample_time_s: float, band_hz: float):
    """(max over the band of 2σ/|G|, where): the relative width of the uncertainty band."""
    f = np.linspace(band_hz / 400, band_hz, 400)
    G, sd = idf.freqresp_band(model, 2.0 * np.pi * f * sample_time_s)
    rel = 2.0 * sd / np.abs(G)
    i = int(np.argmax(rel))
    return float(rel[i]), float(f[i])


def format_identification(ident, labels, sample_time_s: float, band_hz: float) -> list[str]:
    m = ident.model
    na, nb, nk = m.orders
    lines = [f"data: {len(labels)} trial(s) ({compact(labels)}), {used_text(ident, sample_time_s)}"]
    if len(ident.scores) > 1:
        lines.append(
            f"order selection: fitted without {ident.held_out}, scored on it "
            f"(smallest model within {100 * ident.tolerance:.1f} % of the best RMS)"
        )
        lines.append("   na nb nk   held-out fit   held-out RMS (deg)")
        for s in ident.scores:
            mark = "  <- chosen" if s.orders == m.orders else ""
            unstable = "" if s.stable else "  (unstable)"
            lines.append(
                f"   {s.orders[0]:2d} {s.orders[1]:2d} {s.orders[2]:2d}   "
                f"{s.held_out_fit_percent:10.3f} %   {s.held_out_rms_deg:14.6g}{unstable}{mark}"
            )
    lines.append(
        f"output-error model (na={na}, nb={nb}, nk={nk}; orders {ident.chosen_by}), "
        f"refitted on all the data:"
    )
    names = [f"a{i}" for i in range(1, na + 1)] + [f"b{nk + i}" for i in range(nb)]
    for name, v, s in zip(names, m.theta, m.theta_std, strict=True):
        lines.append(f"  {name:4s} = {v: .8g}  ± {2 * s:.2g} (2σ)")
    poles = ", ".join(f"{p:.5g}" for p in m.poles)
    lines.append(
        f"  poles: {poles}; |z|max = {m.pole_radius:.5f}: "
        + ("stable" if m.is_stable else "UNSTABLE")
    )
    lines.append(f"  DC gain {m.dc_gain:.6g}; residual std {m.noise_std_deg:.4g} deg")
    lines.append(
        f"held-out fit: {ident.held_out_fit_percent:.3f} % on {ident.held_out}; "
        f"fit on all the data: {ident.fit_percent_all:.3f} %"
    )
    lines.extend(linearity_lines(ident, sample_time_s, labels))
    worst, where = band_uncertainty(m, sample_time_s, band_hz)
    how = (
        "from the residuals"
        if ident.band_inflation <= 1.0
        else f"from the residuals, widened x{np.sqrt(ident.band_inflation):.3g} for their "
        "correlation"
    )
    lines.append(
        f"frequency response over 0 - {band_hz:g} Hz (2σ band {how}; "
        f"widest {100 * worst:.3g} % of |P̂| at {where:.3g} Hz):"
    )
    lines.append("   f (Hz)      |P̂|        ±2σ    phase (deg)")
    for f, mag, two_sd, ph in frequency_table(m, sample_time_s, band_hz):
        lines.append(f"   {f:6.3g}   {mag:9.5g}   {two_sd:8.2g}   {ph:9.4g}")
    lines.extend(bootstrap_lines(ident, sample_time_s, band_hz))
    return lines


def bootstrap_lines(ident, sample_time_s: float, band_hz: float) -> list[str]:
    """The residual bootstrap's band in words and a table (nothing without a bootstrap)."""
    boot, m = getattr(ident, "bootstrap", None), ident.model
    if boot is None:
        return []
    kept = boot.thetas.shape[0]
    pct = 100 * idf.BAND_LEVEL
    lo, hi = 50 - pct / 2, 50 + pct / 2
    head = (
        f"residual bootstrap: {kept} refits of orders {tuple(boot.orders)} on resampled "
        f"residuals (sign flips of {boot.block_samples}-sample blocks, which keep their "
        f"correlation; seed {boot.seed % 10**8:08d} from the data)"
    )
    if boot.failed:
        head += f"; {boot.failed} of {boot.replicates} refits unstable or failed, left out"
    if kept < 2:
        return [head, "  too few refits for a band"]
    worst, where = bootstrap_widest(m, boot, sample_time_s, band_hz)
    lines = [
        head,
        f"  {lo:g}-{hi:g} % band of |P̂| and phase, and the radius |ΔP/P̂| holding {pct:g} % of "
        f"the refits (widest {100 * worst:.3g} % at {where:.3g} Hz):",
        f"   f (Hz)      |P̂|      |P̂| {lo:g} %   |P̂| {hi:g} %   phase (deg)   "
        f"phase {lo:g} %   phase {hi:g} %   |ΔP/P̂| {pct:g} %",
    ]
    for f, mag, mlo, mhi, ph, plo, phi, rad in bootstrap_table(m, boot, sample_time_s, band_hz):
        lines.append(
            f"   {f:6.3g}   {mag:9.5g}   {mlo:9.5g}   {mhi:9.5g}   {ph:11.4g}   {plo:9.4g}   "
            f"{phi:9.4g}   {100 * rad:10.3g} %"
        )
    return lines


def used_text(ident, sample_time_s: float) -> str:
    """How many reported samples the fit used, and why any were left out."""
    used = ident.model.n_samples
    out = getattr(ident, "excluded_samples", 0)
    if not out:
        return f"{used} samples reported, all used"
    rate = ident.saturation_rate_deg_per_sample / sample_time_s
    return (
        f"{used + out} samples reported, {used} used ({out} left out: in or after rate "
        f"saturation, where the linear response is faster than {rate:.3g} deg/s)"
    )


def linearity_lines(ident, sample_time_s: float, labels=None) -> list[str]:
    """The residual tests and where the linear model holds, in words (rates in deg/s)."""
    t, lin = ident.tests, ident.linear
    if t is None or lin is None:
        return []
    per_s = 1.0 / sample_time_s
    if t.rounding:
        lines = ["residuals: at the data's rounding (the model reproduces them; nothing to test)"]
    else:
        lines = [
            f"residuals: {'white' if t.white else 'NOT white'} (Ljung-Box over {t.lags} lags, "
            f"p = {t.white_p:.2g}), {'independent of' if t.independent else 'correlated with'} "
            f"the command (p = {t.independent_p:.2g}; each test rejects below p = "
            f"{idf.TEST_LEVEL:g})"
        ]
    if lin.holds_everywhere:
        lines.append(
            "linear model: no sign of nonlinearity; it is verified up to the heading rates "
            f"({lin.rate_ok_deg_per_sample * per_s:.3g} deg/s) and deviations from r[0] "
            f"({lin.deviation_ok_deg:.3g} deg) these trials reached, and no further"
        )
        return lines
    lines.append(
        "linear model: DOES NOT HOLD over all the data: the fit above (and its band) is a "
        "linear approximation, not a model of the vehicle"
    )
    if lin.prefix_samples is None:
        lines.append(
            f"  no prefix of {idf.PREFIX_MIN_SAMPLES} samples or more is fitted with white "
            "residuals: the linear model holds nowhere in these trials"
        )
        return lines
    T = lin.prefix_samples
    pm = lin.model
    lines.append(
        f"  it holds over the first {T} samples ({T * sample_time_s:.3g} s) of every trial: "
        f"orders {tuple(pm.orders)}, num = [{', '.join(f'{v:.6g}' for v in pm.num)}], "
        f"den = [{', '.join(f'{v:.6g}' for v in pm.den)}], residual std "
        f"{pm.noise_std_deg:.3g} deg"
    )
    if lin.departure is None:
        lines.append("  and that model never leaves the data by more than 4 residual std")
        return lines
    i, k = lin.departure
    trial = f"trial {labels[i]}" if labels is not None and i < len(labels) else f"trial #{i + 1}"
    asked = lin.model_rate_at_departure_deg_per_sample * per_s
    done = lin.vehicle_rate_at_departure_deg_per_sample * per_s
    lines.append(
        f"  up to heading rates of {lin.rate_ok_deg_per_sample * per_s:.3g} deg/s and "
        f"deviations of {lin.deviation_ok_deg:.3g} deg; it leaves the data at sample {k} "
        f"({k * sample_time_s:.3g} s) of {trial}, {lin.deviation_at_departure_deg:.3g} "
        f"deg from r[0], where the vehicle turns at {done:.3g} deg/s and the model asks "
        f"{asked:.3g} deg/s"
    )
    lines.append(
        f"  => the linear model stops holding near {done:.3g} deg/s of heading rate (a rate "
        f"limit?): a sine of amplitude A deg stays below it up to {done / (2 * np.pi):.3g}/A Hz"
    )
    return lines


def identification_doc(ident, labels, sample_time_s: float, band_hz: float, source: str):
    m = ident.model
    worst, where = band_uncertainty(m, sample_time_s, band_hz)
    return {
        "source": source,
        "method": m.method,
        "num": list(m.num),
        "den": list(m.den),
        "orders": list(m.orders),
        "chosen_by": ident.chosen_by,
        "theta": [float(v) for v in m.theta],
        "theta_std": [float(v) for v in m.theta_std],
        "covariance": np.asarray(m.covariance).tolist(),
        "noise_std_deg": m.noise_std_deg,
        "n_samples": m.n_samples,
        "excluded_samples": ident.excluded_samples,
        "saturation_rate_deg_s": None
        if ident.saturation_rate_deg_per_sample is None
        else ident.saturation_rate_deg_per_sample / sample_time_s,
        "data": labels,
        "held_out": ident.held_out,
        "held_out_fit_percent": ident.held_out_fit_percent,
        "fit_percent_all": ident.fit_percent_all,
        "pole_radius": m.pole_radius,
        "stable": m.is_stable,
        "band_hz": band_hz,
        "band_relative_2sigma_max": worst,
        "band_relative_2sigma_max_at_hz": where,
        "band_inflation": ident.band_inflation,
        "residual_tests": None
        if ident.tests is None
        else {
            "lags": ident.tests.lags,
            "white_p": ident.tests.white_p,
            "independent_p": ident.tests.independent_p,
        },
        "linear_range": _linear_doc(ident.linear, sample_time_s),
        "linearity_text": linearity_lines(ident, sample_time_s, labels),
        "frequency_response": [
            {"f_hz": f, "abs": a, "abs_2sigma": s, "phase_deg": p}
            for f, a, s, p in frequency_table(m, sample_time_s, band_hz)
        ],
        "bootstrap": _bootstrap_doc(ident, sample_time_s, band_hz),
        "scores": [
            {
                "orders": list(s.orders),
                "held_out_fit_percent": s.held_out_fit_percent,
                "held_out_rms_deg": s.held_out_rms_deg,
                "stable": s.stable,
            }
            for s in ident.scores
        ],
    }


def _bootstrap_doc(ident, sample_time_s: float, band_hz: float):
    boot = getattr(ident, "bootstrap", None)
    if boot is None:
        return None
    ok = boot.thetas.shape[0] >= 2
    worst, where = (
        bootstrap_widest(ident.model, boot, sample_time_s, band_hz) if ok else (None, None)
    )
    return {
        "method": "dependent wild bootstrap (sign flips of residual blocks)",
        "orders": list(boot.orders),
        "replicates": boot.replicates,
        "failed": boot.failed,
        "block_samples": boot.block_samples,
        "seed": str(boot.seed),
        "level": idf.BAND_LEVEL,
        "thetas": boot.thetas.tolist(),
        "radius_max": worst,
        "radius_max_at_hz": where,
        "band": []
        if not ok
        else [
            {
                "f_hz": f,
                "abs": a,
                "abs_lo": alo,
                "abs_hi": ahi,
                "phase_deg": p,
                "phase_lo_deg": plo,
                "phase_hi_deg": phi,
                "radius": rad,
            }
            for f, a, alo, ahi, p, plo, phi, rad in bootstrap_table(
                ident.model, boot, sample_time_s, band_hz
            )
        ],
    }


def bootstrap_from_doc(doc: dict):
    """The Bootstrap an ``identified_model.json`` holds (None: none)."""
    b = doc.get("bootstrap")
    if not b:
        return None
    orders = tuple(b["orders"])
    p = orders[0] + orders[1]
    return idf.Bootstrap(
        orders,
        np.asarray(b["thetas"], dtype=float).reshape(-1, p),
        int(b["block_samples"]),
        int(b["seed"]),
        int(b["replicates"]),
        int(b.get("failed", 0)),
    )


def _linear_doc(lin, sample_time_s: float):
    if lin is None:
        return None

    def rate(x):
        return None if x is None else x / sample_time_s

    return {
        "holds_everywhere": lin.holds_everywhere,
        "prefix_samples": lin.prefix_samples,
        "prefix_model": None
        if lin.model is None or lin.holds_everywhere
        else {"num": list(lin.model.num), "den": list(lin.model.den)},
        "departure": None if lin.departure is None else list(lin.departure),
        "rate_ok_deg_s": rate(lin.rate_ok_deg_per_sample),
        "deviation_ok_deg": lin.deviation_ok_deg,
        "model_rate_at_departure_deg_s": rate(lin.model_rate_at_departure_deg_per_sample),
        "vehicle_rate_at_departure_deg_s": rate(lin.vehicle_rate_at_departure_deg_per_sample),
        "deviation_at_departure_deg": lin.deviation_at_departure_deg,
    }


def model_from_doc(doc: dict) -> idf.OeModel:
    """The OeModel an ``identified_model.json`` describes."""
    return idf.OeModel(
        num=tuple(doc["num"]),
        den=tuple(doc["den"]),
        orders=tuple(doc["orders"]),
        covariance=np.asarray(doc["covariance"], dtype=float),
        noise_std_deg=float(doc["noise_std_deg"]),
        n_samples=int(doc["n_samples"]),
        method=doc.get("method", "output-error"),
    )


def bode_figure(
    model: idf.OeModel, sample_time_s: float, band_hz: float, others=(), title="", boot=None
):
    """|P̂| with its ±2σ band (from the parameter covariance) and phase, up to Nyquist, the
    band of interest marked; ``others``: (label, num, den) drawn for comparison; ``boot``:
    the residual bootstrap's band of |P̂| and phase drawn too."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    nyq = 0.5 / sample_time_s
    f = np.logspace(np.log10(nyq / 1000), np.log10(nyq), 600)
    w = 2 * np.pi * f * sample_time_s
    G, sd = idf.freqresp_band(model, w)
    fig = Figure(figsize=(8.0, 6.0), dpi=110, layout="constrained")
    FigureCanvasAgg(fig)
    ax_m, ax_p = fig.subplots(2, 1, sharex=True)
    mag = np.abs(G)
    (ln,) = ax_m.loglog(f, mag, lw=1.8, label="P̂ identified")
    ln.set_gid("identified")
    ax_m.fill_between(
        f, np.clip(mag - 2 * sd, mag * 1e-3, None), mag + 2 * sd, alpha=0.3, label="±2σ"
    ).set_gid("band")
    phase = np.degrees(np.unwrap(np.angle(G)))
    ax_p.semilogx(f, phase, lw=1.8)
    if boot is not None and boot.thetas.shape[0] >= 2:
        b = idf.bootstrap_band(model, boot, w)
        pct = f"{100 * b.level:g} %"
        ax_m.fill_between(
            f, b.mag_lo, b.mag_hi, alpha=0.3, color="tab:orange", label=f"bootstrap {pct}"
        ).set_gid("bootstrap-band")
        shift = phase - np.degrees(np.angle(G))  # the unwrapped branch
        ax_p.fill_between(
            f, b.phase_lo_deg + shift, b.phase_hi_deg + shift, alpha=0.3, color="tab:orange"
        ).set_gid("bootstrap-phase-band")
    zinv = np.exp(-1j * w)
    for label, num, den in others:
        H = np.polyval(np.asarray(num)[::-1], zinv) / np.polyval(np.asarray(den)[::-1], zinv)
        (o,) = ax_m.loglog(f, np.abs(H), "--", lw=1.2, label=label)
        o.set_gid(f"other-{label}")
        ax_p.semilogx(f, np.degrees(np.unwrap(np.angle(H))), "--", lw=1.2)
    for ax in (ax_m, ax_p):
        ax.axvspan(f[0], band_hz, color="0.9", zorder=0)
        ax.grid(True, which="both", alpha=0.3)
    ax_m.set_ylabel("|P(e^jωT)|")
    ax_p.set_ylabel("phase (deg)")
    ax_p.set_xlabel("frequency (Hz); shaded: the band of interest")
    ax_m.legend(fontsize=8, loc="lower left")
    ax_m.set_title(title or "identified model with its 2σ band")
    return fig


# --- writing a model into a mission -------------------------------------------------------
_TOP_KEY = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*\s*:")


def replace_model_block(text: str, block: str) -> str:
    """``text`` with its top-level ``model:`` entry (the key line and its indented lines)
    replaced by ``block``; comments and every other line kept as they were."""
    lines = text.splitlines(keepends=True)
    start = next((i for i, ln in enumerate(lines) if re.match(r"^model\s*:", ln)), None)
    if start is None:
        raise ValueError("no top-level model: key")
    end = start + 1
    while end < len(lines) and not _TOP_KEY.match(lines[end]):
        end += 1
    while end - 1 > start and (not lines[end - 1].strip() or lines[end - 1].startswith("#")):
        end -= 1  # blank lines and column-0 comments before the next key stay where they are
    return "".join(lines[:start]) + block + "".join(lines[end:])


def write_model_into(mission_path: Path, model: idf.OeModel, comment: str) -> None:
    """Replace the mission's ``model:`` by the identified one, checking the result loads."""
    mission_path = Path(mission_path)
    try:
        text = mission_path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        why = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
        raise MissionError([f"{mission_path}: cannot read: {why}"]) from None
    parse_mission_text(text, str(mission_path), mission_path.parent)  # bad input before writing
    try:
        new = replace_model_block(text, model_block(model, comment))
    except ValueError:
        raise MissionError(
            [f"{mission_path}:1: model: expected a top-level model: key to replace, got none"]
        ) from None
    parse_mission_text(new, str(mission_path), mission_path.parent)
    _atomic_write(mission_path, new.encode("utf-8"))


# --- designs before the model exists ------------------------------------------------------
def stand_in(mission: Mission) -> tuple[Mission, list[str]]:
    """For ``check`` and input validation: a mission whose design can be built now.
    ``model: identify`` uses sitl.plant in place of the model to come; ``compensator: auto``
    is resolved on that model."""
    notes = []
    if isinstance(mission.model, IdentifySpec):
        mission = replace(mission, model=mission.sitl.plant)
        notes.append(
            "model: identify: P̂ is fitted after the reference trial; until then this check "
            "uses sitl.plant in its place"
        )
    if isinstance(mission.ilc.compensator, AutoCompensatorSpec):
        identify_later = bool(notes)
        mission, choice = resolve_auto(mission)
        notes.extend(choice.explain())
        if identify_later:
            notes.append(
                "  (the campaign chooses again on the fitted P̂, keeping only candidates whose "
                "updates do not expand the error on the plants of its residual-bootstrap band)"
            )
    return mission, notes


def validate_design(mission: Mission) -> None:
    """Design problems are bad input: raise MissionError before any folder or flight."""
    from gcs_ilc.laws import build_design

    m = mission
    if isinstance(m.model, IdentifySpec):
        m = replace(m, model=m.sitl.plant)
    if isinstance(m.ilc.compensator, AutoCompensatorSpec):
        m = replace(m, ilc=replace(m.ilc, compensator=CompensatorSpec(1, 0, 0, 1)))
    build_design(m)


def resolve_auto(mission: Mission, orders=None, covariance=None, boot=None):
    """``compensator: auto`` -> the (k, m, n) core.choose picks on the mission's model (and its
    uncertainty when identified: the residual bootstrap's edge models when ``boot`` is given,
    else ±2σ of the covariance). Returns (mission, Choice)."""
    from gcs_ilc.core.choose import choose_compensator, edge_plants
    from gcs_ilc.errors import FilterError
    from gcs_ilc.laws import build_design

    probe = replace(mission, ilc=replace(mission.ilc, compensator=None))
    d = build_design(probe)

    def delta_of(kmn):  # exactly the Δ the campaign builds for this (k, m, n)
        comp = CompensatorSpec(*kmn)
        return build_design(replace(mission, ilc=replace(mission.ilc, compensator=comp))).Delta

    plants, plants_from = None, ""
    if boot is not None and boot.thetas.shape[0] >= 2:
        plants = edge_plants(d.model, boot.orders, boot.thetas, idf.BAND_LEVEL)
        plants_from = (
            f"the model and {len(plants)} of {boot.thetas.shape[0]} residual-bootstrap models: "
            f"on the edge of their {100 * idf.BAND_LEVEL:g} % region, the farthest along "
            "each principal axis"
        )
    try:
        choice = choose_compensator(
            d.model,
            d.Q,
            d.L,
            mission.reference,
            orders=orders,
            covariance=covariance,
            delta_of=delta_of,
            plants=plants,
            plants_from=plants_from,
        )
    except FilterError as exc:
        raise MissionError(
            [f"{mission.source}: ilc.compensator: expected a design auto can choose, got {exc}"]
        ) from exc
    number = next((d for d, t in TABLE1_DESIGNS.items() if t == choice.kmn), None)
    comp = CompensatorSpec(*choice.kmn, design=number)
    return replace(mission, ilc=replace(mission.ilc, compensator=comp)), choice


# --- the campaign's identification phase --------------------------------------------------
def excitation_signal(spec, sample_time_s: float, safety) -> np.ndarray:
    """Pseudo-random steps of ±amplitude_deg, each held hold_s at least, over duration_s;
    bounded by safety's learning-signal magnitude and rate (the same projection as s_j)."""
    n = max(2, int(round(spec.duration_s / sample_time_s)))
    hold = max(1, int(round(spec.hold_s / sample_time_s)))
    rng = np.random.default_rng([spec.seed, 7])
    blocks = rng.choice([-1.0, 1.0], size=-(-n // hold))
    x = np.repeat(blocks, hold)[:n] * spec.amplitude_deg
    x[0] = 0.0  # leave rest from rest
    bound = min(safety.max_learning_signal_deg, safety.max_command_deviation_deg)
    x, _ = limit_learning_signal(x, bound, safety.max_learning_rate_deg_s * sample_time_s)
    return x


def _save_flight(run: RunFolder, name: str, command, y, reference, record, valid, reason):
    folder = run.path / "identification"
    folder.mkdir(exist_ok=True)
    from gcs_ilc.runs import _npz_bytes

    _atomic_write(
        folder / f"{name}.npz",
        _npz_bytes(
            command_deg=np.asarray(command, float),
            response_deg=np.asarray(y, float),
            reference_deg=np.asarray(reference, float),
            vehicle_time_ms=np.asarray(record.vehicle_time_ms),
        ),
    )
    write_json(folder / f"{name}.json", {"flight": name, "valid": valid, "reason": reason})


def _load_flight(run: RunFolder, name: str):
    p = run.path / "identification" / f"{name}.npz"
    if not p.is_file():
        return None
    with np.load(p, allow_pickle=False) as z:
        r0 = float(z["reference_deg"][0])
        return idf.TrialData(z["command_deg"] - r0, z["response_deg"] - r0)


def _fly_until_valid(run, link, mission, name, command, against, need_all):
    retries = mission.vehicle.trial_retries
    for attempt in range(retries + 1):
        stem = name if attempt == 0 else f"{name}-retry{attempt}"
        (run.path / "identification").mkdir(exist_ok=True)
        tlog = run.path / "identification" / f"{stem}.tlog"
        flown = fly_one(link, mission, command, tlog, against=against)
        record, y, duration = flown.record, flown.response_deg, flown.duration_s
        finite = np.isfinite(y)
        valid = bool(record.valid) and (bool(np.all(finite)) if need_all else bool(finite.any()))
        reason = record.reason if not record.valid else ("" if valid else "samples missing")
        _save_flight(run, stem, command, y, mission.reference, record, valid, reason)
        if valid:
            trial0 = run.tlog_path(0)
            if name == "reference" and trial0 is not None and tlog.is_file():
                # the valid reference is trial 0: its traffic where every trial's is
                _atomic_write(trial0, tlog.read_bytes())
            return record, y, duration
        if record.stats.get("pilot_took_over"):
            from gcs_ilc.errors import PilotTookOver

            raise PilotTookOver(f"identification, {name} flight: {reason}")
    raise LinkError(f"identification: {retries + 1} invalid {name} flights in a row; giving up")


def prepare_campaign(run: RunFolder, link, on_trial=None, say=print) -> None:
    """Before the learning loop: identify P̂ (``model: identify``) and choose (k, m, n)
    (``compensator: auto``) unless the run already has them; set ``run.mission`` to the
    mission as it will be flown. With a fresh identification, trial 0 (the reference it
    flew) is learned from and committed here."""
    say = say or (lambda *a, **k: None)
    mission = run.mission
    ident = None
    ref = None
    if isinstance(mission.model, IdentifySpec):
        if run.load_state() is not None:
            raise IdentificationError(
                f"{run.path}: committed trials but no {IDENTIFIED_MODEL}: not resumable"
            )
        r = mission.reference
        say("identification: flying the reference (trial 0)", flush=True)
        ref = _fly_until_valid(run, link, mission, "reference", r, r, need_all=True)
        data = [idf.TrialData(r - r[0], ref[1] - r[0])]
        labels = ["0"]
        exc = mission.model.excitation
        if exc is not None:
            x = excitation_signal(exc, mission.sample_time_s, mission.safety)
            u = r[0] + x
            say(
                f"identification: flying the excitation (±{exc.amplitude_deg:g} deg, "
                f"{x.size} samples)",
                flush=True,
            )
            _, y, _ = _fly_until_valid(run, link, mission, "excitation", u, u, need_all=False)
            data.insert(0, idf.TrialData(x, y - r[0]))
            labels.insert(0, "excitation")
        ident = idf.identify(data, orders=mission.model.orders, replicates=idf.BOOTSTRAP_REPLICATES)
        band = mission.ilc.band_hz
        for line in format_identification(ident, labels, mission.sample_time_s, band):
            say(line)
        doc = identification_doc(
            ident, labels, mission.sample_time_s, band, "model: identify (campaign)"
        )
        write_json(run.path / IDENTIFIED_MODEL, doc)
        run.mission = resolved_mission(run.path, mission)
        say(model_block(ident.model, "identified from this run's trials"), end="")
    elif (run.path / IDENTIFIED_MODEL).is_file():
        doc = json.loads((run.path / IDENTIFIED_MODEL).read_text())
        say(
            f"model: identified earlier in this run ({IDENTIFIED_MODEL}: orders "
            f"{tuple(doc['orders'])}, held-out fit {doc['held_out_fit_percent']:.3f} %, 2σ band "
            f"at most {100 * doc['band_relative_2sigma_max']:.3g} % of |P̂| over "
            f"0 - {doc['band_hz']:g} Hz); not refitted"
        )
        for line in doc.get("linearity_text", []):
            say(line)
    if (run.path / AUTO_COMPENSATOR).is_file():
        kmn = tuple(json.loads((run.path / AUTO_COMPENSATOR).read_text())["kmn"])
        say(f"compensator: (k, m, n) = {kmn} chosen earlier in this run ({AUTO_COMPENSATOR})")
    if isinstance(run.mission.ilc.compensator, AutoCompensatorSpec):
        orders = cov = boot = None
        p = run.path / IDENTIFIED_MODEL
        if p.is_file():
            doc = json.loads(p.read_text())
            orders, cov = tuple(doc["orders"]), np.asarray(doc["covariance"])
            boot = bootstrap_from_doc(doc)
        resolved, choice = resolve_auto(run.mission, orders, cov, boot)
        write_json(
            run.path / AUTO_COMPENSATOR,
            {
                "kmn": list(choice.kmn),
                "explanation": choice.explain(),
                "candidates": [
                    {
                        "kmn": list(c.kmn),
                        "spectral_radius": c.spectral_radius,
                        "predicted_norm": c.predicted_norm,
                        "worst_norm": c.worst_norm,
                        "eligible": bool(c.eligible),
                        "edge_spectral_radius": None
                        if not np.isfinite(c.edge_spectral_radius)
                        else c.edge_spectral_radius,
                        "robust": bool(c.robust),
                        "note": c.note,
                    }
                    for c in choice.candidates
                ],
            },
        )
        run.mission = resolved
        for line in choice.explain():
            say(line)
    if ident is not None:
        _check_identified(run, say)
        _learn_trial0(run, ref, on_trial)
    elif (run.path / IDENTIFIED_MODEL).is_file() and run.load_state() is None:
        _check_identified(run, say)  # stopped between the fit and trial 0: the same refusal


def _check_identified(run: RunFolder, say) -> None:
    from gcs_ilc.checks import format_report, run_checks

    report = run_checks(run.mission)
    say("check of the design on the identified model:")
    say(format_report(report), flush=True)
    if not report.ok:
        raise SafetyAbort("the design on the identified model fails its check; not learning")


def _learn_trial0(run: RunFolder, ref, on_trial) -> None:
    from gcs_ilc.laws import build_design, learning_law

    mission = run.mission
    record, y, duration = ref
    r = mission.reference
    e = r - y
    law = learning_law(mission, build_design(mission))
    state = initial_state(r.size)
    update = learn(law, state, e)
    extra = {"duration_s": round(duration, 6), "eq6": update.eq6, "identification": True}
    if record.stats:
        extra["link"] = {
            k: v for k, v in record.stats.items() if isinstance(v, bool | int | float | str)
        }
    result = TrialResult(
        trial=0,
        iteration=0,
        valid=True,
        reason="",
        error_norm=update.error_norm,
        law_terms=0,
        converged=update.converged,
        law_updated=update.law_updated,
        time_s=np.asarray(mission.time_s),
        reference_deg=r,
        command_deg=r.copy(),
        response_deg=y,
        error_deg=e,
        vehicle_time_ms=np.asarray(record.vehicle_time_ms),
        notes=update.notes,
        extra=extra,
    )
    progress = CampaignProgress(next_trial=1, retries=0, best_norm=update.error_norm)
    run.commit_trial(result, update.state, progress)
    if on_trial:
        on_trial(result)


def identify_command(args) -> int:
    """``gcs-ilc identify``: fit, print, and optionally --plot / --write (exit 0 / 2)."""
    try:
        trials = parse_trials(args.trials) if args.trials is not None else None
    except ValueError as exc:
        print(f"gcs-ilc: --trials: {exc}", file=sys.stderr)
        return 2
    orders = None
    if args.orders is not None:
        parts = args.orders.split(",")
        if len(parts) != 3 or not all(p.strip().isdigit() for p in parts) or int(parts[1]) < 1:
            print(
                f"gcs-ilc: --orders: expected na,nb,nk (integers, nb >= 1), got {args.orders!r}",
                file=sys.stderr,
            )
            return 2
        orders = tuple(int(p) for p in parts)
    run = RunFolder.open(args.run_dir)
    try:
        ident, labels = identify_run(run, trials, orders)
    except IdentificationError as exc:
        print(f"gcs-ilc: {run.path}: {exc}", file=sys.stderr)
        return 2
    m = run.mission
    print(f"run {run.path} (mission {m.name}, {m.sample_time_s:g} s samples)")
    simulated = run.meta.get("command") == "simulate" or run.meta.get("connection") == "sitl"
    if simulated and m.sitl.noise_frozen and m.sitl.noise_std_deg > 0 and len(labels) > 1:
        print(
            "note: this run's simulated noise is frozen (the same in every trial), so the "
            "learned commands of later trials are correlated with their own noise and bias "
            "the fit; trial 0 (and an excitation) alone are free of it: --trials 0"
        )
    for line in format_identification(ident, labels, m.sample_time_s, m.ilc.band_hz):
        print(line)
    comment = (
        f"identified by gcs-ilc identify from {run.path.name} (trials {compact(labels)}), "
        f"held-out fit {ident.held_out_fit_percent:.2f} %"
    )
    block = model_block(ident.model, comment)
    print(block, end="")
    if args.plot is not None:
        others = []
        if isinstance(m.model, FilterSpec):
            others.append(("the run's model", m.model.num, m.model.den))
        if simulated:
            others.append(
                ("sitl.plant (the simulated vehicle)", m.sitl.plant.num, m.sitl.plant.den)
            )
        fig = bode_figure(
            ident.model, m.sample_time_s, m.ilc.band_hz, others, comment, ident.bootstrap
        )
        try:
            args.plot.mkdir(parents=True, exist_ok=True)
            path = args.plot / "identified-bode.png"
            fig.savefig(path, format="png", dpi=110)
        except OSError as exc:
            print(
                f"gcs-ilc: --plot: expected a writable folder, got {exc.filename}: {exc.strerror}",
                file=sys.stderr,
            )
            return 2
        print(f"wrote {path}")
    if args.write is not None:
        write_model_into(args.write, ident.model, comment)
        print(f"wrote the model into {args.write}")
    return 0


__all__ = [
    "excitation_signal",
    "format_identification",
    "identification_doc",
    "bootstrap_from_doc",
    "bootstrap_lines",
    "identify_command",
    "identify_run",
    "model_block",
    "parse_trials",
    "prepare_campaign",
    "replace_model_block",
    "resolve_auto",
    "stand_in",
    "trial_data",
    "validate_design",
    "write_model_into",
]
