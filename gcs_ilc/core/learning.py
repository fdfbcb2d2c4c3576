"""Algorithm 1 as a small, pure state machine.

``learn(law, state, e_j)`` takes the learning state that produced trial j and that trial's
error, and returns the new state, whose ``s`` is the learning signal of trial j + 1:

- before the first convergence, eq. (2): s_{j+1} = Q{s_j + L{e_j}};
- after it, eqs. (10)-(11): s_{j+1} = Q{s_j + L{e_j}} + Σ_{e ∈ E} Δ{e}, where E holds the
  error of every trial at which the error had converged (eq. (6) or the plateau rule).

A guard (on by default) keeps what eq. (19) promises, that no update leaves the vehicle worse:

- the first trial flown under a new Δ term is judged against the converged error that term was
  built from, with a noise-aware margin; when it is worse, the term's gain is halved and the
  trial is flown again from the same learned signal (backtracking), and below 1/16 the term is
  withdrawn and the law frozen;
- when a newly converged error is not below the last element of E, that element's term is
  withdrawn and no further terms are added (a law whose Ω exceeds 1 somewhere the error lives
  can make every update worse: seen with a causal Q and a one-step-lead inverse).
- before a term built from one trial is added, its noise is judged (:func:`noise_term_gain`):
  from the mean and the spread of the trials that converged, the gain of least expected next
  error, so that the term does not write that trial's noise into every later command.

Safety bounds are met inside the law, before a command flies. Eq. (2)'s update is projected onto
them (projected ILC: the state holds what flies). A new Δ term is never cut sample by sample (a
rate-clamped exact inverse flies a different, often much worse, command): its gain is shrunk to
the largest that keeps the next signal within the bounds (they are convex), and below 1/16 the
term is not added.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field, replace

import numpy as np

from .filters import Filter
from .student_t import normal_sf, t_isf

CONVERGENCE_RULES = ("paper", "plateau", "averaged")
NORM_STD_PER_NOISE_STD = 1.25
"""||e + n|| fluctuates by at most about 1.25 σ_noise (σ (e.n)/||e|| plus the χ part
σ² sqrt(2N) / (2 ||e||), which is σ/√2 at the noise floor ||e|| = σ√N)."""


DOT_CHUNK = 10_000
"""Longest dot product handed to BLAS in one call. OpenBLAS splits a longer ``ddot`` over its
threads (its threshold is n > 10 000): on a shared 2-core machine that wake-up cost about 3 ms
of wall time per call at N = 10^5 (a 0.03 ms product), and the split's partial sums depend on
the thread count. Up to this length one call, the same bits as ``np.dot``; longer, the sum of
the chunks' products in order, the same on every machine."""


def _dot(a: np.ndarray, b: np.ndarray) -> float:
    """<a, b> of two 1-D arrays, in chunks of :data:`DOT_CHUNK` (``float(np.dot(a, b))`` up to
    that length)."""
    n = a.shape[0]
    if n <= DOT_CHUNK:
        return float(np.dot(a, b))
    total = 0.0
    for i in range(0, n, DOT_CHUNK):
        total += float(np.dot(a[i : i + DOT_CHUNK], b[i : i + DOT_CHUNK]))
    return total


def _norm(x: np.ndarray) -> float:
    """||x||_2 of a 1-D array: ``float(np.linalg.norm(x))`` up to :data:`DOT_CHUNK` samples."""
    return float(np.sqrt(_dot(x, x)))


@dataclass(frozen=True)
class LearningLaw:
    """Q, L and Δ (None: traditional ILC) and the convergence rule."""

    Q: Filter
    L: Filter
    Delta: Filter | None
    sigma: float = 1e-5
    convergence: str = "paper"
    plateau_tolerance: float = 0.02
    plateau_trials: int = 2
    guard: bool = True
    max_learning_signal_deg: float = np.inf
    max_learning_step_deg: float = np.inf  # per sample: rate limit x sample time
    noise_std_deg: float = 0.0  # known measurement noise (else estimated from the trials)
    norm_resolution: float = 0.0  # how finely ||e_j|| is measured (eq. (6)'s "<=" within it)
    judge_margin_sigmas: float = 3.0
    backtrack_factor: float = 0.5
    min_term_gain: float = 1.0 / 16.0
    skip_samples: int = 0  # leading samples no command can change (the model's delay): not learned
    average_trials: int = 1  # Δ{e} from the mean error of this many trials under the same law
    model: Filter | None = None  # P̂: a term's predicted effect on the error is -P̂{Δ{e}}

    def __post_init__(self):
        if self.convergence not in CONVERGENCE_RULES:
            raise ValueError(
                f"convergence must be paper, plateau or averaged, got {self.convergence!r}"
            )


