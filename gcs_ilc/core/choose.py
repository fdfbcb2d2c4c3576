"""``ilc.compensator: auto``: choose (k, m, n) of eq. (12) from a bounded set.

For each candidate, Δ is built on the model P̂ (as the campaign will build it) and the
finite-trial learning is predicted to its fixed points (eqs. (7), (19) without assuming the
trial's operators commute): s* = (I - M)^-1 (QL e_0 + Σ Δ{e}), e* = e_0 - P s*, with
M = Q(1 - L P). The prediction is made on P̂ and on a set of plants around it: with a residual
bootstrap of the fit (gcs_ilc.core.identify.bootstrap), the bootstrap models on the edge of
its 90 % region (:func:`edge_plants`); else, with a parameter covariance, the plants at ±2
standard deviations along each of its principal axes. The traditional map M must contract on
the finite trial (spectral radius < 1) on P̂, and a candidate is eligible only if its update
map e -> T e, T = I - P (I - M)^-1 Δ, does not expand (spectral radius <= 1; it is exactly 1
on what no update can change, such as the first sample behind the plant's delay) on P̂ *and
on every plant of the set* where M contracts (robustness: the vehicle is somewhere in the
band, not at P̂). The candidate's score is the worst of its final errors (after two Δ
updates) over P̂ and the set, floored at the wire's resolution. Among the eligible candidates
within 1 % of the best score, the simplest (smallest k + m + n) wins.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import linalg

from gcs_ilc.errors import FilterError

from .blas import single_threaded
from .design import compensator
from .filters import Filter, TransferFunction

__all__ = [
    "CANDIDATES",
    "Candidate",
    "Choice",
    "choose_compensator",
    "edge_plants",
    "perturbed_plants",
]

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
    edge_spectral_radius: float = float("nan")  # the largest rho(T) over the plant set
    robust: bool = True  # T does not expand on any plant of the set


@dataclass(frozen=True)
class Choice:
    kmn: tuple
    candidates: tuple
    n_plants: int  # plants the score was taken over (1: the model alone)
    e0_norm: float
    ea_norm: float  # traditional ILC's final error on the model
    floor: float
    plants: str = ""  # where the plants around the model came from, in words
    skipped: tuple = ()  # (plant index, rho(M)) of plants where Q(1 - LP) does not contract

    def explain(self) -> list[str]:
        around = self.plants or (
            "the model and ±2σ along each axis of its parameter covariance"
            if self.n_plants > 1
            else "the model alone: no uncertainty known"
        )
        lines = [
            f"compensator auto: (k, m, n) from {len(self.candidates)} candidates, scored by "
            f"the worst predicted ||e_c|| over {self.n_plants} plant(s) ({around})",
            f"  traditional ILC on the model: ||e_a|| = {self.ea_norm:.6g} "
            f"(||e_0|| = {self.e0_norm:.6g}); floor {self.floor:.3g}",
        ]
        for i, rho in self.skipped:
            lines.append(
                f"  plant {i}: Q(1 - LP) does not contract there (rho = {rho:.4g}): L and Q "
                "are not robust on the band; that plant is left out of the score"
            )
        lines.append("    k m n   rho(T)   rho(T) edge   ||e_c|| model   worst ||e_c||")
        for c in self.candidates:
            mark = "  <- chosen" if c.kmn == self.kmn else ""
            why = "" if c.eligible else f"  excluded: {c.note}"
            edge = (
                f"{c.edge_spectral_radius:11.4f}"
                if np.isfinite(c.edge_spectral_radius)
                else f"{'-':>11s}"
            )
            lines.append(
                f"    {c.kmn[0]} {c.kmn[1]} {c.kmn[2]}   {c.spectral_radius:7.4f}   {edge}   "
                f"{c.predicted_norm:13.6g}   {c.worst_norm:13.6g}{mark}{why}"
            )
        dropped = [
            c.kmn
            for c in self.candidates
            if c.spectral_radius <= 1 + RHO_TOLERANCE and not c.robust
        ]
        if dropped:
            lines.append(
                "  dropped for robustness (their updates do not expand the error on the model "
                "but do on a plant around it): " + ", ".join(str(k) for k in dropped)
            )
        elif self.n_plants > 1:
            lines.append(
                "  dropped for robustness: none (every candidate that contracts on the "
                "model does on every plant around it)"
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


def edge_plants(model: TransferFunction, orders, thetas, level: float = 0.90):
    """Bootstrap models on the edge of their ``level`` region around the model: the models
    whose Mahalanobis distance from the model's theta (in the bootstrap covariance about it)
    is within the ``level`` quantile; of these, for each principal axis of that covariance and
    each sign, the one farthest along it (at most 2p plants, each once; unstable ones left
    out). ``thetas``: (B, p) in the order a_1..a_na, b_0..b_{nb-1}."""
    th = np.asarray(thetas, dtype=float)
    na, nb, nk = orders
    if th.ndim != 2 or th.shape[0] < 2 * th.shape[1]:
        return []
    den = np.asarray(model.den, dtype=float) / model.den[0]
    num = np.asarray(model.num, dtype=float) / model.den[0]
    theta = np.concatenate([den[1 : na + 1], num[nk : nk + nb]])
    dev = th - theta
    C = dev.T @ dev / dev.shape[0]
    lam, vec = np.linalg.eigh(C)
    keep_axes = lam > 1e-12 * max(float(lam.max()), 1e-300)
    z = (dev @ vec[:, keep_axes]) / np.sqrt(lam[keep_axes])
    dist = np.sqrt(np.sum(z**2, axis=1))
    inside = np.flatnonzero(dist <= np.quantile(dist, level))
    picked = []
    for j in range(z.shape[1]):
        for sign in (1.0, -1.0):
            i = int(inside[np.argmax(sign * z[inside, j])])
            if i not in picked:
                picked.append(i)
    out = []
    for i in picked:
        p = TransferFunction(
            np.concatenate([np.zeros(nk), th[i, na:]]), np.concatenate([[1.0], th[i, :na]])
        )
        if p.is_stable:
            out.append(p)
    return out


def _fixed_points(P: Filter, Q, L, deltas, e0_dev, n, check: bool = False, M=None):
    """Final errors after 0, 1, 2 Δ updates, for every Δ in ``deltas``, on plant P (``M``: its
    lifted Q(1 - LP) where already formed)."""
    if M is None:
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
    plants=None,
    plants_from: str = "",
) -> Choice:
    """Pick (k, m, n) as the module docstring says. ``reference_deg``: the trial's r; e_0 of
    plant P is r - r[0] - P{r - r[0]} (trials start from rest). ``delta_of(kmn)``: the Δ the
    campaign will fly for that candidate (default: eq. (12) on the model). ``plants``: the
    plants around the model to judge robustness and score on (e.g. :func:`edge_plants` of a
    bootstrap; ``plants_from`` says so in words); default: from ``covariance``."""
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
    if plants is not None:
        plants = [model, *plants]
    else:
        plants = perturbed_plants(model, orders, covariance) if orders else [model]
    e0, e_a, nominal, lu = _fixed_points(model, Q, L, deltas, e0_of, n, check=True)
    worst = np.array([np.linalg.norm(errs[-1]) for errs in nominal])
    lifted = [D.lifted(n) for D in deltas]

    def rho_T(P_lifted, lu_p, i):
        T = np.eye(n) - P_lifted @ linalg.lu_solve(lu_p, lifted[i])
        return float(np.max(np.abs(np.linalg.eigvals(T))))

    model_lifted = model.lifted(n)  # once per plant, not once per candidate
    rho = [rho_T(model_lifted, lu, i) for i in range(len(candidates))]
    nominal_ok = [r <= 1.0 + RHO_TOLERANCE for r in rho]
    edge_rho = np.full(len(candidates), np.nan)
    edge_at = [None] * len(candidates)
    skipped = []
    for j, P in enumerate(plants[1:], start=1):
        M = (Q * (1.0 - L * P)).lifted(n)  # formed once: its radius, then its LU
        rho_m = float(np.max(np.abs(np.linalg.eigvals(M))))
        if not rho_m < 1.0:
            skipped.append((j, rho_m))
            continue
        _, _, res, lu_p = _fixed_points(P, Q, L, deltas, e0_of, n, M=M)
        P_lifted = None
        worst = np.maximum(worst, [np.linalg.norm(errs[-1]) for errs in res])
        for i in range(len(candidates)):
            if not nominal_ok[i] or edge_rho[i] > 1.0 + RHO_TOLERANCE:
                continue  # already out: no need to know by how much more
            if P_lifted is None:
                P_lifted = P.lifted(n)
            r_p = rho_T(P_lifted, lu_p, i)
            if not r_p <= edge_rho[i]:  # also replaces the first NaN
                edge_rho[i], edge_at[i] = r_p, j
    floor = WIRE_RESOLUTION_DEG * np.sqrt(n)
    cands = []
    for i, (kmn, errs, w) in enumerate(zip(candidates, nominal, worst, strict=True)):
        robust = not (edge_rho[i] > 1.0 + RHO_TOLERANCE)
        ok = bool(nominal_ok[i] and robust and np.isfinite(w))
        if not nominal_ok[i]:
            note = f"rho(T) = {rho[i]:.6g} > 1: the updates expand the error"
        elif not robust:
            note = (
                f"not robust: rho(T) = {edge_rho[i]:.6g} > 1 on plant {edge_at[i]} of "
                f"{len(plants) - 1} around the model: there the updates expand the error"
            )
        elif not ok:
            note = "its predicted final error is not finite"
        else:
            note = ""
        cands.append(
            Candidate(
                kmn,
                rho[i],
                float(np.linalg.norm(errs[-1])),
                float(w),
                ok,
                note,
                float(edge_rho[i]),
                bool(robust),
            )
        )
    eligible = [c for c in cands if c.eligible]
    if not eligible:
        raise FilterError(
            "compensator auto: every candidate's update map expands the error (on the model "
            "or on a plant around it)"
        )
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
        plants_from,
        tuple(skipped),
    )
