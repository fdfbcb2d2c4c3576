"""``ilc.compensator: auto``: choose (k, m, n) of eq. (12) from a bounded set.

For each candidate, Δ is built on the model P̂ (as the campaign will build it) and the
finite-trial learning is predicted to its fixed points (eqs. (7), (19) without assuming the
trial's operators commute): s* = (I - M)^-1 (QL e_0 + Σ Δ{e}), e* = e_0 - P s*, with
M = Q(1 - L P). The prediction is made on P̂ and on the plants at ±2 standard deviations
along each principal axis of the identified parameter covariance; the candidate's score is
the worst of these final errors (after two Δ updates), floored at the wire's resolution.
The traditional map M must contract on the finite trial (spectral radius < 1) on P̂, and
only candidates whose update map e -> T e, T = I - P̂ (I - M)^-1 Δ, does not
expand (spectral radius <= 1; it is exactly 1 on what no update can change, such as the first
sample behind the plant's delay) are eligible. Among those within 1 % of the best score, the
simplest (smallest k + m + n) wins.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import linalg

from gcs_ilc.errors import FilterError

from .blas import single_threaded
from .design import compensator
from .filters import Filter, TransferFunction

__all__ = ["CANDIDATES", "Candidate", "Choice", "choose_compensator", "perturbed_plants"]

CANDIDATES = ((1, 0, 0),) + tuple((k, m, n) for n in (1, 2) for k in (1, 2) for m in (0, 1))
"""(1, 0, 0) is Δ = QL (design 1; k and m do not matter when n = 0), then k, n in {1, 2} and
m in {0, 1}: Table 1's four designs and five more."""

MAX_SAMPLES = 2000  # the lifted analysis is O(N^3) per plant and candidate
RHO_TOLERANCE = 1e-6  # rho(T) up to 1 + this counts as not expanding (rounding)
WIRE_RESOLUTION_DEG = 1e-5  # float32 heading on the MAVLink wire, about 1e-5 deg


@dataclass(frozen=True)
class Candidate:
    kmn: tuple
    spectral_radius: float  # of T on the model, finite trial
    predicted_norm: float  # ||e_c|| on the model
    worst_norm: float  # max ||e_c|| over the model and the perturbed plants
    eligible: bool
    note: str = ""


@dataclass(frozen=True)
class Choice:
    kmn: tuple
    candidates: tuple
    n_plants: int  # plants the score was taken over (1: the model alone)
    e0_norm: float
    ea_norm: float  # traditional ILC's final error on the model
    floor: float

    def explain(self) -> list[str]:
        lines = [
            f"compensator auto: (k, m, n) from {len(self.candidates)} candidates, scored by "
            f"the worst predicted ||e_c|| over {self.n_plants} plant(s) "
            + (
                "(the model and ±2σ along each axis of its parameter covariance)"
                if self.n_plants > 1
                else "(the model alone: no uncertainty known)"
            ),
            f"  traditional ILC on the model: ||e_a|| = {self.ea_norm:.6g} "
            f"(||e_0|| = {self.e0_norm:.6g}); floor {self.floor:.3g}",
            "    k m n   rho(T)   ||e_c|| model   worst ||e_c||",
        ]
        for c in self.candidates:
            mark = "  <- chosen" if c.kmn == self.kmn else ""
            why = "" if c.eligible else f"  excluded: {c.note}"
            lines.append(
                f"    {c.kmn[0]} {c.kmn[1]} {c.kmn[2]}   {c.spectral_radius:7.4f}   "
                f"{c.predicted_norm:13.6g}   {c.worst_norm:13.6g}{mark}{why}"
            )
        lines.append(
            f"  chosen: (k, m, n) = {self.kmn}, the simplest (smallest k + m + n) of the eligible "
            "candidates whose worst ||e_c|| (floored) is within 1 % of the best"
        )
        return lines


def perturbed_plants(model: TransferFunction, orders, covariance, scale: float = 2.0):
    """The model and the plants at theta ± scale·sqrt(λ_i)·v_i for each eigenpair of the
    covariance (theta = a_1..a_na, b_0..b_{nb-1}); unstable ones are left out."""
    plants = [model]
    if covariance is None:
        return plants
    na, nb, nk = orders
    den = np.asarray(model.den, dtype=float) / model.den[0]
    num = np.asarray(model.num, dtype=float) / model.den[0]
    theta = np.concatenate([den[1 : na + 1], num[nk : nk + nb]])
    lam, vec = np.linalg.eigh(np.asarray(covariance, dtype=float))
    for li, vi in zip(lam, vec.T, strict=True):
        if li <= 0:
            continue
        for sign in (1.0, -1.0):
            th = theta + sign * scale * np.sqrt(li) * vi
            p = TransferFunction(
                np.concatenate([np.zeros(nk), th[na:]]), np.concatenate([[1.0], th[:na]])
            )
            if p.is_stable:
                plants.append(p)
    return plants