@dataclass(frozen=True)
class LearningState:
    """Everything Algorithm 1 carries from trial to trial.

    ``s``: learning signal of the next trial (s_j). ``final_errors``: the set E.
    ``compensation``: Σ Δ{e} over E (eq. (11)). ``norms`` / ``converged`` / ``law_terms``: per
    learned trial, ||e_j||_2, whether it counted as converged, and how many Δ terms the law that
    produced it had. ``frozen``: the guard stopped adding terms.
    """

    s: np.ndarray
    final_errors: tuple = ()
    compensation: np.ndarray | None = None
    norms: tuple = ()
    converged: tuple = ()
    law_terms: tuple = ()
    frozen: bool = False
    withdrawn: int = 0
    clamped_samples: int = 0
    term_gains: tuple = ()  # gain of each Δ term in E (backtracking or the bounds shrink it)
    judge_norm: float = np.inf  # the norm the next trial must not exceed (inf: not judging)
    recent_errors: tuple = ()  # the last learned errors under the current law (newest last)
    noise_std_est: float = 0.0  # σ estimated when the law last changed (for the judgement)

    @property
    def iteration(self) -> int:
        """j: the number of trials learned from so far (= index of the next trial)."""
        return len(self.norms)

    @property
    def n_terms(self) -> int:
        return len(self.final_errors)


@dataclass(frozen=True)
class Update:
    state: LearningState
    error_norm: float
    converged: bool
    law_updated: bool  # a Δ term was added for the next trial
    withdrawn: bool = False  # the guard withdrew the last term
    notes: tuple = field(default_factory=tuple)
    eq6: bool = False  # eq. (6) held, whichever rule decides convergence


def initial_state(n_samples: int) -> LearningState:
    """Trial 0 flies with no learning signal (s_0 = 0)."""
    z = np.zeros(int(n_samples))
    return LearningState(s=z, compensation=z.copy())


def paper_converged(norm_j: float, norm_prev: float, sigma: float, resolution: float = 0.0) -> bool:
    """Eq. (6): ||e_j|| <= ||e_{j-1}|| and | ||e_j|| - ||e_{j-1}|| | / ||e_{j-1}|| < σ.

    "<=" is decided within ``resolution``, how finely the norm is measured (float32 headings
    on the wire): an increase smaller than that is no increase, so that rounding cannot decide
    whether the law updates (fly and simulate, or two runs, update at the same trial)."""
    if norm_j > norm_prev + resolution:
        return False
    if norm_prev == 0.0:
        return True
    return abs(norm_j - norm_prev) / norm_prev < sigma


def plateau_converged(norms_same_law, tolerance: float, trials: int) -> bool:
    """Noise-robust rule: the error has stopped getting better. True when each of the last
    ``trials`` trials flown under the current law improved on its predecessor by less than
    ``tolerance`` (relative), an increase counting as no improvement. With fresh noise the norm
    jitters by about sqrt(2N)·σ_noise from trial to trial, far more than eq. (6)'s σ, but a
    genuine learning step improves it by a fraction 1 - |Λ| per trial; ``tolerance`` sits
    between the two."""
    norms = list(norms_same_law)
    if len(norms) < trials + 1:
        return False
    tail = norms[-(trials + 1) :]
    for prev, cur in zip(tail[:-1], tail[1:], strict=True):
        if prev == 0.0:
            continue
        if (prev - cur) / prev >= tolerance:
            return False
    return True


