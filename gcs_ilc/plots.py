"""Figures of a campaign and of a design (matplotlib, headless, PNG).

Built on the object-oriented :class:`matplotlib.figure.Figure` API with the Agg canvas: no
pyplot, no global figure state, no display needed. Every ``make_*_figure`` returns the Figure
so that callers (and tests) can inspect what is drawn before it is saved.

Run figures (the paper's Figs. 4-6, plus the error spectrum):

- ``error-norms.png``     ||e_j||_2 per trial; law updates, converged and invalid trials marked;
                          traditional ILC on the nominal model and ||Γe_0|| as references (Fig. 4)
- ``tracking.png``        reference and response of the first, each converged and the last trial
                          (Fig. 5)
- ``errors.png``          the error signal of the same trials (Fig. 6)
- ``error-spectrum.png``  amplitude spectrum of the error of the converged trials against Q's
                          cutoff and |Q|: what lies above the cutoff, the learning cannot reach
- ``error-rms-max.png``   RMS and max |e| per trial (deg): the numbers read at a glance
- ``command.png``         the learned command (the next trial's, from state.npz) and the last
                          flown one against the mission's safety bounds: |u - r|, |s| and the
                          rate of s; the first thing to look at before flying a learned command
- ``error-norms-overlay.png`` (several runs) their error norms per trial, one line per run

Design figures (``gcs-ilc check --plot DIR``): ``bode-P-Q-L.png`` (Fig. 2) and
``bode-Lambda-Gamma-Omega.png`` (Fig. 7).

Plotting only reads the run folder. Figures go to ``-o DIR`` or, by default, to
``./plots/<run folder name>/``; a destination inside a run folder is refused.
"""

from __future__ import annotations

import io
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator

from gcs_ilc.checks import MAX_LIFTED_SAMPLES, predicted_final_errors
from gcs_ilc.core import design as dz
from gcs_ilc.core.learning import initial_state, learn
from gcs_ilc.errors import GcsIlcError, RunFolderError
from gcs_ilc.laws import Design, build_design, initial_error, learning_law
from gcs_ilc.mission import LowpassSpec, Mission
from gcs_ilc.runs import RunFolder, TrialResult

DEFAULT_PLOT_ROOT = Path("plots")
FIGSIZE_IN = (8.0, 4.8)
DPI = 100
MAX_SELECTED_TRIALS = 8
RUN_FIGURES = ("error-norms", "error-rms-max", "tracking", "errors", "error-spectrum", "command")
OVERLAY_FIGURE = "error-norms-overlay"
BODE_FIGURES = ("bode-P-Q-L", "bode-Lambda-Gamma-Omega")


# --- the run, as the figures see it -------------------------------------------------------
@dataclass(frozen=True)
class RunView:
    """A run folder read once: its trials and its mission's design."""

    path: Path
    name: str  # the run folder's name (unique, unlike the mission name)
    mission: Mission
    design: Design
    trials: tuple[TrialResult, ...]

    @property
    def valid(self) -> list[TrialResult]:
        return [t for t in self.trials if t.valid]

    @property
    def title(self) -> str:
        if self.name == self.mission.name:
            return f"{self.name}: {self.design.label}"
        return f"{self.name} (mission {self.mission.name}): {self.design.label}"


def load_run(run_dir) -> RunView:
    """Open a run folder read-only (RunFolderError where it is not one)."""
    run = run_dir if isinstance(run_dir, RunFolder) else RunFolder.open(run_dir)
    return RunView(
        path=run.path,
        name=run.path.resolve().name,
        mission=run.mission,
        design=build_design(run.mission),
        trials=tuple(run.trials()),
    )


def _as_view(run) -> RunView:
    return run if isinstance(run, RunView) else load_run(run)


