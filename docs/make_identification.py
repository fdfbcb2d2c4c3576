"""Regenerate docs/identification.md: designing from an identified P̂ against the paper's.

    python docs/make_identification.py

Every number in the page comes from this script, through the product's own commands run
in-process (``gcs-ilc simulate`` and ``gcs-ilc identify``): scenarios 2 and 3 as shipped
(L and Δ on the paper's P̂ of eq. (21), the vehicle eq. (20), frozen 0.02 deg noise), and the
same missions with ``--set model=identify`` (P̂ fitted from trial 0), 15 trials each.
"""

from __future__ import annotations

import contextlib
import io
import json
import platform
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from gcs_ilc.cli import main as gcs_ilc  # noqa: E402
from gcs_ilc.core import identify as idf  # noqa: E402
from gcs_ilc.core.blas import one_blas_thread  # noqa: E402
from gcs_ilc.core.identify import freqresp_band  # noqa: E402
from gcs_ilc.identification import identify_run, resolve_auto  # noqa: E402
from gcs_ilc.mission import FilterSpec, load_mission  # noqa: E402
from gcs_ilc.runs import AUTO_COMPENSATOR, IDENTIFIED_MODEL, RunFolder  # noqa: E402

TRIALS = 15
SCENARIOS = {2: "paper_scenario2.yaml", 3: "paper_scenario3.yaml"}
DESIGNS = ("none", "1", "2", "3", "4", "auto")
EQ20 = (np.array([0.0, 0.01241]), np.array([0.9829, -1.775, 0.8041]))
TS = 0.1


def simulate(mission: Path, out: Path, *overrides: str) -> RunFolder:
    """The run; exit 1 only where the design on the identified model failed its check (the
    campaign then stops before learning, and the table says so)."""
    argv = ["simulate", str(mission), "--out", str(out), "--quiet", "--trials", str(TRIALS)]
    for o in overrides:
        argv += ["--set", o]
    err = io.StringIO()
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(err):
        code = gcs_ilc(argv)
    if code != 0 and not (code == 1 and "fails its check" in err.getvalue()):
        raise SystemExit(f"simulate {mission.name} {overrides} exited {code}: {err.getvalue()}")
    return RunFolder.open(out)


def refused(run: RunFolder) -> bool:
    return run.load_state() is None


def compensator_override(design: str) -> str:
    if design in ("none", "auto"):
        return f"ilc.compensator={design}"
    return f"ilc.compensator={{design: {design}}}"


def summary(run: RunFolder):
    if refused(run):
        return None, float("nan")
    trials = [t for t in run.trials() if t.valid]
    first = next((t.trial for t in trials if t.converged), None)
    return first, trials[-1].error_norm


def label(design: str, paper: RunFolder, identified: RunFolder) -> str:
    if design == "none":
        return "traditional ILC"
    if design == "auto":
        kmn = [
            tuple(json.loads((r.path / AUTO_COMPENSATOR).read_text())["kmn"])
            for r in (paper, identified)
        ]
        return f"`auto`: chose (k, m, n) = {kmn[0]} on eq. (21), {kmn[1]} on the fit"
    return f"design {design}"


def relative_errors(model_num, model_den):
    num, den = EQ20[0] / EQ20[1][0], EQ20[1] / EQ20[1][0]
    coef = np.concatenate([np.abs(np.asarray(model_den)[1:] - den[1:]) / np.abs(den[1:])])
    coef = np.concatenate([coef, [abs(model_num[1] - num[1]) / abs(num[1])]])
    return coef


BAND_W = 2 * np.pi * np.linspace(0.005, 1.0, 400) * TS


def response(num, den, w=BAND_W):
    zinv = np.exp(-1j * w)
    return np.polyval(np.asarray(num)[::-1], zinv) / np.polyval(np.asarray(den)[::-1], zinv)


def band_error(ident_model):
    G_true = response(*EQ20)
    G, sd = freqresp_band(ident_model, BAND_W)
    return float(np.max(np.abs(G - G_true) / np.abs(G_true))), float(np.max(2 * sd / np.abs(G)))


EQ21 = (np.array([0.0, 0.01241]), np.array([0.7175, -1.292, 0.587]))
YAW_LIMITS = (0, 200, 10, 8, 6, 4)  # deg/s; 0 = off, 200 = PX4's MC_YAWRATE_MAX default