def limit_learning_signal(s: np.ndarray, max_abs: float, max_step: float) -> tuple[np.ndarray, int]:
    """Project s onto |s| <= max_abs and |s[t] - s[t-1]| <= max_step (s[-1] := 0); returns the
    bounded signal and how many samples were changed."""
    out = np.clip(s, -max_abs, max_abs)
    if np.isfinite(max_step):
        _limit_rate(out, max_step)
    changed = int(np.count_nonzero(out != s))
    return out, changed


_RATE_CHUNK = 8192


def _limit_rate(out: np.ndarray, max_step: float) -> None:
    """In place, out[t] = min(max(out[t], out[t-1] - max_step), out[t-1] + max_step) for t = 0, 1,
    ... (out[-1] := 0): the same values as that loop, which runs only where it changes a sample;
    stretches it leaves alone are recognised a chunk at a time by the same comparisons (into
    buffers allocated once: a fresh temporary per chunk cost more than the comparisons)."""
    n, t = out.size, 0
    m = min(_RATE_CHUNK, n)
    lo, hi = np.empty(m), np.empty(m)
    below, above = np.empty(m, dtype=bool), np.empty(m, dtype=bool)
    while t < n:
        if t == 0:  # sample 0 against out[-1] := 0
            start = 0 if (out[0] < -max_step or out[0] > max_step) else None
            t = 1 if start is None else 0
        else:
            k = min(m, n - t)
            seg, prev = out[t : t + k], out[t - 1 : t - 1 + k]
            np.less(seg, np.subtract(prev, max_step, out=lo[:k]), out=below[:k])
            np.greater(seg, np.add(prev, max_step, out=hi[:k]), out=above[:k])
            np.logical_or(below[:k], above[:k], out=below[:k])
            if not below[:k].any():
                t += k
                continue
            start = t + int(np.argmax(below[:k]))
        if start is None:
            continue
        t = start
        last = out[t - 1] if t else 0.0
        while t < n:  # the loop as written, until a sample passes unchanged
            v = min(max(out[t], last - max_step), last + max_step)
            unchanged = v == out[t]
            out[t] = last = v
            t += 1
            if unchanged:
                break


def fits_bounds(s: np.ndarray, max_abs: float, max_step: float) -> bool:
    """|s| <= max_abs and |s[t] - s[t-1]| <= max_step (s[-1] := 0), with a 1e-12 relative slack."""
    if np.max(np.abs(s), initial=0.0) > max_abs * (1 + 1e-12):
        return False
    if np.isfinite(max_step):
        return bool(np.max(np.abs(np.diff(np.r_[0.0, s]))) <= max_step * (1 + 1e-12))
    return True


def largest_fitting_step(s_from, direction, max_abs: float, max_step: float) -> float:
    """The largest β in [0, 1] with s_from + β direction within the bounds (bisection to 1e-9;
    the bounds are convex, so every smaller β fits too). 0 when even s_from does not fit."""
    if fits_bounds(s_from + direction, max_abs, max_step):
        return 1.0
    if not fits_bounds(s_from, max_abs, max_step):
        return 0.0
    lo, hi = 0.0, 1.0
    while hi - lo > 1e-9:
        mid = 0.5 * (lo + hi)
        if fits_bounds(s_from + mid * direction, max_abs, max_step):
            lo = mid
        else:
            hi = mid
    return lo


def largest_term_gain(s_free, term, max_abs: float, max_step: float) -> float:
    """The largest g in [0, 1] at which adding g Δ{e} to the unbounded eq. (2) signal s_free
    changes nothing the bounds cut: the samples clamped, and the clamped values, are those of
    s_free alone (so the term itself is never cut; bisection to 1e-9)."""
    return _largest_term_gain(s_free, term, max_abs, max_step)[0]


def _largest_term_gain(s_free, term, max_abs, max_step, base=None):
    """:func:`largest_term_gain` and the bounded signal at that gain (None when the bisection
    ended on a gain it did not bound); ``base``: s_free already bounded, when known."""
    if base is None:
        base, _ = limit_learning_signal(s_free, max_abs, max_step)
    cut = base != s_free
    last = {}

    def ok(g):
        x = s_free + g * term
        lim, _ = limit_learning_signal(x, max_abs, max_step)
        changed = lim != x
        good = not np.any(changed & ~cut) and np.allclose(lim[cut], base[cut], rtol=0, atol=1e-9)
        last.update(g=g, lim=lim if good else None)
        return good

    if ok(1.0):
        return 1.0, last["lim"]
    lo, hi = 0.0, 1.0
    while hi - lo > 1e-9:
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if ok(mid) else (lo, mid)
    return lo, last["lim"] if last["g"] == lo else None