def _figure(size=FIGSIZE_IN) -> Figure:
    fig = Figure(figsize=size, dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _title(ax, text: str) -> None:
    """The axes' title at its default place, fixed: matplotlib would otherwise measure every
    tick label of the axes and its siblings at each layout pass and draw to see whether top tick
    labels push it up, and none of these figures has any."""
    ax.set_title(text, y=1.0)


_FONTS: dict = {}
_DRAWABLE: dict = {}  # (font file, text) -> the text with '?' for the glyphs that font lacks


def _texts(fig: Figure):
    """The texts that can carry a user's words (titles, axis labels, legends, annotations):
    tick labels are numbers the formatters make, which every font draws."""
    yield from fig.texts
    for ax in fig.axes:
        yield from (ax.title, ax._left_title, ax._right_title)
        yield from (ax.xaxis.label, ax.yaxis.label)
        yield from ax.texts
        legend = ax.get_legend()
        if legend is not None:
            yield from legend.get_texts()
            yield legend.get_title()


def _drawable_text(fig: Figure) -> None:
    """Replace characters the text's font has no glyph for (a mission named in CJK, an emoji)
    by '?': matplotlib would draw an empty box and warn on stderr for each one."""
    from matplotlib import font_manager, ft2font

    for text in _texts(fig):
        s = text.get_text()
        if not s or s.isascii():
            continue
        path = font_manager.findfont(text.get_fontproperties())
        fixed = _DRAWABLE.get((path, s))
        if fixed is None:
            font = _FONTS.get(path) or _FONTS.setdefault(path, ft2font.FT2Font(path))
            fixed = "".join(c if c.isascii() or font.get_char_index(ord(c)) else "?" for c in s)
            _DRAWABLE[(path, s)] = fixed
        if fixed != s:
            text.set_text(fixed)


def _render(fig: Figure, target) -> None:
    """One PNG of ``fig``: the constrained layout computed once and then frozen (savefig with a
    layout engine draws the whole figure twice: once to lay it out, once to paint it). PNG's
    deflate stays at Pillow's level 6: level 1 saved 0.13 of 6 s for 10 % larger files."""
    import matplotlib

    _drawable_text(fig)
    engine = fig.get_layout_engine()
    if engine is not None:
        engine.execute(fig)
        # no engine at all (not "none", whose placeholder still costs savefig its layout draw)
        off = {"figure.autolayout": False, "figure.constrained_layout.use": False}
        with matplotlib.rc_context(off):
            fig.set_layout_engine(None)
    fig.savefig(target, format="png", dpi=DPI)


def save_figure(fig: Figure, path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    _render(fig, path)
    return path


def figure_png(fig: Figure) -> bytes:
    buf = io.BytesIO()
    _render(fig, buf)
    return buf.getvalue()


# --- predictions on the nominal model -----------------------------------------------------
def traditional_ilc_norms(mission: Mission, n_trials: int) -> np.ndarray:
    """||e_j||_2 of traditional ILC (eq. (2), no Δ) on the nominal model, noise-free, for
    trials 0..n_trials-1: e_j = e_0 - P̂ s_j with the mission's Q, L and safety bounds."""
    d = replace(build_design(mission), Delta=None, kmn=None)
    law = learning_law(mission, d)
    e0 = initial_error(mission, d)
    state = initial_state(e0.size)
    norms = []
    for _ in range(int(n_trials)):
        e = e0 - d.model.apply(state.s)
        norms.append(float(np.linalg.norm(e)))
        if not np.all(np.isfinite(e)):
            break
        state = learn(law, state, e).state
    return np.array(norms)


def predicted_gamma_norm(mission: Mission) -> float | None:
    """||e_a|| = ||Γe_0|| on the nominal model for this trial (None when the trial is too long
    for the lifted analysis or the traditional iteration diverges on it)."""
    if mission.n_samples > MAX_LIFTED_SAMPLES:
        return None
    d = build_design(mission)
    if not dz.finite_trial_check(d.model, d.Q, d.L, mission.n_samples).converges:
        return None
    return float(np.linalg.norm(predicted_final_errors(mission, d, updates=0)[1]))


def q_cutoff_hz(mission: Mission, Q=None) -> float | None:
    """Q's cutoff: the mission's ``cutoff_hz`` for a low-pass Q; for an explicit Q, the first
    frequency where |Q| falls 3 dB below |Q(0)| (None where it never does)."""
    q = mission.ilc.Q
    if isinstance(q, LowpassSpec):
        return float(q.cutoff_hz)
    Q = Q if Q is not None else build_design(mission).Q
    nyq = 0.5 / mission.sample_time_s
    f = np.linspace(0.0, nyq, 4001)
    mag = np.abs(Q.freqresp_hz(f, mission.sample_time_s))
    below = np.nonzero(mag <= mag[0] / np.sqrt(2.0))[0]
    if below.size == 0 or mag[0] == 0.0:
        return None
    i = int(below[0])
    if i == 0:
        return 0.0
    target = mag[0] / np.sqrt(2.0)
    # linear interpolation between the last sample above and the first below
    return float(np.interp(target, [mag[i], mag[i - 1]], [f[i], f[i - 1]]))


def selected_trials(trials: Sequence[TrialResult]) -> list[TrialResult]:
    """The first, each converged and the last valid trial (Figs. 5-6), at most
    MAX_SELECTED_TRIALS of them (first and last always kept)."""
    valid = [t for t in trials if t.valid]
    if not valid:
        return []
    picked = [valid[0]] + [t for t in valid if t.converged] + [valid[-1]]
    seen, out = set(), []
    for t in picked:
        if t.trial not in seen:
            seen.add(t.trial)
            out.append(t)
    out.sort(key=lambda t: t.trial)
    if len(out) > MAX_SELECTED_TRIALS:
        idx = np.unique(np.round(np.linspace(0, len(out) - 1, MAX_SELECTED_TRIALS)).astype(int))
        out = [out[i] for i in idx]
    return out


def _converged_word(mission: Mission) -> str:
    """What the markers of converged trials mean: the mission's rule, said as the console and
    the report say it (``converged`` alone is eq. (6) there and in every export)."""
    return "plateau reached" if mission.ilc.convergence == "plateau" else "converged (eq. 6)"


def _trial_label(t: TrialResult, first: int, last: int, mission: Mission | None = None) -> str:
    tags = []
    if t.trial == first:
        tags.append("first")
    if t.converged:
        tags.append(_converged_word(mission) if mission is not None else "converged")
    if t.trial == last:
        tags.append("last")
    tag = ", ".join(tags)
    return f"trial {t.trial}" + (f" ({tag})" if tag else "")


def _mark_invalid(ax, rv, label: str, with_reasons: bool = False) -> None:
    """Marks the invalid trials at the foot of the axes (x in data, y in axes coordinates, gid
    ``invalid``): an invalid trial has no trustworthy figure, so never at a made-up height."""
    invalid = [t for t in rv.trials if not t.valid]
    if not invalid:
        return
    (il,) = ax.plot(
        [t.trial for t in invalid],
        [0.04] * len(invalid),
        "x",
        color="C3",
        ms=10,
        mew=2.5,
        label=label,
        transform=ax.get_xaxis_transform(),
        clip_on=False,
    )
    il.set_gid("invalid")
    if not with_reasons:
        return
    for t in invalid:
        ax.annotate(
            t.reason[:30] or "invalid",
            (t.trial, 0.04),
            xycoords=ax.get_xaxis_transform(),
            textcoords="offset points",
            xytext=(4, 6),
            fontsize=8,
            color="C3",
        )


# --- Fig. 4: error norm per trial ---------------------------------------------------------
def make_error_norm_figure(run, prediction: bool = True) -> Figure:
    """||e_j||_2 per trial (the paper's Fig. 4). Lines (gid) inspected by tests:
    ``measured`` (valid trials), ``invalid``, ``converged``, ``law-updates`` (one vertical
    line per update, between the trial and the next), ``traditional-ilc-prediction`` and
    ``gamma-e0``."""
    rv = _as_view(run)
    fig = _figure()
    ax = fig.add_subplot()
    valid = rv.valid
    x = np.array([t.trial for t in valid], dtype=float)
    y = np.array([t.error_norm for t in valid], dtype=float)
    (line,) = ax.plot(x, y, "o-", color="C0", lw=1.8, ms=5, label="measured ||e_j||")
    line.set_gid("measured")
    conv = [t for t in valid if t.converged]
    if conv:
        (cl,) = ax.plot(
            [t.trial for t in conv],
            [t.error_norm for t in conv],
            "o",
            ms=11,
            mfc="none",
            mec="C2",
            mew=2,
            label=_converged_word(rv.mission),
        )
        cl.set_gid("converged")
    positive = y[np.isfinite(y) & (y > 0)]
    _mark_invalid(ax, rv, "invalid trial (no norm)", with_reasons=True)
    updates = [t for t in rv.trials if t.law_updated]
    for i, t in enumerate(updates):
        vl = ax.axvline(
            t.trial + 0.5,
            color="C1",
            ls="--",
            lw=1.2,
            label="law updated (Δ term added)" if i == 0 else None,
        )
        vl.set_gid("law-updates")
    if prediction and valid:
        pred = traditional_ilc_norms(rv.mission, len(valid))
        (pl,) = ax.plot(
            x[: pred.size],
            pred,
            ":",
            color="0.35",
            lw=1.6,
            label="traditional ILC on the nominal model",
        )
        pl.set_gid("traditional-ilc-prediction")
        ga = predicted_gamma_norm(rv.mission)
        if ga is not None:
            hl = ax.axhline(ga, color="0.55", ls="-.", lw=1.2, label=f"||Γe_0|| = {ga:.4g}")
            hl.set_gid("gamma-e0")
    log = bool(positive.size and np.all(positive > 0))
    _per_trial_axes(ax, rv, log, "tracking error ||e_j||_2 (deg)", "error 2-norm per trial")
    return fig


def _per_trial_axes(ax, rv: RunView, log: bool, ylabel: str, what: str) -> None:
    """The axes of a one-run figure over trials: log y when asked (every value > 0), integer
    trial ticks over every trial flown, grid, legend, the run's title with ``what``."""
    if log:
        ax.set_yscale("log")
    ax.set_xlabel("trial")
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_ylabel(ylabel)
    _title(ax, f"{rv.title}\n{what}")
    if rv.trials:
        ax.set_xlim(-0.5, max(t.trial for t in rv.trials) + 0.5)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=9, loc="upper right")


# --- Figs. 5 and 6: tracking and error of selected trials ----------------------------------
def make_rms_max_figure(run) -> Figure:
    """RMS error ||e_j||_2 / sqrt(N) and max |e_j| per valid trial, in degrees. Lines (gid):
    ``rms``, ``max``; invalid trials marked at the foot (``invalid``)."""
    rv = _as_view(run)
    fig = _figure()
    ax = fig.add_subplot()
    valid = rv.valid
    x = [t.trial for t in valid]
    rms = np.array([t.rms_error_deg for t in valid], dtype=float)
    mx = np.array([t.max_error_deg for t in valid], dtype=float)
    (a,) = ax.plot(x, rms, "o-", color="C0", lw=1.8, ms=5, label="RMS error (deg)")
    a.set_gid("rms")
    (b,) = ax.plot(x, mx, "s--", color="C1", lw=1.4, ms=4, label="max |error| (deg)")
    b.set_gid("max")
    _mark_invalid(ax, rv, "invalid trial")
    both = np.concatenate([rms, mx])
    log = bool(both.size and np.all(np.isfinite(both) & (both > 0)))
    _per_trial_axes(ax, rv, log, "error (deg)", "RMS and max error per trial")
    return fig


def learned_signal(rv: RunView) -> np.ndarray | None:
    """s of the next trial from the run's committed state (None before any trial)."""
    loaded = RunFolder.open(rv.path).load_state()
    return None if loaded is None else loaded[0].s


def make_command_figure(run) -> Figure:
    """The command against the safety bounds, three panels over time: the command u with the
    reference r and the band r ± max_command_deviation_deg (gids ``command-learned``,
    ``command-last``, ``reference``, ``bound-command``); the learning signal s = u - r with
    ± max_learning_signal_deg (``s-learned``, ``s-last``, ``bound-s``); the rate |Δs| / Ts with
    max_learning_rate_deg_s (``rate-learned``, ``rate-last``, ``bound-rate``). "learned" is the
    command the next trial would fly (state.npz), "last" the last valid flown trial's."""
    rv = _as_view(run)
    m, safety = rv.mission, rv.mission.safety
    t = np.asarray(m.time_s)
    r = np.asarray(m.reference, dtype=float)
    fig = _figure((8.0, 7.2))
    ax_u, ax_s, ax_rate = fig.subplots(3, 1, sharex=True)
    curves = []
    s_next = learned_signal(rv)
    if s_next is not None:
        curves.append(("learned", "learned (next trial)", s_next, "C0", "-"))
    if rv.valid:
        last = rv.valid[-1]
        curves.append(
            ("last", f"trial {last.trial} (last flown)", last.command_deg - r, "C1", "--")
        )
    (rl,) = ax_u.plot(t, r, color="k", lw=1.2, label="reference r")
    rl.set_gid("reference")
    dev = safety.max_command_deviation_deg
    band = ax_u.fill_between(t, r - dev, r + dev, color="C3", alpha=0.08, label=f"r ± {dev:g} deg")
    band.set_gid("bound-command")
    for key, label, s, color, ls in curves:
        (a,) = ax_u.plot(t, r + s, color=color, ls=ls, lw=1.4, label=label)
        a.set_gid(f"command-{key}")
        (b,) = ax_s.plot(t, s, color=color, ls=ls, lw=1.4, label=label)
        b.set_gid(f"s-{key}")
        rate = np.abs(np.diff(s)) / m.sample_time_s
        (c,) = ax_rate.plot(t[1:], rate, color=color, ls=ls, lw=1.2, label=label)
        c.set_gid(f"rate-{key}")
    smax = safety.max_learning_signal_deg
    for sign in (1, -1):
        hl = ax_s.axhline(sign * smax, color="C3", lw=1.2, ls=":")
        hl.set_gid("bound-s")
    ax_s.lines[-1].set_label(f"± {smax:g} deg")
    hr = ax_rate.axhline(
        safety.max_learning_rate_deg_s,
        color="C3",
        lw=1.2,
        ls=":",
        label=f"{safety.max_learning_rate_deg_s:g} deg/s",
    )
    hr.set_gid("bound-rate")
    ax_u.set_ylabel("command u (deg)")
    ax_s.set_ylabel("s = u - r (deg)")
    ax_rate.set_ylabel("|Δs| / Ts (deg/s)")
    ax_rate.set_xlabel("time (s)")
    _title(ax_u, f"{rv.title}\ncommand and learning signal against the safety bounds")
    for ax in (ax_u, ax_s, ax_rate):
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8, loc="upper right")
    return fig