TOLERANCE_SHOWN = [0.0]
SHOWN_ORDERS = ((1, 1, 1), (2, 1, 0), (2, 1, 1), (2, 2, 1), (3, 1, 1), (3, 2, 1))


def order_table(ident) -> list[str]:
    """Rows of the order selection: held-out fit and RMS of some candidates."""
    by = {s.orders: s for s in ident.scores}
    best = min(s.held_out_rms_deg for s in ident.scores if s.stable)
    rows = []
    for o in SHOWN_ORDERS:
        sc = by[o]
        verdict = (
            "chosen"
            if o == ident.model.orders
            else (
                "rejected: held-out RMS beyond the tolerance"
                if sc.held_out_rms_deg > (1 + ident.tolerance) * best
                else "within the tolerance, more parameters"
            )
        )
        if not sc.stable:
            verdict = "rejected: unstable"
        rows.append(
            f"| {o} | {sc.held_out_fit_percent:.3f} % | {sc.held_out_rms_deg:.5f} | "
            f"{sc.held_out_rms_deg / best:.4f} | {verdict} |"
        )
    return rows


def fly_px4(mission: Path, out: Path, limit: float) -> RunFolder:
    """Trial 0 of the mission flown by ``gcs-ilc fly`` against the embedded sitl-mock with the
    px4 personality (stream transport, from the ground) and MC_YAWRATE_MAX = ``limit``."""
    argv = ["fly", str(mission), "--out", str(out), "--quiet", "--trials", "1"]
    for o in (
        "sitl.autopilot=px4",
        f"sitl.yaw_rate_limit_deg_s={limit:g}",
        "vehicle.transport=stream",
        "vehicle.start=takeoff",
        "vehicle.takeoff_altitude_m=3",
    ):
        argv += ["--set", o]
    err = io.StringIO()
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(err):
        code = gcs_ilc(argv)
    if code != 0:
        raise SystemExit(f"fly {mission.name} limit {limit} exited {code}: {err.getvalue()}")
    return RunFolder.open(out)


def boot_radius(ident) -> float:
    """The residual bootstrap's widest 90 % radius |ΔP/P̂| over 0-1 Hz."""
    return float(np.max(idf.bootstrap_band(ident.model, ident.bootstrap, BAND_W).radius))


def auto_on(mission_path: Path, ident):
    """``compensator: auto`` on the mission with this fit as its model, judged on the fit's
    bootstrap band: (chosen (k, m, n), candidates dropped for robustness)."""
    m = load_mission(mission_path)
    mission = replace(m, model=FilterSpec(tuple(ident.model.num), tuple(ident.model.den)))
    with one_blas_thread():
        _, choice = resolve_auto(
            mission, ident.model.orders, ident.model.covariance, ident.bootstrap
        )
    dropped = [c.kmn for c in choice.candidates if c.spectral_radius <= 1 + 1e-6 and not c.robust]
    return choice.kmn, dropped


PX4_BAND = {}  # limit -> (bootstrap radius, block, the fit's largest error from eq. (20))


def px4_rows(tmp: Path) -> list[str]:
    rows = []
    mission = ROOT / "missions" / SCENARIOS[2]
    for limit in YAW_LIMITS:
        run = fly_px4(mission, tmp / f"px4-{limit}", limit)
        ident, labels = identify_run(run, [0])
        m, t, lin = ident.model, ident.tests, ident.linear
        kmn, dropped = auto_on(mission, ident)
        fit_err, band = band_error(m)
        PX4_BAND[limit] = (boot_radius(ident), ident.bootstrap.block_samples, fit_err)
        white_band = band / np.sqrt(ident.band_inflation)
        if lin.holds_everywhere:
            where = (
                f"everywhere the data went (up to {lin.rate_ok_deg_per_sample / TS:.3g} deg/s, "
                f"{lin.deviation_ok_deg:.3g} deg)"
            )
            prefix_err = "-"
        elif lin.prefix_samples is None:
            where, prefix_err = "nowhere", "-"
        else:
            T = lin.prefix_samples
            stop = (
                "never leaves the data"
                if lin.departure is None
                else f"stops near {lin.vehicle_rate_at_departure_deg_per_sample / TS:.3g} deg/s "
                f"(at {lin.departure[1] * TS:.3g} s)"
            )
            where = f"first {T * TS:.3g} s ({T} samples); {stop}"
            prefix_err = f"{band_error(lin.model)[0]:.2e}"
        rows.append(
            f"| {'off' if limit == 0 else f'{limit:g}'} | {m.orders} | "
            f"{ident.held_out_fit_percent:.2f} % | {t.white_p:.2g} | {t.independent_p:.2g} | "
            f"{100 * white_band:.3g} % | {100 * band:.3g} % | "
            f"{100 * boot_radius(ident):.3g} % ({ident.bootstrap.block_samples}) | {where} | "
            f"{prefix_err} | {ident.excluded_samples} | {kmn}; "
            + (", ".join(map(str, dropped)) if dropped else "none")
            + " |"
        )
    return rows