def noise_std_estimate(law: LearningLaw, errors) -> float:
    """σ of the trial-to-trial noise: the law's, when known; else pooled from the successive
    differences of the errors under one converged law, sqrt(Σ ||e_i - e_{i-1}||² / (2 N (M-1)))
    (each difference is two noise draws; the samples no command can change excluded)."""
    if law.noise_std_deg > 0:
        return float(law.noise_std_deg)
    if len(errors) < 2:
        return 0.0
    sq, n = 0.0, 0
    for a, b in zip(errors[:-1], errors[1:], strict=True):
        d = (np.asarray(b) - np.asarray(a))[law.skip_samples :]
        sq += _dot(d, d)
        n += max(d.size, 1)
    return float(np.sqrt(sq / (2.0 * n)))


def effective_noise_std(law: LearningLaw, errors) -> float:
    """The σ the norm tests use: the larger of :func:`noise_std_estimate` and what the measured
    spread of the errors' norms, s = sqrt(Σ (||e_i|| - ||e_{i-1}||)² / (2 (M-1))), says. White
    measurement noise moves the norm by about 1.25 σ; noise the learning concentrated in a few
    samples (L's gain ~164 on e[0] when it is learned from) moves it far more than its
    per-sample σ says, and only the norms' own spread shows that. s has M - 1 degrees of
    freedom (a handful), so it enters at the same one-sided level as the z of the tests: scaled
    by t_{M-1} / z (Student's quantile; 1 difference: 79 x, 2: 6.4 x, 5: 1.8 x at z = 3)."""
    sigma = noise_std_estimate(law, errors)
    if len(errors) < 2:
        return sigma
    norms = np.array([_norm(np.asarray(e, dtype=float)) for e in errors])
    dof = norms.size - 1
    spread = float(np.sqrt(np.sum(np.diff(norms) ** 2) / (2.0 * dof)))
    return max(sigma, spread * _t_over_z(law.judge_margin_sigmas, dof) / NORM_STD_PER_NOISE_STD)


@functools.lru_cache(maxsize=64)
def _t_over_z(z: float, dof: int) -> float:
    """Student's t quantile over the normal one at the one-sided level of z (computed in
    core.student_t: importing scipy.stats cost about 0.75 s of wall between trials)."""
    return t_isf(normal_sf(z), dof) / z


def decision_trials(law: LearningLaw) -> int:
    """K, how many trials' norms one decision averages: the plateau rule's window
    (``plateau_trials + 1``), the averaged rule's ``average_trials``; 1 for eq. (6)."""
    if law.convergence == "plateau":
        return law.plateau_trials + 1
    if law.convergence == "averaged":
        return max(1, int(law.average_trials))
    return 1


def norm_margin(law: LearningLaw, noise_std: float, n_now: int, n_ref: int) -> float:
    """How far a mean of ``n_now`` norms may lie above a mean of ``n_ref`` norms before it counts
    as worse: a one-sided test at ``judge_margin_sigmas`` (3: 0.13 % false alarms for normal
    norms) on the difference of the two means, whose standard deviation is
    NORM_STD_PER_NOISE_STD σ sqrt(1/n_now + 1/n_ref), plus the norm's resolution (float32
    rounding is never "worse")."""
    spread = NORM_STD_PER_NOISE_STD * noise_std * np.sqrt(1.0 / n_now + 1.0 / n_ref)
    return float(law.judge_margin_sigmas * spread + law.norm_resolution)


def not_worse(law, now: float, n_now: int, ref: float, n_ref: int, noise_std: float) -> bool:
    """The one-sided test: now <= ref + :func:`norm_margin` (means of n_now and n_ref norms)."""
    return bool(now <= ref + norm_margin(law, noise_std, n_now, n_ref) + 1e-9 * abs(ref))