def make_tracking_figure(run) -> Figure:
    """Reference and response of the selected trials (the paper's Fig. 5). The reference line
    has gid ``reference``; each response has gid ``response-<trial>``."""
    rv = _as_view(run)
    fig = _figure()
    ax = fig.add_subplot()
    sel = selected_trials(rv.trials)
    if sel:
        first, last = sel[0].trial, sel[-1].trial
        (rl,) = ax.plot(sel[0].time_s, sel[0].reference_deg, color="k", lw=2.2, label="reference")
    else:
        first = last = -1
        (rl,) = ax.plot(rv.mission.time_s, rv.mission.reference, color="k", lw=2.2)
        rl.set_label("reference")
    rl.set_gid("reference")
    colors = _trial_colors(len(sel))
    for t, c in zip(sel, colors, strict=True):
        (ln,) = ax.plot(
            t.time_s,
            t.response_deg,
            color=c,
            lw=1.4,
            label=_trial_label(t, first, last, rv.mission),
        )
        ln.set_gid(f"response-{t.trial}")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("heading (deg)")
    _title(ax, f"{rv.title}\nreference and response")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=9, loc="best")
    return fig


def make_error_figure(run) -> Figure:
    """Error e_j = r - y_j of the selected trials (the paper's Fig. 6); gid ``error-<trial>``."""
    rv = _as_view(run)
    fig = _figure()
    ax = fig.add_subplot()
    sel = selected_trials(rv.trials)
    first, last = (sel[0].trial, sel[-1].trial) if sel else (-1, -1)
    for t, c in zip(sel, _trial_colors(len(sel)), strict=True):
        (ln,) = ax.plot(
            t.time_s, t.error_deg, color=c, lw=1.4, label=_trial_label(t, first, last, rv.mission)
        )
        ln.set_gid(f"error-{t.trial}")
    ax.axhline(0.0, color="k", lw=0.8)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("tracking error r - y (deg)")
    _title(ax, f"{rv.title}\ntracking error")
    ax.grid(True, alpha=0.3)
    if sel:
        ax.legend(fontsize=9, loc="best")
    return fig