def _fixed_points(P: Filter, Q, L, deltas, e0_dev, n, check: bool = False):
    """Final errors after 0, 1, 2 Δ updates, for every Δ in ``deltas``, on plant P."""
    M = (Q * (1.0 - L * P)).lifted(n)
    if check:
        rho_m = float(np.max(np.abs(np.linalg.eigvals(M))))
        if not rho_m < 1.0:
            raise FilterError(
                "compensator auto: the learning map Q(1 - LP) does not contract on this "
                f"trial (spectral radius {rho_m:.4g})"
            )
    lu = linalg.lu_factor(np.eye(n) - M)
    e0 = e0_dev(P)
    drive = (Q * L).apply(e0)
    e_a = e0 - P.apply(linalg.lu_solve(lu, drive))
    out = []
    for D in deltas:
        comp = np.zeros(n)
        errors = [e_a]
        for _ in range(2):
            comp = comp + D.apply(errors[-1])
            errors.append(e0 - P.apply(linalg.lu_solve(lu, drive + comp)))
        out.append(errors)
    return e0, e_a, out, lu


@single_threaded
def choose_compensator(
    model: TransferFunction,
    Q: Filter,
    L: Filter,
    reference_deg,
    orders=None,
    covariance=None,
    candidates=CANDIDATES,
    delta_of=None,
) -> Choice:
    """Pick (k, m, n) as the module docstring says. ``reference_deg``: the trial's r; e_0 of
    plant P is r - r[0] - P{r - r[0]} (trials start from rest). ``delta_of(kmn)``: the Δ the
    campaign will fly for that candidate (default: eq. (12) on the model)."""
    r = np.asarray(reference_deg, dtype=float)
    n = r.size
    if n > MAX_SAMPLES:
        raise FilterError(
            f"compensator auto: a trial of at most {MAX_SAMPLES} samples (the lifted analysis "
            f"is O(N^3)), got {n}; give the compensator explicitly"
        )
    dev = r - r[0]

    def e0_of(P):
        return dev - P.apply(dev)

    if delta_of is None:

        def delta_of(kmn):
            return compensator(model, Q, L, *kmn)

    deltas = [delta_of(kmn) for kmn in candidates]
    plants = perturbed_plants(model, orders, covariance) if orders else [model]
    e0, e_a, nominal, lu = _fixed_points(model, Q, L, deltas, e0_of, n, check=True)
    worst = np.array([np.linalg.norm(errs[-1]) for errs in nominal])
    for P in plants[1:]:
        _, _, res, _ = _fixed_points(P, Q, L, deltas, e0_of, n)
        worst = np.maximum(worst, [np.linalg.norm(errs[-1]) for errs in res])
    floor = WIRE_RESOLUTION_DEG * np.sqrt(n)
    Pl = model.lifted(n)
    cands = []
    for kmn, D, errs, w in zip(candidates, deltas, nominal, worst, strict=True):
        T = np.eye(n) - Pl @ linalg.lu_solve(lu, D.lifted(n))
        rho = float(np.max(np.abs(np.linalg.eigvals(T))))
        ok = bool(rho <= 1.0 + RHO_TOLERANCE and np.isfinite(w))
        note = "" if ok else f"rho(T) = {rho:.6g} > 1: the updates expand the error"
        cands.append(Candidate(kmn, rho, float(np.linalg.norm(errs[-1])), float(w), ok, note))
    eligible = [c for c in cands if c.eligible]
    if not eligible:
        raise FilterError("compensator auto: every candidate's update map expands the error")
    score = {c.kmn: max(c.worst_norm, floor) for c in eligible}
    best = min(score.values())
    near = [c for c in eligible if score[c.kmn] <= 1.01 * best]
    chosen = min(near, key=lambda c: (sum(c.kmn), c.kmn))
    return Choice(
        chosen.kmn,
        tuple(cands),
        len(plants),
        float(np.linalg.norm(e0)),
        float(np.linalg.norm(e_a)),
        float(floor),
    )