def averaged_converged(
    norms_same_law, average_trials: int, tolerance: float, norm_std: float
) -> bool:
    """Noise-robust rule on averaged norms: with K = ``average_trials``, converged when the mean
    of the last K norms under the current law improves on the mean of the K before by less than
    ``tolerance`` (relative) plus three standard deviations of that difference of means,
    3 sqrt(2 / K) σ_norm."""
    k = int(average_trials)
    norms = list(norms_same_law)
    if len(norms) < 2 * k:
        return False
    now, before = float(np.mean(norms[-k:])), float(np.mean(norms[-2 * k : -k]))
    return bool(before - now < tolerance * before + 3.0 * np.sqrt(2.0 / k) * norm_std)


def learn(law: LearningLaw, state: LearningState, e_j) -> Update:
    """One step of Algorithm 1 from a valid trial's error e_j = r - y_j."""
    e_j = np.asarray(e_j, dtype=float)
    if e_j.shape != state.s.shape:
        raise ValueError(f"e_j must have shape {state.s.shape}, got {e_j.shape}")
    norm = _norm(e_j)
    # a finite sum of squares has finite terms: the sample-by-sample check only when it is not
    if not np.isfinite(norm) and not np.all(np.isfinite(e_j)):
        raise ValueError("e_j must be finite everywhere (invalid trials are not learned from)")
    terms_now = state.n_terms
    bounds = (law.max_learning_signal_deg, law.max_learning_step_deg)
    notes = []
    eq6 = bool(state.norms) and paper_converged(
        norm, state.norms[-1], law.sigma, law.norm_resolution
    )
    gains = state.term_gains if len(state.term_gains) == terms_now else (1.0,) * terms_now
    k_dec = decision_trials(law)

    # 1. The K trials under a new (or shrunk) term are judged against the converged error: after
    #    each of them, the mean of their norms so far against the converged mean, one-sided.
    keep_judging = False
    if law.guard and np.isfinite(state.judge_norm) and terms_now and law.Delta is not None:
        n_under = len(state.recent_errors) + 1  # trials flown under the term (reset at a change)
        under = list(state.norms[len(state.norms) - (n_under - 1) :]) + [norm]
        mean_under = float(np.mean(under))
        # σ of the converged trials the term was built from (the judged trials would widen
        # their own margin); from the judged ones only when none was measured
        sigma = state.noise_std_est or effective_noise_std(law, state.recent_errors + (e_j,))
        margin = norm_margin(law, sigma, n_under, k_dec) + 1e-9 * state.judge_norm
        if mean_under > state.judge_norm + margin:
            term = law.Delta.apply(_learnable(law, state.final_errors[-1]))
            g_old = gains[-1]
            s_without = state.s - g_old * term
            g_new = g_old * law.backtrack_factor
            g_new *= largest_fitting_step(s_without, g_new * term, *bounds)
            if n_under == 1:
                head = f"guard: |e| = {norm:.6g}"
            else:
                head = (
                    f"guard: mean |e| of the {n_under} trials under term {terms_now} = "
                    f"{mean_under:.6g}"
                )
            head += f" above the converged {state.judge_norm:.6g} + margin {margin:.3g}" + (
                f" ({law.judge_margin_sigmas:g} sigma, one-sided)" if n_under > 1 else ""
            )
            if g_new < law.min_term_gain:
                final_errors, gains = state.final_errors[:-1], gains[:-1]
                s_next = s_without
                notes.append(f"{head}; withdrew term {terms_now} and froze the law; flying again")
                new_state = replace(
                    state,
                    s=s_next,
                    final_errors=final_errors,
                    term_gains=gains,
                    compensation=state.compensation - g_old * term,
                    frozen=True,
                    withdrawn=state.withdrawn + 1,
                    judge_norm=np.inf,
                    recent_errors=(),
                )
                withdrew = True
            else:
                s_next = s_without + g_new * term
                notes.append(f"{head}; shrank term {terms_now} to gain {g_new:.4g}; flying again")
                new_state = replace(
                    state,
                    s=s_next,
                    term_gains=gains[:-1] + (g_new,),
                    compensation=state.compensation + (g_new - g_old) * term,
                    recent_errors=(),
                )
                withdrew = False
            new_state = replace(
                new_state,
                norms=state.norms + (norm,),
                converged=state.converged + (False,),
                law_terms=state.law_terms + (terms_now,),
            )
            return Update(new_state, norm, False, False, withdrew, tuple(notes), eq6)
        keep_judging = n_under < k_dec
    judge_norm = state.judge_norm if keep_judging else np.inf

    # 2. Convergence (eq. (6), or a noise-robust rule), and whether the plateau is flat: its
    #    newest norm(s) not above the ones before by more than the one-sided margin.
    same_law = [n for n, t in zip(state.norms, state.law_terms, strict=True) if t == terms_now]
    recent = (state.recent_errors + (e_j.copy(),))[-_recent_window(law) :]
    sigma_now = effective_noise_std(law, recent)
    window = (same_law + [norm])[-k_dec:]
    rising = None  # (now, n_now, before, n_before) when the rule held on a rising error
    if law.convergence == "paper":
        converged = eq6
    elif law.convergence == "plateau":
        converged = plateau_converged(same_law + [norm], law.plateau_tolerance, law.plateau_trials)
        before = window[:-1]
        if converged and before:
            ref = float(np.mean(before))
            if not not_worse(law, norm, 1, ref, len(before), _sigma_before(law, recent, 1)):
                rising = (norm, 1, ref, len(before))
    else:
        # the rule's own σ, pooled over its last K errors: the norms' spread while the error
        # still falls is learning, not noise (with it the rule fired 36 % above its level)
        k_recent = recent[-max(2, int(law.average_trials)) :]
        norm_std = NORM_STD_PER_NOISE_STD * noise_std_estimate(law, k_recent)
        k = int(law.average_trials)
        converged = averaged_converged(
            same_law + [norm], law.average_trials, law.plateau_tolerance, norm_std
        )
        if converged:
            now_k = float(np.mean(window))
            ref = float(np.mean((same_law + [norm])[-2 * k : -k]))
            if not not_worse(law, now_k, k, ref, k, _sigma_before(law, recent, k)):
                rising = (now_k, k, ref, k)
    rule_held = converged
    if rising is not None:
        converged = False

    # 3. Eq. (2) / (10): the next learning signal, within the bounds.
    final_errors = state.final_errors
    compensation = state.compensation
    frozen = state.frozen
    withdrawn = state.withdrawn
    law_updated = withdrew = False
    # Q{s_j + L{e_j}} + Σ Δ{e}, the sums in place in the filters' fresh outputs (a + b == b + a)
    s_free = law.L.apply(_learnable(law, e_j))
    s_free += state.s
    s_free = law.Q.apply(s_free)
    s_free += compensation
    # eq. (2) under the bounds: projected onto them (projected ILC; the state keeps what flies)
    s_next, clamped = limit_learning_signal(s_free, *bounds)
    if clamped:
        notes.append(f"safety: {clamped} samples of the learning signal clamped")

    if rule_held and law.Delta is not None and not frozen:
        k = min(law.average_trials, len(recent))
        e_final = np.mean(np.asarray(recent[-k:]), axis=0) if k > 1 else e_j.copy()
        final_norm = _norm(e_final)
        # the level the law has reached: the plateau's mean norm (the averaged rule's: the norm
        # of the mean error, as its terms are built), against the last term's final error
        level, n_level = (
            (float(np.mean(window)), len(window))
            if law.convergence == "plateau"
            else (final_norm, k)
        )
        last_norm = _norm(final_errors[-1]) if final_errors else np.inf
        margin = norm_margin(law, sigma_now, n_level, k) + 1e-9 * last_norm
        if law.guard and final_errors and level > last_norm + margin:
            last = final_errors[-1]
            term = law.Delta.apply(_learnable(law, last))
            compensation = compensation - gains[-1] * term
            s_next, _ = limit_learning_signal(s_next - gains[-1] * term, *bounds)
            final_errors, gains = final_errors[:-1], gains[:-1]
            frozen, withdrew = True, True
            withdrawn += 1
            notes.append(
                f"guard: converged error {level:.6g} above the last final error "
                f"{last_norm:.6g} + margin {margin:.3g}; withdrew that term and froze the law"
            )
        elif law.guard and final_errors and level >= last_norm - margin:
            frozen = True
            notes.append(
                f"guard: converged error {level:.6g} not below the last final error "
                f"{last_norm:.6g} by the margin {margin:.3g} (within the noise); no term added, "
                "law frozen"
            )
        elif rising is not None:
            notes.append(_rising_note(law, rising, _sigma_before(law, recent, rising[1])))
        else:
            term = law.Delta.apply(_learnable(law, e_final))
            g, s_at_g = _largest_term_gain(s_free, term, *bounds, base=s_next)
            g_noise = 1.0
            if law.guard and k == 1:  # a term from one trial (averaged terms: noise_robust)
                g_noise, why = noise_term_gain(law, recent, k)
                if g_noise < 1.0:
                    notes.append(why)
            if g_noise < law.min_term_gain:
                frozen = True  # the bias left is within the noise: no later term can remove it
            elif g < law.min_term_gain:
                frozen = True
                notes.append(
                    "safety: the new term breaks the bounds even at gain "
                    f"{law.min_term_gain:g}; not added, law frozen"
                )
            else:
                if g < 1.0:
                    notes.append(f"safety: new term shrunk to gain {g:.4g} to stay within bounds")
                g_gain = g
                g = min(g, g_noise)
                final_errors = final_errors + (e_final,)
                gains = gains + (g,)
                compensation = compensation + g * term
                if s_at_g is not None and g == g_gain:
                    s_next = s_at_g  # the bounded signal the gain was found with
                else:
                    s_next, _ = limit_learning_signal(s_free + g * term, *bounds)
                law_updated = True
                if law.convergence == "plateau":
                    judge_norm = float(np.mean(window))
                elif k > 1:
                    judge_norm = float(np.mean(same_law[-(k - 1) :] + [norm]))
                else:
                    judge_norm = norm
                if k > 1:
                    notes.append(f"term from the mean error of {k} trials")

    law_changed = law_updated or withdrew
    if law_changed:
        judge_norm = judge_norm if law_updated else np.inf
    new_state = replace(
        state,
        s=s_next,
        final_errors=final_errors,
        term_gains=gains,
        compensation=compensation,
        norms=state.norms + (norm,),
        converged=state.converged + (converged,),
        law_terms=state.law_terms + (terms_now,),
        frozen=frozen,
        withdrawn=withdrawn,
        clamped_samples=state.clamped_samples + clamped,
        judge_norm=judge_norm,
        recent_errors=() if law_changed else recent,
        noise_std_est=effective_noise_std(law, recent) if law_changed else state.noise_std_est,
    )
    return Update(new_state, norm, converged, law_updated, withdrew, tuple(notes), eq6)