def _trial_colors(n: int):
    if n == 0:
        return []
    from matplotlib import colormaps

    cmap = colormaps["viridis"]
    return [cmap(v) for v in np.linspace(0.0, 0.9, n)]


# --- the error spectrum against Q ---------------------------------------------------------
def amplitude_spectrum(e, sample_time_s: float) -> tuple[np.ndarray, np.ndarray]:
    """One-sided amplitude spectrum of a trial's error: frequencies (Hz) and amplitude (deg),
    A_k = 2|E_k|/N (DC and Nyquist not doubled)."""
    e = np.asarray(e, dtype=float)
    n = e.size
    amp = np.abs(np.fft.rfft(e)) / n
    amp[1:] *= 2.0
    if n % 2 == 0:
        amp[-1] /= 2.0
    return np.fft.rfftfreq(n, sample_time_s), amp


def make_spectrum_figure(run) -> Figure:
    """Amplitude spectrum of the error of each converged trial (or the first and last valid
    trial where none converged), with Q's cutoff (gid ``q-cutoff``) and |Q| on the right axis
    (gid ``abs-Q``); spectra have gid ``spectrum-<trial>``."""
    rv = _as_view(run)
    m = rv.mission
    fig = _figure()
    ax = fig.add_subplot()
    valid = rv.valid
    shown = [t for t in valid if t.converged]
    which = "converged trials"
    if not shown and valid:
        shown = [valid[0]] if len(valid) == 1 else [valid[0], valid[-1]]
        which = "first and last trial (none converged)"
    for t, c in zip(shown, _trial_colors(len(shown)), strict=True):
        f, a = amplitude_spectrum(t.error_deg, m.sample_time_s)
        (ln,) = ax.plot(f[1:], a[1:], color=c, lw=1.3, label=f"trial {t.trial}")
        ln.set_gid(f"spectrum-{t.trial}")
    nyq = 0.5 / m.sample_time_s
    fc = q_cutoff_hz(m, rv.design.Q)
    if fc is not None:
        vl = ax.axvline(fc, color="C3", ls="--", lw=1.5, label=f"Q cutoff {fc:.3g} Hz")
        vl.set_gid("q-cutoff")
    ax.set_yscale("log")
    ax.set_xlim(0.0, nyq)
    ax.set_xlabel("frequency (Hz)")
    ax.set_ylabel("error amplitude (deg)")
    _title(ax, f"{rv.title}\nerror spectrum of the {which}")
    ax.grid(True, which="both", alpha=0.3)
    ax2 = ax.twinx()
    fq = np.linspace(0.0, nyq, 512)
    (ql,) = ax2.plot(
        fq, np.abs(rv.design.Q.freqresp_hz(fq, m.sample_time_s)), color="0.4", ls=":", lw=1.5
    )
    ql.set_label("|Q| (right axis)")
    ql.set_gid("abs-Q")
    ax2.set_ylim(0.0, 1.1)
    ax2.set_ylabel("|Q|")
    h1, l1 = ax.get_legend_handles_labels()
    h2, l2 = ax2.get_legend_handles_labels()
    ax.legend(h1 + h2, l1 + l2, fontsize=9, loc="upper right")
    return fig


