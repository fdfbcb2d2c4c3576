"""``gcs-ilc check``: the paper's guideline checks and the finite-trial truth for a mission."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from gcs_ilc.core import design as dz
from gcs_ilc.laws import Design, build_design, initial_error
from gcs_ilc.mission import Mission

WIRE_JITTER_RELATIVE = 1e-5  # measured: default mission at 0 and at 80 deg, design 2
MAX_LIFTED_SAMPLES = 4000  # kept for callers that build lifted matrices; check itself has no limit
NUMERICAL_FLOOR = 1e-9
"""A predicted error below this fraction of ||e_0|| is zero to the arithmetic: that the next
one is not smaller is rounding, not growth."""


@dataclass(frozen=True)
class CheckReport:
    mission: Mission
    design: Design
    band: list
    finite: dz.FiniteTrialCheck | None
    predicted_norms: list  # ||e_0||, ||e_a||, ||e_b||, ||e_c|| on the nominal model
    warnings: list
    finite_plant: dz.FiniteTrialCheck | None = None  # the same on sitl.plant, when it differs
    predicted_plant_norms: list = field(default_factory=list)
    failures: list = field(default_factory=list)  # every reason the check fails, one line each

    @property
    def ok(self) -> bool:
        return not self.failures


def predicted_final_errors(
    mission: Mission, d: Design, updates: int = 2, plant: bool = False
) -> list[np.ndarray]:
    """Fixed points of the finite-trial learning without noise on the nominal model (or, with
    ``plant``, on ``sitl.plant``): e_0, e_a, then e_b, e_c... after each Δ term (eqs. (7),
    (19) without assuming the trial's operators commute); matrix-free for long trials."""
    P = d.plant if plant else d.model
    e0 = initial_error(mission, d, plant=plant)
    return dz.fixed_point_errors(P, d.model, d.Q, d.L, d.Delta, e0, updates)


ROUNDING_RELATIVE = 1e-9
"""Two predicted errors closer than this (relative) are equal to the arithmetic: the later is
not growth but a Δ term that gains nothing."""

_NAMES = ["e_0", "e_a", "e_b", "e_c", "e_d", "e_e"]


def growth_failures(norms, where: str) -> list[str]:
    """One line per predicted final error that grows on the one before it: above it by more
    than rounding (ROUNDING_RELATIVE), or not finite. Errors at the numerical floor never
    count."""
    out = []
    if not norms:
        return out
    floor = NUMERICAL_FLOOR * norms[0]
    for i in range(1, len(norms)):
        prev, cur = norms[i - 1], norms[i]
        if not np.isfinite(cur) or (cur > prev * (1 + ROUNDING_RELATIVE) and prev > floor):
            out.append(
                f"predicted ||{_NAMES[i]}|| = {cur:.6g} is not below ||{_NAMES[i - 1]}|| = "
                f"{prev:.6g} on {where}"
            )
    return out


def stagnation_warnings(norms, where: str) -> list[str]:
    """One line per predicted final error equal to the one before it to rounding (above the
    numerical floor): that step's Δ term changes nothing, and the guard withdraws it."""
    out = []
    if not norms:
        return out
    floor = NUMERICAL_FLOOR * norms[0]
    for i in range(1, len(norms)):
        prev, cur = norms[i - 1], norms[i]
        if prev > floor and np.isfinite(cur) and abs(cur - prev) <= prev * ROUNDING_RELATIVE:
            out.append(
                f"predicted ||{_NAMES[i]}|| = {cur:.6g} equals ||{_NAMES[i - 1]}|| to rounding on "
                f"{where}: that step's Δ term gains nothing (the guard withdraws it)"
            )
    return out


def _same_filter(a, b) -> bool:
    return (a.num, a.den, a.lead) == (b.num, b.den, b.lead)


def run_checks(mission: Mission) -> CheckReport:
    d = build_design(mission)
    band = dz.band_checks(d.model, d.Q, d.L, mission.sample_time_s, mission.ilc.band_hz, d.kmn)
    warnings, failures = [], []
    for c in band:
        if not c.ok:
            failures.append(f"{c.equation} ||{c.name}|| = {c.peak:.4g} at {c.peak_hz:.3f} Hz")
    n = mission.n_samples
    on_plant = not _same_filter(d.plant, d.model)
    finite = dz.finite_trial_check(d.model, d.Q, d.L, n)
    finite_plant = dz.finite_trial_check(d.plant, d.Q, d.L, n) if on_plant else None
    predicted, predicted_plant = [], []
    for f, where, plant in (
        (finite, "the nominal model", False),
        (finite_plant, "sitl.plant", True),
    ):
        if f is None:
            continue
        if not f.solver_converged:
            warnings.append(
                f"finite trial on {where}: the eigenvalue solver stopped short of its "
                f"tolerance; spectral radius about {f.spectral_radius:.4g}"
            )
        if not f.converges:
            failures.append(
                f"finite trial on {where}: spectral radius {f.spectral_radius:.4g} >= 1 "
                "(the learning diverges on this trial length)"
            )
            continue
        norms = [float(np.linalg.norm(e)) for e in predicted_final_errors(mission, d, plant=plant)]
        (predicted_plant if plant else predicted).extend(norms)
        failures.extend(growth_failures(norms, where))
        warnings.extend(stagnation_warnings(norms, where))
    if (
        mission.sitl.noise_std_deg > 0
        and not mission.sitl.noise_frozen
        and mission.ilc.convergence == "paper"
    ):
        warnings.append(
            "fresh measurement noise with convergence: paper: eq. (6) with sigma = "
            f"{mission.ilc.sigma:g} will almost never hold (the norm jitters by more); "
            "consider ilc.convergence: plateau"
        )
    if mission.ilc.convergence == "paper" and mission.ilc.sigma < WIRE_JITTER_RELATIVE * 10:
        warnings.append(
            f"convergence: paper with sigma = {mission.ilc.sigma:g}: over MAVLink (and in "
            "simulate, which models it) the float32 heading resolution makes ||e_j|| jitter by "
            f"about {WIRE_JITTER_RELATIVE:g} relative once learning has converged; gcs-ilc "
            "decides eq. (6)'s <= within that resolution so that fly and simulate agree"
        )
    return CheckReport(
        mission, d, band, finite, predicted, warnings, finite_plant, predicted_plant, failures
    )


def monotone_line(f: dz.FiniteTrialCheck) -> str:
    """What ``FiniteTrialCheck.monotone`` says, in words: ||M||_2 < 1 (judged by its upper
    value) means s_{j+1} - s* = M (s_j - s*) shrinks in norm every trial from any start: the
    learning never grows on its way to the limit (no transient growth). The error follows,
    e_j - e* = -P (s_j - s*) without noise, so ||e_j - e*|| <= ||P|| ||M||_2^j ||s_0 - s*||."""
    upper = f.norm_2_upper
    if not np.isfinite(upper):
        return (
            "monotone: unknown (the 2-norm has no upper value here: a Lanczos estimate "
            f"{f.norm_2:.4f} from below)"
        )
    value = (
        f"{upper:.4f}"
        if abs(upper - f.norm_2) <= 1e-12 * upper
        else f"{f.norm_2:.4f} (at most {upper:.4f})"
    )
    if f.monotone:
        return (
            f"monotone: yes (2-norm {value} < 1): every trial brings the learned signal "
            "closer to its limit, by that factor at least (no transient growth)"
        )
    return (
        f"monotone: no (2-norm {value} >= 1): the learned signal can move away from its "
        "limit for some trials (transient growth)" + ("" if f.converges else "; here it diverges")
    )


def format_report(rep: CheckReport) -> str:
    m, d = rep.mission, rep.design
    lines = [
        f"mission {m.name}: {m.n_samples} samples at {m.sample_time_s:g} s, {d.label}",
        f"band of interest: 0 - {m.ilc.band_hz:g} Hz",
        *(f"  {note}" for note in d.notes),
    ]
    for c in rep.band:
        op = "<" if c.strict else "<="
        lines.append(
            f"  {c.equation:5s} ||{c.name}|| = {c.peak:.4f} at {c.peak_hz:.3f} Hz "
            f"{op} 1: {'ok' if c.ok else 'FAIL'} (margin {c.margin:+.4f})"
        )
    names = ["e_0", "e_a = Γe_0", "e_b = ΩΓe_a", "e_c = ΩΓe_b"]
    for f, norms, where in (
        (rep.finite, rep.predicted_norms, "the nominal model"),
        (rep.finite_plant, rep.predicted_plant_norms, "sitl.plant"),
    ):
        if f is None:
            continue
        lines.append(
            f"  finite trial{'' if f is rep.finite else ' on ' + where} (N = {f.n_samples}): "
            "spectral radius "
            f"{f.spectral_radius:.4f}, 2-norm {f.norm_2:.4f}: "
            + ("converges" if f.converges else "DIVERGES on this trial length")
        )
        lines.append(f"    {monotone_line(f)}")
        if norms:
            lines.append(f"predicted on {where} (finite trial):")
            for name, v in zip(names, norms, strict=False):
                lines.append(f"  ||{name}|| = {v:.6g}")
    for fail in rep.failures:
        lines.append(f"FAIL: {fail}")
    for w in rep.warnings:
        lines.append(f"warning: {w}")
    lines.append("result: " + ("ok" if rep.ok else "FAIL"))
    return "\n".join(lines)
