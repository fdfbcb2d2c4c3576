"""From a validated mission to the core's filters and learning law (no I/O, no MAVLink)."""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from gcs_ilc.core import design
from gcs_ilc.core.filters import Filter, TransferFunction
from gcs_ilc.core.learning import LearningLaw
from gcs_ilc.errors import FilterError, MissionError
from gcs_ilc.mission import CompensatorSpec, FilterSpec, InverseSpec, LowpassSpec, Mission


@dataclass(frozen=True)
class Design:
    """The mission's filters: nominal model P̂, Q, L, Δ (None: traditional ILC), the plant
    that stands in for the vehicle in ``simulate``, and (k, m, n) of Δ."""

    model: TransferFunction
    plant: TransferFunction
    Q: Filter
    L: Filter
    Delta: Filter | None
    kmn: tuple | None
    label: str  # "design 2 (k=1, m=0, n=1)" or "traditional ILC"
    notes: tuple = ()  # choices build_design made (the noise-robust edge rule)


def _tf(spec: FilterSpec) -> TransferFunction:
    return TransferFunction(spec.num, spec.den, spec.lead)


def build_design(mission: Mission) -> Design:
    """Build Q, L and Δ as the mission asks; design problems become MissionError lines."""
    if not isinstance(mission.model, FilterSpec) or not isinstance(
        mission.ilc.compensator, CompensatorSpec | None
    ):  # model: identify / compensator: auto are resolved first (gcs_ilc/identification.py)
        raise MissionError([f"{mission.source}: model: expected a model, got one still to come"])
    try:
        model = _tf(mission.model)
        plant = _tf(mission.sitl.plant)
        q = mission.ilc.Q
        lspec = mission.ilc.L
        L = _build_l(model, lspec)
        notes = ()
        if isinstance(q, LowpassSpec):
            edge = "hold" if q.edge == "auto" else q.edge
            Q = design.butterworth_q(
                q.cutoff_hz, q.order, mission.sample_time_s, q.zero_phase, edge
            )
            if q.zero_phase and mission.ilc.noise_robust:
                if q.edge == "auto":
                    Q, notes = _quietest_edge(
                        mission.model, lspec, q, mission.sample_time_s, mission.n_samples
                    )
                else:  # a written edge rule is the user's choice: kept, and said so
                    notes = (
                        f"noise_robust: Q edge rule {q.edge} as written (edge: auto would "
                        "choose by finite-trial noise gain)",
                    )
        else:
            Q = _tf(q)
        comp = mission.ilc.compensator
        if comp is None:
            return Design(model, plant, Q, L, None, None, "traditional ILC", notes)
        kmn = (comp.k, comp.m, comp.n)
        # P̂L = g exactly when L is the exact inverse: eq. (12) is built with the pairs cancelled
        Delta = design.compensator(model, Q, L, *kmn, pl_gain=design.exact_inverse_gain(model, L))
    except FilterError as exc:
        raise MissionError(
            [f"{mission.source}: ilc: expected a realisable design, got {exc}"]
        ) from exc
    k_m_n = f"k={kmn[0]}, m={kmn[1]}, n={kmn[2]}"
    label = f"design {comp.design} ({k_m_n})" if comp.design else f"custom Δ {k_m_n}"
    return Design(model, plant, Q, L, Delta, kmn, label, notes)


def _build_l(model: TransferFunction, lspec) -> Filter:
    if isinstance(lspec, InverseSpec):
        return design.inverse_l(model, lspec.gain, lspec.method)
    return _tf(lspec)


@functools.lru_cache(maxsize=64)
def _quietest_edge(
    model_spec: FilterSpec, lspec, q: LowpassSpec, sample_time_s: float, n: int
) -> tuple[Filter, tuple]:
    """noise_robust with ``edge: auto``: the zero-phase edge rule whose finite-trial map
    converges and whose noise gain (learned noise per unit of measurement noise, on the nominal
    model) is the smallest. It depends on P̂, L, Q and N only, not on Δ: cached, so choosing a
    compensator (which builds a design per candidate) judges the edges once, not per design."""
    model = _tf(model_spec)
    L = _build_l(model, lspec)
    skip = max(0, int(np.argmax(np.asarray(model.num) != 0.0)) - model.lead)
    gains = {}
    for edge in ("hold", "zero", "even", "odd"):
        Q = design.butterworth_q(q.cutoff_hz, q.order, sample_time_s, True, edge)
        if design.finite_trial_check(model, Q, L, n).converges:
            gains[edge] = (design.noise_gain(model, Q, L, n, skip), Q)
    if not gains:
        Q = design.butterworth_q(q.cutoff_hz, q.order, sample_time_s, True, "hold")
        return Q, ("noise_robust: no edge rule's finite-trial map converges; Q edge rule hold",)
    best = min(gains, key=lambda k: gains[k][0])
    listed = ", ".join(f"{k} {v[0]:.3g}" for k, v in gains.items())
    return gains[best][1], (f"noise_robust: Q edge rule {best} (finite-trial noise gain {listed})",)


def norm_resolution(mission: Mission) -> float:
    """How finely ||e_j|| is measured: headings arrive as float32 radians, whose spacing at the
    trial's largest heading is u; rounding moves each sample by at most u/2, the norm by at
    most sqrt(N) u/2."""
    r = np.asarray(mission.reference)
    wrapped = np.abs((r + 180.0) % 360.0 - 180.0)
    ulp_rad = float(np.spacing(np.float32(np.deg2rad(max(float(wrapped.max()), 1.0)))))
    return 0.5 * np.rad2deg(ulp_rad) * np.sqrt(r.size)


def model_delay(d: Design) -> int:
    """Samples of the nominal model's pure delay: no command changes them."""
    num = np.asarray(d.model.num)
    return max(0, int(np.argmax(num != 0.0)) - d.model.lead)


def learning_law(mission: Mission, d: Design) -> LearningLaw:
    ilc, safety = mission.ilc, mission.safety
    robust = ilc.noise_robust
    convergence = ilc.convergence
    if robust and convergence == "plateau":
        convergence = "averaged"
    return LearningLaw(
        Q=d.Q,
        L=d.L,
        Delta=d.Delta,
        model=d.model,
        sigma=ilc.sigma,
        convergence=convergence,
        plateau_tolerance=ilc.plateau_tolerance,
        plateau_trials=ilc.plateau_trials,
        guard=ilc.guard,
        max_learning_signal_deg=min(
            safety.max_learning_signal_deg, safety.max_command_deviation_deg
        ),
        max_learning_step_deg=safety.max_learning_rate_deg_s * mission.sample_time_s,
        norm_resolution=norm_resolution(mission),
        skip_samples=model_delay(d) if robust else 0,
        average_trials=ilc.average_trials if robust else 1,
    )


def initial_error(mission: Mission, d: Design, plant: bool = False) -> np.ndarray:
    """e_0 = r - y_0 for the nominal model (or the sitl plant): y_0 - r[0] = P{r - r[0]}."""
    r = mission.reference
    P = d.plant if plant else d.model
    return r - (r[0] + P.apply(r - r[0]))