# --- several runs -------------------------------------------------------------------------
def make_overlay_figure(runs: Iterable) -> Figure:
    """Error norms per trial of several runs, one line per run (gid ``run-<name>``), legend
    from the run folder names and their designs."""
    views = [_as_view(r) for r in runs]
    fig = _figure()
    ax = fig.add_subplot()
    allpos = True
    for i, rv in enumerate(views):
        valid = rv.valid
        y = np.array([t.error_norm for t in valid], dtype=float)
        allpos = allpos and bool(np.all(y > 0))
        marker = "osD^v<>ph*"[i % 10]
        (ln,) = ax.plot(
            [t.trial for t in valid],
            y,
            marker=marker,
            ms=4,
            lw=1.5,
            label=f"{rv.name} ({rv.design.label})",
        )
        ln.set_gid(f"run-{rv.name}")
    if views and allpos:
        ax.set_yscale("log")
    ax.set_xlabel("trial")
    ax.set_ylabel("tracking error ||e_j||_2 (deg)")
    names = sorted({rv.mission.name for rv in views})
    _title(ax, f"mission {', '.join(names)}: error 2-norm per trial, {len(views)} runs")
    ax.grid(True, which="both", alpha=0.3)
    if views:
        ax.legend(fontsize=8, loc="upper right")
    return fig