def _sigma_before(law: LearningLaw, recent, n_new: int) -> float:
    """σ for judging the newest ``n_new`` trials against the ones before: measured on the ones
    before (a trial judged would widen its own margin), on all when fewer than two are left."""
    older = recent[:-n_new]
    return effective_noise_std(law, older if len(older) >= 2 else recent)


def _rising_note(law: LearningLaw, rising, sigma: float) -> str:
    now, n_now, ref, n_ref = rising
    what = "|e|" if n_now == 1 else f"mean |e| of the last {n_now}"
    return (
        f"{law.convergence}: {what} = {now:.6g} above the {ref:.6g} of the {n_ref} trials "
        f"before + margin {norm_margin(law, sigma, n_now, n_ref):.3g}: not flat, no term"
    )


RESOLUTION_SPREADS = 3.0
"""Trials whose spread (rms of ||e_i - mean||) is within this many norm resolutions differ by
rounding only (a noise-free vehicle; noise of 0.02 deg spreads them 10^4 times more)."""


def _recent_window(law: LearningLaw) -> int:
    """How many of the last errors under one law are kept: two for the noise estimate, K for
    the average, under the plateau rule the plateau_trials + 1 that decided convergence (from
    whose spread a new term's noise is judged), under the averaged rule the 2K it compares."""
    k = max(1, int(law.average_trials))
    decide = law.plateau_trials + 1 if law.convergence == "plateau" else 0
    if law.convergence == "averaged":
        decide = 2 * k  # the K judged and the K before them, whose spread judges them
    return max(2, k, decide)


