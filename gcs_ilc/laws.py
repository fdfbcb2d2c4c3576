"""From a validated mission to the core's filters and learning law (no I/O, no MAVLink)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gcs_ilc.core import design
from gcs_ilc.core.filters import Filter, TransferFunction
from gcs_ilc.core.learning import LearningLaw
from gcs_ilc.errors import FilterError, MissionError
from gcs_ilc.mission import FilterSpec, InverseSpec, LowpassSpec, Mission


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


def _tf(spec: FilterSpec) -> TransferFunction:
    return TransferFunction(spec.num, spec.den, spec.lead)


def build_design(mission: Mission) -> Design:
    """Build Q, L and Δ as the mission asks; design problems become MissionError lines."""
    try:
        model = _tf(mission.model)
        plant = _tf(mission.sitl.plant)
        q = mission.ilc.Q
        if isinstance(q, LowpassSpec):
            Q = design.butterworth_q(
                q.cutoff_hz, q.order, mission.sample_time_s, q.zero_phase, q.edge
            )
        else:
            Q = _tf(q)
        lspec = mission.ilc.L
        if isinstance(lspec, InverseSpec):
            L = design.inverse_l(model, lspec.gain, lspec.method)
        else:
            L = _tf(lspec)
        comp = mission.ilc.compensator
        if comp is None:
            return Design(model, plant, Q, L, None, None, "traditional ILC")
        kmn = (comp.k, comp.m, comp.n)
        Delta = design.compensator(model, Q, L, *kmn)
    except FilterError as exc:
        raise MissionError(
            [f"{mission.source}: ilc: expected a realisable design, got {exc}"]
        ) from exc
    k_m_n = f"k={kmn[0]}, m={kmn[1]}, n={kmn[2]}"
    label = f"design {comp.design} ({k_m_n})" if comp.design else f"custom Δ {k_m_n}"
    return Design(model, plant, Q, L, Delta, kmn, label)


def learning_law(mission: Mission, d: Design) -> LearningLaw:
    ilc, safety = mission.ilc, mission.safety
    return LearningLaw(
        Q=d.Q,
        L=d.L,
        Delta=d.Delta,
        sigma=ilc.sigma,
        convergence=ilc.convergence,
        plateau_tolerance=ilc.plateau_tolerance,
        plateau_trials=ilc.plateau_trials,
        guard=ilc.guard,
        max_learning_signal_deg=min(
            safety.max_learning_signal_deg, safety.max_command_deviation_deg
        ),
        max_learning_step_deg=safety.max_learning_rate_deg_s * mission.sample_time_s,
    )


def initial_error(mission: Mission, d: Design, plant: bool = False) -> np.ndarray:
    """e_0 = r - y_0 for the nominal model (or the sitl plant): y_0 - r[0] = P{r - r[0]}."""
    r = mission.reference
    P = d.plant if plant else d.model
    return r - (r[0] + P.apply(r - r[0]))