# --- design Bode plots (Figs. 2 and 7) ----------------------------------------------------
def _bode_freqs(sample_time_s: float, points: int = 800) -> np.ndarray:
    nyq = 0.5 / sample_time_s
    return np.logspace(np.log10(nyq) - 3.0, np.log10(nyq), points)


def _bode_axes(fig: Figure):
    ax_mag, ax_ph = fig.subplots(2, 1, sharex=True)
    return ax_mag, ax_ph


NEGLIGIBLE = 1e-9  # |response| below this is numerically zero (e.g. 1 - P̂L with L = P̂^-1)
MAG_FLOOR_DB = -100.0


def _bode_line(ax_mag, ax_ph, f, resp, label, gid, **kw):
    """Magnitude (dB, floored at 1e-15) and unwrapped phase (deg; NaN where the response is
    numerically zero, whose phase is rounding noise)."""
    mag = np.abs(resp)
    if np.max(mag) < NEGLIGIBLE:
        label = f"{label}: < {20 * np.log10(NEGLIGIBLE):.0f} dB everywhere"
    mag_db = 20.0 * np.log10(np.maximum(mag, 1e-15))
    phase = np.round(np.degrees(np.unwrap(np.angle(resp))), 6)  # a zero-phase Q shows 0
    phase[mag < NEGLIGIBLE] = np.nan
    (a,) = ax_mag.semilogx(f, mag_db, label=label, **kw)
    (b,) = ax_ph.semilogx(f, phase, label=label, **kw)
    a.set_gid(f"mag-{gid}")
    b.set_gid(f"phase-{gid}")