def noise_term_gain(law: LearningLaw, errors, k: int) -> tuple[float, str]:
    """The gain of a new Δ term built from the mean of the last ``k`` of ``errors`` (trials
    under one converged law, oldest first) that minimises the expected next error, and a note.

    Each error is e_i = b + ν_i: a bias b the learning has converged to and a zero-mean noise
    ν_i (the measurement's, and what the learning made of earlier trials' noise). Adding
    g Δ{ē_k} changes the next error by -g T{ē_k}, T = P̂Δ (the raw error when P̂ is not given:
    an exact inverse cancels what it is built from), so with ν_new independent of the term,
    E||e_new||² = ||b - g T b||² + E||ν||² + g² E||T ν||² / k, least at
    g* = <b, T b> / (||T b||² + E||T ν||² / k). b and E||T ν||² are estimated from the M
    errors' mean and spread (unbiased: E||T ē_M||² = ||T b||² + E||T ν||² / M). A term from one
    noisy trial whose bias is at the noise level would otherwise write that trial's noise into
    every later command: design 2 (Δ = L) then leaves sqrt(2) times the noise. g* is rounded in
    log2 to a power of two (1, 1/2, 1/4, ...), so that a spread far below the bias keeps the
    term whole and near-equal estimates decide alike. A spread within RESOLUTION_SPREADS x the
    law's ``norm_resolution`` is the float32 rounding of a noise-free vehicle, not noise: gain 1
    (the default mission's later terms are built from errors at that level)."""
    errs = [np.asarray(e, dtype=float) for e in errors]
    m = len(errs)
    if m < 2:
        return 1.0, ""

    def T(x):
        x = _learnable(law, x)
        return law.model.apply(law.Delta.apply(x)) if law.model is not None else x

    mean = np.mean(errs, axis=0)
    dev = [e - mean for e in errs]
    spread = np.sqrt(sum(_dot(d, d) for d in dev) / (m - 1))
    if spread <= RESOLUTION_SPREADS * law.norm_resolution:
        return 1.0, ""  # the trials differ by the measurement's rounding only: no noise to judge
    Tm = T(mean)
    Tdev = [T(d) for d in dev]
    var_T = sum(_dot(t, t) for t in Tdev) / (m - 1)  # E||T ν||²
    cross = sum(_dot(_learnable(law, d), t) for d, t in zip(dev, Tdev, strict=True)) / (
        m - 1
    )  # E<ν, T ν>
    b_Tb = _dot(_learnable(law, mean), Tm) - cross / m
    Tb2 = _dot(Tm, Tm) - var_T / m
    denom = max(Tb2, 0.0) + var_T / max(int(k), 1)
    if denom <= 0.0:
        return 1.0, ""
    g_star = max(b_Tb, 0.0) / denom
    if g_star <= 0.0:
        g = 0.0
    else:
        g = float(min(1.0, 2.0 ** np.round(np.log2(g_star))))
    if g >= 1.0:
        return 1.0, ""
    ratio = max(Tb2, 0.0) / max(var_T / max(int(k), 1), 1e-300)
    head = f"noise: the term's noise against the error it removes (bias/noise energy {ratio:.3g})"
    if g < law.min_term_gain:
        return g, f"{head}: term not added, law frozen"
    return g, f"{head}: term added at gain {g:g}"


def _learnable(law: LearningLaw, e: np.ndarray) -> np.ndarray:
    """e with the samples no command can change set to zero (they are noise only)."""
    if law.skip_samples <= 0:
        return e
    out = np.array(e, dtype=float)
    out[: law.skip_samples] = 0.0
    return out


def _out_of_bounds(s: np.ndarray, max_abs: float, max_step: float) -> int:
    return limit_learning_signal(s, max_abs, max_step)[1]
