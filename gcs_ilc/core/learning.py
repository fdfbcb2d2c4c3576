"""Algorithm 1 as a small, pure state machine.

``learn(law, state, e_j)`` takes the learning state that produced trial j and that trial's
error, and returns the new state, whose ``s`` is the learning signal of trial j + 1:

- before the first convergence, eq. (2): s_{j+1} = Q{s_j + L{e_j}};
- after it, eqs. (10)-(11): s_{j+1} = Q{s_j + L{e_j}} + Σ_{e ∈ E} Δ{e}, where E holds the
  error of every trial at which the error had converged (eq. (6) or the plateau rule).

A guard (on by default) keeps what eq. (19) promises: the final errors in E must decrease. When
a newly converged error is not below the last element of E, that element's term is withdrawn and
no further terms are added. Without it, a law whose Ω exceeds 1 somewhere the error lives can
make every update worse (seen with a causal Q and a one-step-lead inverse).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from .filters import Filter

CONVERGENCE_RULES = ("paper", "plateau")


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

    def __post_init__(self):
        if self.convergence not in CONVERGENCE_RULES:
            raise ValueError(f"convergence must be paper or plateau, got {self.convergence!r}")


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


def paper_converged(norm_j: float, norm_prev: float, sigma: float) -> bool:
    """Eq. (6): ||e_j|| <= ||e_{j-1}|| and | ||e_j|| - ||e_{j-1}|| | / ||e_{j-1}|| < σ."""
    if norm_j > norm_prev:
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
        prev = 0.0
        for t in range(out.size):
            out[t] = min(max(out[t], prev - max_step), prev + max_step)
            prev = out[t]
    changed = int(np.count_nonzero(out != s))
    return out, changed


def learn(law: LearningLaw, state: LearningState, e_j) -> Update:
    """One step of Algorithm 1 from a valid trial's error e_j = r - y_j."""
    e_j = np.asarray(e_j, dtype=float)
    if e_j.shape != state.s.shape:
        raise ValueError(f"e_j must have shape {state.s.shape}, got {e_j.shape}")
    if not np.all(np.isfinite(e_j)):
        raise ValueError("e_j must be finite everywhere (invalid trials are not learned from)")
    norm = float(np.linalg.norm(e_j))
    terms_now = state.n_terms

    eq6 = bool(state.norms) and paper_converged(norm, state.norms[-1], law.sigma)
    if law.convergence == "paper":
        converged = eq6
    else:
        same_law = [n for n, t in zip(state.norms, state.law_terms, strict=True) if t == terms_now]
        converged = plateau_converged(same_law + [norm], law.plateau_tolerance, law.plateau_trials)

    final_errors = state.final_errors
    compensation = state.compensation
    frozen = state.frozen
    withdrawn = state.withdrawn
    law_updated = withdrew = False
    notes = []
    if converged and law.Delta is not None and not frozen:
        if law.guard and final_errors and norm >= np.linalg.norm(final_errors[-1]):
            last = final_errors[-1]
            final_errors = final_errors[:-1]
            compensation = _sum_terms(law.Delta, final_errors, state.s.size)
            frozen, withdrew = True, True
            withdrawn += 1
            notes.append(
                f"guard: converged error {norm:.6g} not below the last final error "
                f"{np.linalg.norm(last):.6g}; withdrew that term and froze the law"
            )
        else:
            final_errors = final_errors + (e_j.copy(),)
            compensation = compensation + law.Delta.apply(e_j)
            law_updated = True

    s_next = law.Q.apply(state.s + law.L.apply(e_j)) + compensation
    s_next, clamped = limit_learning_signal(
        s_next, law.max_learning_signal_deg, law.max_learning_step_deg
    )
    if clamped:
        notes.append(f"safety: {clamped} samples of the learning signal clamped")
    new_state = replace(
        state,
        s=s_next,
        final_errors=final_errors,
        compensation=compensation,
        norms=state.norms + (norm,),
        converged=state.converged + (converged,),
        law_terms=state.law_terms + (terms_now,),
        frozen=frozen,
        withdrawn=withdrawn,
        clamped_samples=state.clamped_samples + clamped,
    )
    return Update(new_state, norm, converged, law_updated, withdrew, tuple(notes), eq6)


def _sum_terms(Delta: Filter, errors, n_samples: int) -> np.ndarray:
    total = np.zeros(n_samples)
    for e in errors:
        total = total + Delta.apply(e)
    return total