def _finish_bode(ax_mag, ax_ph, f, band_hz=None):
    for ax in (ax_mag, ax_ph):
        ax.grid(True, which="both", alpha=0.3)
        ax.set_xlim(f[0], f[-1])
        if band_hz is not None:
            ax.axvspan(f[0], band_hz, color="C2", alpha=0.08, lw=0)
    ax_mag.set_ylabel("magnitude (dB)")
    ax_ph.set_ylabel("phase (deg)")
    ax_ph.set_xlabel("frequency (Hz)")


def filters_differ(a, b) -> bool:
    return (tuple(a.num), tuple(a.den), a.lead) != (tuple(b.num), tuple(b.den), b.lead)


def make_bode_pql_figure(mission: Mission) -> Figure:
    """Bode plot of P̂ (and the sitl plant P where it differs), Q and L (the paper's Fig. 2);
    magnitude lines have gid ``mag-<name>``, phase lines ``phase-<name>``."""
    d = build_design(mission)
    ts = mission.sample_time_s
    f = _bode_freqs(ts)
    fig = _figure((8.0, 6.4))
    ax_mag, ax_ph = _bode_axes(fig)
    _bode_line(ax_mag, ax_ph, f, d.model.freqresp_hz(f, ts), "P̂ (model)", "model", lw=1.8)
    if filters_differ(d.plant, d.model):
        _bode_line(ax_mag, ax_ph, f, d.plant.freqresp_hz(f, ts), "P (sitl plant)", "plant", ls="--")
    _bode_line(ax_mag, ax_ph, f, d.Q.freqresp_hz(f, ts), "Q", "Q", lw=1.8)
    _bode_line(ax_mag, ax_ph, f, d.L.freqresp_hz(f, ts), "L", "L", lw=1.8)
    fc = q_cutoff_hz(mission, d.Q)
    if fc is not None:
        ax_mag.axvline(fc, color="C3", ls=":", lw=1.2, label=f"Q cutoff {fc:.3g} Hz")
    _finish_bode(ax_mag, ax_ph, f)
    ax_mag.set_ylim(MAG_FLOOR_DB, max(10.0, ax_mag.get_ylim()[1]))
    _title(ax_mag, f"mission {mission.name}: Bode plots of P, Q, L\n{d.label}")
    ax_mag.legend(fontsize=9, loc="lower left")
    return fig


