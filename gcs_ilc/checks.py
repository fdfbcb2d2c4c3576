"""``gcs-ilc check``: the paper's guideline checks and the finite-trial truth for a mission."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gcs_ilc.core import design as dz
from gcs_ilc.laws import Design, build_design, initial_error
from gcs_ilc.mission import Mission

WIRE_JITTER_RELATIVE = 1e-5  # measured: default mission at 0 and at 80 deg, design 2
MAX_LIFTED_SAMPLES = 4000  # 128 MB per N x N matrix; beyond this the finite-trial check is skipped


@dataclass(frozen=True)
class CheckReport:
    mission: Mission
    design: Design
    band: list
    finite: dz.FiniteTrialCheck | None
    predicted_norms: list  # ||e_0||, ||e_a||, ||e_b||, ||e_c|| on the nominal model
    warnings: list

    @property
    def ok(self) -> bool:
        finite_ok = self.finite is None or self.finite.converges
        return finite_ok and all(c.ok for c in self.band)


def predicted_final_errors(mission: Mission, d: Design, updates: int = 2) -> list[np.ndarray]:
    """Fixed points of the finite-trial learning on the nominal model: e_a, then e_b, e_c...
    after each Δ term (eqs. (7), (19) without assuming the trial's operators commute):
    s* = (I - M)^-1 (QL e_0 + Σ Δ{e}), e* = e_0 - P s*."""
    n = mission.n_samples
    e0 = initial_error(mission, d)
    M = dz.iteration_matrix(d.model, d.Q, d.L, n)
    I_M = np.eye(n) - M
    drive = (d.Q * d.L).apply(e0)
    errors = [e0]
    compensation = np.zeros(n)
    for i in range(1 + (updates if d.Delta is not None else 0)):
        if i > 0:
            compensation = compensation + d.Delta.apply(errors[-1])
        s_star = np.linalg.solve(I_M, drive + compensation)
        errors.append(e0 - d.model.apply(s_star))
    return errors


def run_checks(mission: Mission) -> CheckReport:
    d = build_design(mission)
    band = dz.band_checks(d.model, d.Q, d.L, mission.sample_time_s, mission.ilc.band_hz, d.kmn)
    warnings = []
    finite = None
    predicted = []
    if mission.n_samples <= MAX_LIFTED_SAMPLES:
        finite = dz.finite_trial_check(d.model, d.Q, d.L, mission.n_samples)
        if finite.converges:
            predicted = [float(np.linalg.norm(e)) for e in predicted_final_errors(mission, d)]
    else:
        warnings.append(
            f"trial of {mission.n_samples} samples: finite-trial check skipped "
            f"(above {MAX_LIFTED_SAMPLES})"
        )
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
            f"about {WIRE_JITTER_RELATIVE:g} relative once learning has converged, so whether and "
            "when eq. (6) fires can depend on the absolute heading; plateau does not"
        )
    return CheckReport(mission, d, band, finite, predicted, warnings)


def format_report(rep: CheckReport) -> str:
    m, d = rep.mission, rep.design
    lines = [
        f"mission {m.name}: {m.n_samples} samples at {m.sample_time_s:g} s, {d.label}",
        f"band of interest: 0 - {m.ilc.band_hz:g} Hz",
    ]
    for c in rep.band:
        op = "<" if c.strict else "<="
        lines.append(
            f"  {c.equation:5s} ||{c.name}|| = {c.peak:.4f} at {c.peak_hz:.3f} Hz "
            f"{op} 1: {'ok' if c.ok else 'FAIL'} (margin {c.margin:+.4f})"
        )
    if rep.finite is not None:
        f = rep.finite
        lines.append(
            f"  finite trial (N = {f.n_samples}): spectral radius {f.spectral_radius:.4f}, "
            f"2-norm {f.norm_2:.4f}: "
            + ("converges" if f.converges else "DIVERGES on this trial length")
        )
    if rep.predicted_norms:
        names = ["e_0", "e_a = Γe_0", "e_b = ΩΓe_a", "e_c = ΩΓe_b"]
        lines.append("predicted on the nominal model (finite trial):")
        for name, v in zip(names, rep.predicted_norms, strict=False):
            lines.append(f"  ||{name}|| = {v:.6g}")
    for w in rep.warnings:
        lines.append(f"warning: {w}")
    lines.append("result: " + ("ok" if rep.ok else "FAIL"))
    return "\n".join(lines)