COVERAGE_SEEDS = 40


def coverage_rows() -> tuple[list[str], dict]:
    """Empirical coverage of the bootstrap band: eq. (20) driven by scenario 2's reference
    (trial 0: what ``model: identify`` fits), fresh white noise, ``COVERAGE_SEEDS`` seeds;
    fitted as ``gcs-ilc identify`` does (orders by the held-out fit, then the bootstrap)."""
    m = load_mission(ROOT / "missions" / SCENARIOS[2])
    r = np.asarray(m.reference, dtype=float)
    u = r - r[0]
    num, den = EQ20
    y_lin = np.asarray(response_time(num, den, u))
    G_true = response(*EQ20)
    rows, cpu = [], {}
    for noise in (0.02, 0.1):
        radius, mag, phase, every, whole, orders_ok, secs = [], [], [], [], 0, 0, []
        for seed in range(COVERAGE_SEEDS):
            rng = np.random.default_rng([seed, 20])
            data = [idf.TrialData(u, y_lin + rng.normal(0.0, noise, u.size))]
            with one_blas_thread():
                ident = idf.identify(data, replicates=0)
                t0 = time.process_time()
                boot = idf.bootstrap(ident.model, data, idf.BOOTSTRAP_REPLICATES)
                secs.append(time.process_time() - t0)
            band = idf.bootstrap_band(ident.model, boot, BAND_W)
            inside = band.inside_radius(G_true)
            radius.append(inside)
            mag.append((np.abs(G_true) >= band.mag_lo) & (np.abs(G_true) <= band.mag_hi))
            ph = np.degrees(np.angle(band.G)) + np.degrees(np.angle(G_true / band.G))
            phase.append((ph >= band.phase_lo_deg) & (ph <= band.phase_hi_deg))
            every.append(band.contains(G_true))
            whole += bool(np.all(inside))
            orders_ok += ident.model.orders == (2, 1, 1)
        cpu[noise] = (float(np.median(secs)), float(np.max(secs)))
        rows.append(
            f"| {noise:g} | {COVERAGE_SEEDS} x {BAND_W.size} | {orders_ok} | "
            f"{100 * np.mean(radius):.1f} % | {100 * np.mean(mag):.1f} % | "
            f"{100 * np.mean(phase):.1f} % | {100 * np.mean(every):.1f} % | "
            f"{whole} of {COVERAGE_SEEDS} | {cpu[noise][0]:.2f} s ({cpu[noise][1]:.2f} s) |"
        )
    return rows, cpu


def response_time(num, den, u):
    from scipy import signal

    return signal.lfilter(np.asarray(num, float), np.asarray(den, float), u)