def make_bode_operators_figure(mission: Mission) -> Figure:
    """Λ (eq. 5), Γ (eq. 8) and Ω (eq. 13) of the mission's compensator and of Table 1's
    designs 2-4 (the paper's Fig. 7), over 0 dB, with the band of interest shaded."""
    d = build_design(mission)
    ts = mission.sample_time_s
    P, Q, L = d.model, d.Q, d.L
    f = _bode_freqs(ts)
    w = 2.0 * np.pi * f * ts
    fig = _figure((8.0, 6.4))
    ax_mag, ax_ph = _bode_axes(fig)
    _bode_line(ax_mag, ax_ph, f, dz.lambda_op(P, Q, L).freqresp(w), "Λ", "Lambda", lw=2.0)
    _bode_line(ax_mag, ax_ph, f, dz.gamma_freqresp(P, Q, L, w), "Γ", "Gamma", lw=2.0)
    if filters_differ(d.plant, d.model):
        _bode_line(
            ax_mag,
            ax_ph,
            f,
            dz.lambda_op(d.plant, Q, L).freqresp(w),
            "Λ with the sitl plant P",
            "Lambda-plant",
            lw=1.4,
            ls="-.",
        )
    omegas = []
    if d.kmn is not None and d.kmn[2] > 0:
        omegas.append((d.kmn, f"Ω of this mission {d.kmn}", "Omega-mission"))
    for design_no in (2, 3, 4):
        kmn = dz.TABLE1[design_no]
        if d.kmn == kmn:
            omegas[0] = (kmn, f"Ω design {design_no} {kmn} (this mission)", "Omega-mission")
            continue
        omegas.append((kmn, f"Ω design {design_no} {kmn}", f"Omega-design-{design_no}"))
    for kmn, label, gid in omegas:
        ls = "-" if gid == "Omega-mission" else "--"
        _bode_line(ax_mag, ax_ph, f, dz.omega(P, Q, L, *kmn).freqresp(w), label, gid, ls=ls)
    ax_mag.axhline(0.0, color="k", lw=0.8)
    band = mission.ilc.band_hz
    _finish_bode(ax_mag, ax_ph, f, band_hz=band)
    _title(
        ax_mag,
        f"mission {mission.name}: Λ, Γ, Ω on the nominal model\n{d.label}; "
        f"shaded: band of interest 0-{band:g} Hz",
    )
    ax_mag.set_ylim(MAG_FLOOR_DB, max(10.0, ax_mag.get_ylim()[1]))
    ax_mag.legend(fontsize=8, loc="lower left")
    return fig


def design_bode_plots(mission: Mission, out_dir) -> list[Path]:
    """Write ``bode-P-Q-L.png`` (Fig. 2) and ``bode-Lambda-Gamma-Omega.png`` (Fig. 7)."""
    out_dir = Path(out_dir)
    return [
        save_figure(make_bode_pql_figure(mission), out_dir / f"{BODE_FIGURES[0]}.png"),
        save_figure(make_bode_operators_figure(mission), out_dir / f"{BODE_FIGURES[1]}.png"),
    ]


# --- writing the run figures --------------------------------------------------------------
def run_figures(run) -> dict[str, Figure]:
    """The figures of one run (RUN_FIGURES), by file stem."""
    rv = _as_view(run)
    return {
        "error-norms": make_error_norm_figure(rv),
        "error-rms-max": make_rms_max_figure(rv),
        "tracking": make_tracking_figure(rv),
        "errors": make_error_figure(rv),
        "error-spectrum": make_spectrum_figure(rv),
        "command": make_command_figure(rv),
    }


def is_inside(path: Path, folder: Path) -> bool:
    try:
        path.resolve().relative_to(folder.resolve())
    except ValueError:
        return False
    return True


def plot_runs(run_dirs: Sequence, out_dir=None) -> list[Path]:
    """Write each run's figures to ``OUT/<run folder name>/`` and, for several runs,
    ``OUT/error-norms-overlay.png``; OUT is ``out_dir`` or ``./plots``. Returns the paths.
    The run folders are only read; an OUT inside one of them is refused."""
    if not run_dirs:
        raise GcsIlcError("plot: expected at least one run folder, got none")
    views = [load_run(p) for p in run_dirs]
    out = Path(out_dir) if out_dir is not None else DEFAULT_PLOT_ROOT
    for rv in views:
        if is_inside(out, rv.path):
            raise RunFolderError(
                f"{out}: expected an output folder outside the run folder {rv.path}, "
                "got one inside it (plotting never changes a run folder)"
            )
    names = [rv.name for rv in views]
    written = []
    for i, rv in enumerate(views):
        sub = rv.name if names.count(rv.name) == 1 else f"{rv.name}-{i + 1}"
        for stem, fig in run_figures(rv).items():
            written.append(save_figure(fig, out / sub / f"{stem}.png"))
    if len(views) > 1:
        written.append(save_figure(make_overlay_figure(views), out / f"{OVERLAY_FIGURE}.png"))
    return written