def main() -> None:
    lines = [
        "# Designing from an identified model",
        "",
        "Generated by `python docs/make_identification.py` (do not edit by hand). "
        f"Python {platform.python_version()}, numpy {np.__version__}.",
        "",
        "A user with a real vehicle has no P̂. With `model: identify` the campaign flies the",
        "reference (trial 0), fits an output-error model to it (`gcs_ilc/core/identify.py`: least",
        "squares, then instrumental variables, then the prediction-error minimum of the",
        "simulated-output residual; orders chosen on held-out samples), designs L and Δ on the",
        "fit, prints the design's `check`, and goes on learning from trial 0. Below, the paper's",
        "scenarios 2 and 3 as shipped (L and Δ designed on the paper's P̂ of eq. (21); the vehicle",
        "is eq. (20); frozen measurement noise of 0.02 deg), beside the same missions with",
        f"`--set model=identify`; {TRIALS} trials (0-{TRIALS - 1}) each. *First convergence* is "
        "the",
        "first trial at which the mission's convergence rule (eq. (6)) held; *final / trad.* is",
        "the last trial's error norm over traditional ILC's with the same model.",
        "",
    ]
    ident_rows, fr_errors = [], []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for sc, name in SCENARIOS.items():
            mission = ROOT / "missions" / name
            lines += [
                f"## Scenario {sc} (`missions/{name}`)",
                "",
                "| design | P̂ of eq. (21): first convergence | final error | final / trad. "
                "| identified P̂: first convergence | final error | final / trad. |",
                "|---|---|---|---|---|---|---|",
            ]
            results = {}
            for source in ("paper", "identify"):
                for design in DESIGNS:
                    extra = ("model=identify",) if source == "identify" else ()
                    out = tmp / f"s{sc}-{source}-{design}"
                    run = simulate(mission, out, compensator_override(design), *extra)
                    results[source, design] = (run, *summary(run))
            for design in DESIGNS:
                cells = [label(design, results["paper", design][0], results["identify", design][0])]
                for source in ("paper", "identify"):
                    run, first, final = results[source, design]
                    trad = results[source, "none"][2]
                    if refused(run):
                        cells += ["refused: the check predicts a final error that grows", "-", "-"]
                        continue
                    cells += [
                        "never" if first is None else str(first),
                        f"{final:.4g}",
                        f"{final / trad:.3f}",
                    ]
                lines.append("| " + " | ".join(cells) + " |")
            doc = json.loads((results["identify", "none"][0].path / IDENTIFIED_MODEL).read_text())
            auto = json.loads((results["identify", "auto"][0].path / AUTO_COMPENSATOR).read_text())
            expanding = [
                tuple(c["kmn"]) for c in auto["candidates"] if c["spectral_radius"] > 1 + 1e-6
            ]
            not_robust = [
                tuple(c["kmn"])
                for c in auto["candidates"]
                if c["spectral_radius"] <= 1 + 1e-6 and not c.get("robust", True)
            ]
            boot = doc["bootstrap"]
            lines += [
                "",
                f"`auto` on the fit: scored over the model and the residual-bootstrap models on "
                f"the edge of the band (the widest 90 % radius {100 * boot['radius_max']:.3g} % "
                f"of |P̂|, at {boot['radius_max_at_hz']:.3g} Hz); excluded because their updates "
                f"expand the error on the model: {', '.join(map(str, expanding)) or 'none'}; "
                "dropped for robustness (not expanding on the model, expanding on a plant of the "
                f"band): {', '.join(map(str, not_robust)) or 'none'}; chose {tuple(auto['kmn'])}.",
                f"Identified from trial 0: orders (na, nb, nk) = {tuple(doc['orders'])} "
                f"({doc['chosen_by']}), held-out fit {doc['held_out_fit_percent']:.3f} % on "
                f"{doc['held_out']}, residual std {doc['noise_std_deg']:.4g} deg; "
                f"num = {[float(f'{v:.6g}') for v in doc['num']]}, "
                f"den = {[float(f'{v:.6g}') for v in doc['den']]} "
                "(eq. (20) normalised: num = [0, 0.0126259], den = [1, -1.80588, 0.818089]).",
                "",
            ]
        # identification accuracy with fresh noise: trial 0 alone (what model: identify uses)
        # and trials 0-1 of the shipped design (what `gcs-ilc identify RUN --trials 0,1` uses)
        mission = ROOT / "missions" / SCENARIOS[2]
        for noise in (0.02, 0.1):
            out = tmp / f"noise-{noise}"
            run = simulate(
                mission,
                out,
                f"sitl.noise_std_deg={noise}",
                "sitl.noise_frozen=false",
                "ilc.convergence=plateau",
            )
            for trials in ([0], [0, 1]):
                ident, _ = identify_run(run, trials)
                if noise == 0.1 and trials == [0, 1]:
                    order_rows = order_table(ident)
                    TOLERANCE_SHOWN[0] = ident.tolerance
                m = ident.model
                coef = relative_errors(m.num, m.den)
                fr, band = band_error(m)
                fr_errors.append(fr)
                ident_rows.append(
                    f"| {noise:g} | {', '.join(map(str, trials))} | {m.orders} | "
                    f"{ident.held_out_fit_percent:.3f} % | "
                    + " | ".join(f"{c:.2e}" for c in coef)
                    + f" | {fr:.2e} | {band:.2e} |"
                )
        px4 = px4_rows(tmp)
    cov_rows, cpu = coverage_rows()
    g20, g21 = response(*EQ20), response(*EQ21)
    err21 = float(np.max(np.abs(g21 - g20) / np.abs(g20)))
    lines += [
        "## How close the fit is to eq. (20)",
        "",
        "Scenario 2's first trials with fresh measurement noise (seed 1), fitted by",
        "`gcs-ilc identify RUN --trials …` with the orders chosen by the held-out fit. Relative",
        "errors of the coefficients (normalised to den[0] = 1), the largest relative error of the",
        "frequency response over 0-1 Hz, and the largest relative width of the fit's own 2σ",
        "band there (from the parameter covariance, propagated to the frequency response).",
        "The tests (`tests/core/test_identify.py`) hold these to 0.2 % (coefficients) and 0.3 %",
        "(frequency response) at 0.02 deg, 1 % and 1 % at 0.1 deg, with the truth inside the",
        "3σ band, on three seeds each, and check that the plain least-squares fit is off by more",
        "than ten times as much.",
        "",
        "| noise (deg) | trials | orders | held-out fit | a1 | a2 | b1 | max rel. error of P̂(e^jw) "
        "| max rel. 2σ band |",
        "|---|---|---|---|---|---|---|---|---|",
        *ident_rows,
        "",
        "## A wrong order is rejected by the held-out fit",
        "",
        "The 0.1 deg run above, trials 0 and 1: every candidate order is fitted on trial 0 and",
        "scored on trial 1 (held out); the fewest parameters whose held-out RMS is within",
        f"{100 * TOLERANCE_SHOWN[0]:.1f} % (two standard errors of an RMS from that many samples) "
        "of the best win.",
        "",
        "| orders (na, nb, nk) | held-out fit | held-out RMS (deg) | / best | |",
        "|---|---|---|---|---|",
        *order_rows,
        "",
        "## Where the linear model stops: sitl-mock's px4 personality with a yaw-rate limit",
        "",
        "Trial 0 of scenario 2 (the reference alone: ramps of 6, 10 and 2 deg/s; frozen noise",
        "0.02 deg) flown by `gcs-ilc fly` against sitl-mock's px4 personality (stream transport,",
        "from the ground) with `sitl.yaw_rate_limit_deg_s` = MC_YAWRATE_MAX, which the mock",
        "applies to the heading after P(z) = eq. (20) (docs/autopilots.md), then",
        "`gcs-ilc identify RUN --trials 0`. The fit's residuals are tested for whiteness",
        "(Ljung-Box) and for independence of the command (cross-correlation χ²); each rejects",
        "below p = 0.01. When one rejects, the 2σ band is widened by the residuals' correlation",
        "(the smallest multiple of the white-noise covariance that covers the Newey-West",
        "sandwich), and the longest prefix of the trial (from rest) that a linear model fits with",
        "white residuals says where the linear model holds; *stops near* is the vehicle's heading",
        "rate where that prefix model first leaves the data by 4 residual std. *Prefix model vs",
        "eq. (20)*: the largest relative error of that prefix model's frequency response over",
        "0-1 Hz. *Samples left out*: where the linear model stops in rate saturation, the",
        "columns before it are of a refit without the samples from the first one after the",
        "verified prefix whose linear response outruns the rate the model held at (and from the",
        "departure at the latest) to the trial's end; the refit is skipped when fewer than 48",
        "samples would remain (the fit over all the data is kept, 0 left out). At a limit the",
        "reference only just reaches (6 deg/s against its 6 deg/s ramp) the cut used to fall",
        "inside the verified prefix, where the model's rate grazes the noisy vehicle rate, and",
        "left too few samples: nothing was left out. It now starts after the prefix.",
        "",
        "*Bootstrap radius*: the residual bootstrap's widest 90 % radius |ΔP/P̂| over 0-1 Hz",
        "(see the next section), with its block length in samples. *auto*: `compensator: auto`",
        "on scenario 2 with this fit as the model, judged on its bootstrap band: the (k, m, n) it",
        "chose; then the candidates it dropped for robustness (their updates do not expand the",
        "error on the fit but do on a bootstrap model at the band's edge).",
        "",
        "| MC_YAWRATE_MAX (deg/s) | orders | held-out fit | white p | independent p "
        "| 2σ band (white residuals) | 2σ band (as reported) | bootstrap radius (block) "
        "| linear model holds | prefix model vs eq. (20) | samples left out | auto: chosen; "
        "dropped |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
        *px4,
        "",
        "Without a limit (off, or PX4's default 200 deg/s, far above the 10 deg/s the reference",
        "asks) the residuals are noise and the model is verified up to the rates the trial",
        "reached. With a limit the reference reaches (10, 8 and 6 deg/s), the samples in and",
        "after saturation are left out and the refit's residuals are white again: at 10 and 8",
        "deg/s a (2, 1, 1) model with a 0.44-0.51 % band; at 6 deg/s only the first 55 samples",
        "remain, a ramp at the limit, which pin a model down poorly (orders (2, 2, 2), a 6.6 %",
        "band, and it says so). At 4 deg/s fewer than 48 samples come before saturation: the fit",
        "over the whole trial is kept, a poor linear approximation whose band, widened for the",
        "correlated residuals, is still narrow: a band from the data can only say how well the",
        "data pin down *this* (wrong) model, so `identify` says in words that the linear model",
        "does not hold, over which first seconds it does, and the heading rate at which it stops",
        "(the limit itself, to the noise). How well the prefix model is pinned down depends on how",
        "long the prefix is: 12-14 s give eq. (20) back within 0.3 %, 3.1 s at 4 deg/s do not.",
        "The bootstrap radius widens the same way: "
        f"{100 * PX4_BAND[0][0]:.2g} % without a limit, {100 * PX4_BAND[6][0]:.2g} % at 6 deg/s,",
        f"{100 * PX4_BAND[4][0]:.2g} % at 4 deg/s, where the correlated residuals lengthen its "
        f"blocks to {PX4_BAND[4][1]} samples",
        f"(from {PX4_BAND[0][1]}). It too says how well the data pin down the fitted structure, "
        "not how far that",
        f"structure is from the vehicle: at 4 deg/s eq. (20) is {100 * PX4_BAND[4][2]:.0f} % "
        "of |P| from the fit, far outside",
        "the radius; the residual tests and the linear range are what say the model is wrong.",
        "A campaign with `model: identify` on such a vehicle should keep its",
        "learned commands below that rate (`safety.max_learning_rate_deg_s` bounds only s_j's",
        "rate, not the response's).",
        "",
        "## The uncertainty band: a residual bootstrap",
        "",
        "`gcs-ilc identify` and `model: identify` refit the chosen structure on "
        f"{idf.BOOTSTRAP_REPLICATES} resampled",
        "data sets, y* = ŷ + η·r: r the fit's residual, η = ±1, one sign per block of",
        "consecutive samples (a dependent wild bootstrap). A sign flip keeps each residual at",
        "its sample, so a model error that comes with a part of the command (a rate limit's,",
        "with the fast ramps) stays with it, which moving blocks to other times would lose; one",
        "sign per block keeps the residual's autocorrelation within the block, so coloured",
        "residuals move the refits as much as they move the fit. The block is N^(1/3) samples",
        "(7 for 251) or the residual's correlation length if longer, a quarter of the trial at",
        "most. The seed is a hash of the data: the same data give the same band. Per frequency:",
        "the 5-95 % range of |P̂| and of the phase over the refits, and the radius |ΔP/P̂| that",
        "holds 90 % of them. `compensator: auto` judges robustness on the refits themselves (the",
        "ones at the edge of their 90 % region, farthest along each principal axis).",
        "",
        f"Coverage: eq. (20) driven by scenario 2's reference (trial 0), fresh white noise, "
        f"{COVERAGE_SEEDS} seeds per",
        "noise level, fitted as `identify` does (orders by the held-out fit); the truth counted at",
        f"{BAND_W.size} frequencies over 0-1 Hz for each seed. Three parameters set the whole",
        "curve, so a seed's frequencies are in or out together: the counts have the precision of",
        f"about {COVERAGE_SEEDS} draws (±5 % for a 90 % rate), not of the number of pairs. *CPU*:",
        f"process time of the {idf.BOOTSTRAP_REPLICATES} refits on one BLAS thread, median "
        "(largest) over the seeds, on this",
        "machine (a shared 2-core Xeon, loaded by other work while it ran).",
        "",
        "| noise (deg) | seeds x frequencies | orders (2, 1, 1) chosen | inside the 90 % radius "
        "| |P| inside 5-95 % | phase inside 5-95 % | all three | seeds inside at every "
        "frequency | CPU of the bootstrap |",
        "|---|---|---|---|---|---|---|---|---|",
        *cov_rows,
        "",
        "The nominal rate is 90 % for each of the radius, |P| and phase; all three at once is",
        "lower. A percentile bootstrap of a 251-sample fit tends to cover a little less than its",
        "nominal rate; `tests/core/test_identify_band.py` asserts 60 % inside the radius over 8",
        "fixed seeds at each noise level (4 or fewer of 8 seeds inside happen with probability",
        "0.5 % at a 90 % rate, 2 % at 85 %), and that the radius is within a factor two of the",
        "linearised band's (1.52-1.645 times its rms for Gaussian errors).",
        "",
        "## Using it",
        "",
        "- `gcs-ilc identify RUN_DIR [--trials 0,1] [--orders 2,1,1] [--write MISSION] "
        "[--plot DIR]`",
        "  fits any run folder (flown or simulated) from the recorded commands and the headings",
        "  the vehicle reported (missing samples are left out; each trial is the zero-state",
        "  response from rest at r[0]). It prints the order table (each candidate fitted without",
        "  the held-out data and scored on it), the coefficients with 2σ, poles, the held-out",
        "  fit, the residual tests and where the linear model holds, the frequency response",
        "  with its 2σ band and the residual bootstrap's band, and a `model:` block; `--write`"
        " replaces",
        "  the mission's `model:` with it (every other line kept, a comment saying where it came",
        "  from); `--plot` draws the Bode plot with the band.",
        "- `model: identify` (or `model: {identify: {orders: [na, nb, nk], excitation:",
        "  {amplitude_deg: A, duration_s: D, hold_s: H}}}`) in a mission: the campaign does it",
        "  itself before learning; the run keeps `identified_model.json` (model, covariance,",
        "  held-out fit, order table, frequency response), `identification/` (the flights it",
        "  used) and, with `compensator: auto`, `auto_compensator.json`. The report shows both;",
        "  `resume` reuses them.",
        "",
        "## What the tables say",
        "",
        "- The paper's P̂ (eq. (21)) is off the vehicle (eq. (20)) by up to "
        f"{100 * err21:.0f} % of |P(e^jw)| over",
        f"  0-1 Hz; every fit below is within {100 * max(fr_errors):.2g} %. Designed on eq. (21), "
        "L = P̂⁻¹ is far from the",
        "  vehicle's inverse and traditional ILC converges late; designed on the fit of trial 0,",
        "  it converges by trial 3 and the compensation term of design 2 removes most of what",
        "  traditional ILC leaves.",
        "- `compensator: auto` scores candidates by their worst predicted final error over the",
        "  model and the residual-bootstrap models at the edge of the band",
        "  (`gcs_ilc/core/choose.py`), among those whose update map does not expand the error on",
        "  the model nor on any of those plants (without a bootstrap: the plants 2σ away along",
        "  each principal axis of the parameter covariance).",
        "- Frozen noise also biases fits over several learning trials (each trial's command",
        "  depends on the previous trial's noise, which is the same as its own); trial 0 (and an",
        "  excitation trial) are free of it, and with fresh noise, as on a real vehicle, so are",
        "  later trials. `gcs-ilc identify` says so when a simulated run's noise is frozen.",
        "",
    ]
    (ROOT / "docs" / "identification.md").write_text("\n".join(lines))
    print("wrote docs/identification.md")


if __name__ == "__main__":
    main()
