"""Identification of the nominal model P̂ from flown trials (pure numpy / scipy).

The model is output-error (OE): y(t) = B(z^-1)/A(z^-1) u(t - nk) + v(t), with
A = 1 + a_1 z^-1 + ... + a_na z^-na and B = b_0 + ... + b_{nb-1} z^-(nb-1), so that
``num = [0]*nk + [b_0, ...]`` and ``den = [1, a_1, ...]`` in the mission's powers of z^-1
(the plant of the paper's eq. (20) is na = 2, nb = 1, nk = 1).

Every trial starts from rest (SPEC.md's trial convention): in deviation coordinates
``u - r[0]``, ``y - r[0]`` the response is the zero-state response of P, so each trial is
simulated from zero state and no initial condition is estimated. Missing samples (NaN in y)
simply do not enter the cost.

Estimator: least squares on the equation error (ARX, biased when the output is noisy), refined
by instrumental variables (instruments simulated from the current model: consistent under
white output noise), then the prediction-error minimum of the OE model (Gauss-Newton /
Levenberg-Marquardt on the simulated-output residual, analytic sensitivities). Its covariance
is sigma^2 (J^T J)^-1 from the residuals; the frequency response's uncertainty follows by
linearisation. Orders are chosen on held-out data (the last trial, or the last third of a
single trial): the fewest parameters whose held-out residual is within ``tolerance`` of the
best.

That covariance is only right when the residuals are white and independent of the input. The
fit's residuals are tested for both (Ljung-Box portmanteau; the cross-correlation chi^2 test of
Ljung, *System Identification*, 2nd ed., sec. 16.6). When either test rejects, the covariance is
replaced by the smallest multiple of it that covers the heteroscedasticity-and-autocorrelation
consistent (HAC, Newey-West) sandwich, and :func:`linear_range` finds where the linear model
stops holding: every trial starts from rest, so the zero-state response over a prefix of the
trials is exact for as long as the vehicle behaved linearly; the longest prefix that a linear
model fits with white residuals, and the first sample where that model leaves the data, give
the heading rates and deviations the linear model holds for.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
from scipy import optimize, signal, stats

from gcs_ilc.errors import IdentificationError

__all__ = [
    "TrialData",
    "OeModel",
    "OrderScore",
    "Identification",
    "arx_fit",
    "iv_fit",
    "oe_fit",
    "fit_percent",
    "simulate",
    "identify",
    "candidate_orders",
    "freqresp_band",
    "Bootstrap",
    "Band",
    "bootstrap",
    "bootstrap_band",
    "bootstrap_responses",
    "block_length",
    "data_seed",
    "BOOTSTRAP_REPLICATES",
    "BAND_LEVEL",
    "ResidualTests",
    "residual_tests",
    "LinearRange",
    "linear_range",
    "saturated_masks",
]

# tests reject at this level (a 1 % chance of calling white noise coloured)
TEST_LEVEL = 0.01
PREFIX_MIN_SAMPLES = 24  # the shortest prefix linear_range fits
ROUNDING_RELATIVE = 1e-5  # residual RMS below this times the output's RMS: rounding, not error


@dataclass(frozen=True)
class TrialData:
    """One trial in deviation coordinates: ``u_deg`` = command - r[0], ``y_deg`` = reported
    heading - r[0] (NaN where the vehicle reported nothing). ``mask``: samples whose residual
    counts (None: every finite sample)."""

    u_deg: np.ndarray
    y_deg: np.ndarray
    mask: np.ndarray | None = None

    def __post_init__(self):
        u = np.asarray(self.u_deg, dtype=float)
        y = np.asarray(self.y_deg, dtype=float)
        if u.ndim != 1 or y.shape != u.shape:
            raise IdentificationError(
                f"u and y must be 1-D of the same length, got shapes {u.shape} and {y.shape}"
            )
        if not np.all(np.isfinite(u)):
            raise IdentificationError("the command u must be finite at every sample")
        object.__setattr__(self, "u_deg", u)
        object.__setattr__(self, "y_deg", y)
        if self.mask is not None:
            object.__setattr__(self, "mask", np.asarray(self.mask, dtype=bool))

    @property
    def used(self) -> np.ndarray:
        ok = np.isfinite(self.y_deg)
        return ok if self.mask is None else ok & self.mask


@dataclass(frozen=True)
class OeModel:
    """A fitted model: num/den (den[0] = 1), orders, parameter covariance (order
    a_1..a_na, b_0..b_{nb-1}), residual std, the samples it was fitted on."""

    num: tuple
    den: tuple
    orders: tuple  # (na, nb, nk)
    covariance: np.ndarray = field(repr=False)
    noise_std_deg: float
    n_samples: int
    method: str = "output-error"

    @property
    def theta(self) -> np.ndarray:
        na, nb, nk = self.orders
        return np.concatenate([np.asarray(self.den[1:]), np.asarray(self.num[nk:])])

    @property
    def theta_std(self) -> np.ndarray:
        return np.sqrt(np.clip(np.diag(self.covariance), 0.0, None))

    @property
    def poles(self) -> np.ndarray:
        return np.roots(self.den) if len(self.den) > 1 else np.zeros(0)

    @property
    def pole_radius(self) -> float:
        p = self.poles
        return float(np.max(np.abs(p))) if p.size else 0.0

    @property
    def is_stable(self) -> bool:
        return self.pole_radius < 1.0

    @property
    def dc_gain(self) -> float:
        return float(np.sum(self.num) / np.sum(self.den))

    def freqresp(self, w) -> np.ndarray:
        zinv = np.exp(-1j * np.asarray(w, dtype=float))
        return np.polyval(self.num[::-1], zinv) / np.polyval(self.den[::-1], zinv)


def _split(theta, orders):
    na, nb, nk = orders
    den = np.concatenate([[1.0], theta[:na]])
    num = np.concatenate([np.zeros(nk), theta[na : na + nb]])
    return num, den


def simulate(num, den, u) -> np.ndarray:
    """Zero-state response of num/den (powers of z^-1) to u."""
    return signal.lfilter(np.asarray(num, float), np.asarray(den, float), np.asarray(u, float))


def _shift(x, k):
    """x delayed by k samples, zero before the trial (rest)."""
    if k == 0:
        return x
    out = np.zeros_like(x)
    out[k:] = x[: x.size - k]
    return out


def _regressors(y, u, orders):
    na, nb, nk = orders
    cols = [-_shift(y, i) for i in range(1, na + 1)]
    cols += [_shift(u, nk + i) for i in range(nb)]
    return np.column_stack(cols)


def _lstsq_rows(data, orders, instruments=None):
    """Rows of the equation error where y(t) and every lagged y are known."""
    na = orders[0]
    phis, zs, ys = [], [], []
    for i, d in enumerate(data):
        y0 = np.nan_to_num(d.y_deg, nan=0.0)
        phi = _regressors(y0, d.u_deg, orders)
        known = d.used.copy()
        finite = np.isfinite(d.y_deg)
        for lag in range(1, na + 1):
            known &= np.concatenate([np.ones(lag, bool), finite[:-lag]])
        phis.append(phi[known])
        ys.append(d.y_deg[known])
        if instruments is not None:
            zs.append(instruments[i][known])
    phi = np.vstack(phis)
    y = np.concatenate(ys)
    return phi, y, (np.vstack(zs) if instruments is not None else None)


def _stabilise(den):
    """Reflect poles outside the unit circle inside it (a usable start for OE)."""
    if len(den) < 2:
        return np.asarray(den, float)
    p = np.roots(den)
    big = np.abs(p) >= 1.0
    if not np.any(big):
        return np.asarray(den, float)
    p[big] = 0.99 / np.conj(p[big])
    return np.real(np.poly(p))


def _n_params(orders):
    return orders[0] + orders[1]


def _check_orders(orders):
    na, nb, nk = orders
    for name, v, lo in (("na", na, 0), ("nb", nb, 1), ("nk", nk, 0)):
        if isinstance(v, bool) or int(v) != v or v < lo:
            raise IdentificationError(f"{name} must be an integer >= {lo}, got {v!r}")


def arx_fit(data, orders) -> tuple[np.ndarray, np.ndarray]:
    """Least squares on the equation error A y = B u (biased with output noise)."""
    _check_orders(orders)
    phi, y, _ = _lstsq_rows(data, orders)
    if phi.shape[0] <= phi.shape[1]:
        raise IdentificationError(
            f"orders {tuple(orders)}: {phi.shape[1]} parameters need more than "
            f"{phi.shape[0]} usable samples"
        )
    theta, *_ = np.linalg.lstsq(phi, y, rcond=None)
    return _split(theta, orders)


def iv_fit(data, orders, iterations: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """Instrumental variables: instruments are the regressors built from the output simulated
    by the current estimate (uncorrelated with the output noise), started from ARX."""
    num, den = arx_fit(data, orders)
    for _ in range(iterations):
        den = _stabilise(den)
        inst = [_regressors(simulate(num, den, d.u_deg), d.u_deg, orders) for d in data]
        phi, y, z = _lstsq_rows(data, orders, inst)
        try:
            theta = np.linalg.solve(z.T @ phi, z.T @ y)
        except np.linalg.LinAlgError:
            break
        num, den = _split(theta, orders)
    return num, den


def _oe_residual_and_jac(theta, data, orders):
    na, nb, nk = orders
    num, den = _split(theta, orders)
    res, jac = [], []
    for d in data:
        yhat = simulate(num, den, d.u_deg)
        use = d.used
        sens = [-simulate(np.eye(1, i + 1, i)[0], den, yhat) for i in range(1, na + 1)]
        sens += [simulate(np.eye(1, nk + i + 1, nk + i)[0], den, d.u_deg) for i in range(nb)]
        res.append((d.y_deg - yhat)[use])
        jac.append(-np.column_stack(sens)[use])
    return np.concatenate(res), np.vstack(jac)


def _oe_minimise(data, orders, theta0, tol: float = 1e-12) -> np.ndarray:
    """Levenberg-Marquardt on the simulated-output residual from theta0."""
    last = {}

    def both(th):  # the solver asks for the residual and the Jacobian at the same theta
        key = th.tobytes()
        if key not in last:
            last.clear()
            last[key] = _oe_residual_and_jac(th, data, orders)
        return last[key]

    def fun(th):
        r, _ = both(th)
        return r if np.all(np.isfinite(r)) else np.full(r.shape, 1e150)

    def jac(th):
        _, j = both(th)
        return j if np.all(np.isfinite(j)) else np.zeros(j.shape)

    sol = optimize.least_squares(fun, theta0, jac=jac, method="lm", xtol=tol, ftol=tol)
    return sol.x


def oe_fit(data, orders, start=None) -> OeModel:
    """Prediction-error minimum of the output-error model (the simulated-output residual),
    started from IV; covariance sigma^2 (J^T J)^-1 at the minimum."""
    _check_orders(orders)
    data = list(data)
    na, nb, nk = orders
    n_used = int(sum(int(np.count_nonzero(d.used)) for d in data))
    p = na + nb
    if n_used <= p:
        raise IdentificationError(
            f"orders {tuple(orders)}: {p} parameters need more than {n_used} usable samples"
        )
    if start is None:
        num0, den0 = iv_fit(data, orders)
    else:
        num0, den0 = start
    den0 = _stabilise(den0)
    theta0 = np.concatenate([den0[1:], np.asarray(num0)[nk:]])

    theta = _oe_minimise(data, orders, theta0)
    r, J = _oe_residual_and_jac(theta, data, orders)
    dof = max(n_used - p, 1)
    sigma2 = float(r @ r) / dof
    cov = sigma2 * np.linalg.pinv(J.T @ J)
    num, den = _split(theta, orders)
    return OeModel(
        num=tuple(float(v) for v in num),
        den=tuple(float(v) for v in den),
        orders=tuple(int(v) for v in orders),
        covariance=cov,
        noise_std_deg=float(np.sqrt(sigma2)),
        n_samples=n_used,
    )


def fit_percent(model, data) -> float:
    """NRMSE fit on ``data``: 100 (1 - ||y - ŷ|| / ||y - mean(y)||) over the samples used,
    ŷ simulated from rest (100 % is a perfect fit; it can be negative)."""
    ys, es = [], []
    for d in data:
        use = d.used
        yhat = simulate(model.num, model.den, d.u_deg)
        ys.append(d.y_deg[use])
        es.append((d.y_deg - yhat)[use])
    y, e = np.concatenate(ys), np.concatenate(es)
    if not np.all(np.isfinite(e)):
        return -np.inf
    spread = float(np.linalg.norm(y - y.mean()))
    return 100.0 * (1.0 - float(np.linalg.norm(e)) / spread) if spread > 0 else -np.inf


def freqresp_band(model: OeModel, w) -> tuple[np.ndarray, np.ndarray]:
    """Frequency response G(e^jw) and its standard deviation sqrt(E|ΔG|^2) from the parameter
    covariance, linearised: dG/db_k = e^{-jw(nk+k)}/A, dG/da_i = -G e^{-jwi}/A."""
    na, nb, nk = model.orders
    w = np.asarray(w, dtype=float)
    zinv = np.exp(-1j * w)
    A = np.polyval(np.asarray(model.den)[::-1], zinv)
    G = model.freqresp(w)
    grads = [-G * zinv**i / A for i in range(1, na + 1)]
    grads += [zinv ** (nk + i) / A for i in range(nb)]
    g = np.stack(grads, axis=-1)  # (len(w), p)
    var = np.real(np.einsum("fi,ij,fj->f", g, model.covariance, np.conj(g)))
    return G, np.sqrt(np.clip(var, 0.0, None))


# --- residual bootstrap: the band from refits on resampled residuals ----------------------
BOOTSTRAP_REPLICATES = 200
BAND_LEVEL = 0.90  # two-sided: the 5 % and 95 % quantiles, a 90 % radius


@dataclass(frozen=True)
class Bootstrap:
    """The model structure refitted on ``thetas.shape[0]`` resampled data sets (dependent wild
    bootstrap, see :func:`bootstrap`); ``thetas`` in OeModel.theta's order (a_1.., b_0..);
    ``failed``: replicates whose refit was unstable or did not finish (left out)."""

    orders: tuple
    thetas: np.ndarray = field(repr=False)
    block_samples: int
    seed: int
    replicates: int
    failed: int = 0

    def models(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """(num, den) of every kept replicate."""
        return [_split(th, self.orders) for th in self.thetas]


@dataclass(frozen=True)
class Band:
    """Per frequency: the nominal G, the ``level`` bounds of |G| and of its phase (deg, as
    P̂'s phase plus the quantiles of arg(G_b / P̂)), and the radius: the ``level`` quantile of
    |G_b - P̂| / |P̂| over the bootstrap models (the disk that holds them)."""

    w: np.ndarray
    G: np.ndarray
    mag_lo: np.ndarray
    mag_hi: np.ndarray
    phase_lo_deg: np.ndarray
    phase_hi_deg: np.ndarray
    radius: np.ndarray
    level: float

    def contains(self, H) -> np.ndarray:
        """Per frequency: H inside the magnitude and the phase bounds and inside the radius."""
        H = np.asarray(H)
        mag = (np.abs(H) >= self.mag_lo) & (np.abs(H) <= self.mag_hi)
        ph = np.degrees(np.angle(self.G)) + np.degrees(np.angle(H / self.G))
        phase = (ph >= self.phase_lo_deg) & (ph <= self.phase_hi_deg)
        return mag & phase & self.inside_radius(H)

    def inside_radius(self, H) -> np.ndarray:
        return np.abs(np.asarray(H) - self.G) <= self.radius * np.abs(self.G)


def data_seed(data, orders) -> int:
    """A seed from the data themselves (the same data, the same band): 8 bytes of the SHA-256
    of the orders and every trial's u, y (NaN as written) and mask."""
    import hashlib

    h = hashlib.sha256(repr(tuple(int(v) for v in orders)).encode())
    for d in data:
        h.update(np.ascontiguousarray(d.u_deg, dtype="<f8").tobytes())
        h.update(np.ascontiguousarray(np.nan_to_num(d.y_deg, nan=1e308), dtype="<f8").tobytes())
        h.update(np.ascontiguousarray(d.used, dtype=np.uint8).tobytes())
    return int.from_bytes(h.digest()[:8], "little")


def block_length(model, data) -> int:
    """Blocks of the dependent wild bootstrap: at least N^(1/3) samples (N the longest trial's
    used samples: the usual rate for block resampling) and at least the residual's
    correlation length (the first lag whose pooled autocorrelation is inside the 99 % white
    band 2.58/sqrt(N), as hac_inflation takes it), a quarter of the longest trial at most."""
    r, _ = _oe_residual_and_jac(model.theta, data, model.orders)
    sizes = [int(np.count_nonzero(d.used)) for d in data]
    n, longest = int(sum(sizes)), max(sizes)
    rho = _pooled_autocorrelation(r, sizes, max(1, longest // 4))
    inside = np.nonzero(np.abs(rho) < 2.58 / np.sqrt(n))[0]
    corr = int(inside[0]) + 1 if inside.size else max(1, longest // 4)
    return int(min(max(int(np.ceil(longest ** (1 / 3))), corr), max(1, longest // 4)))


def bootstrap(
    model: OeModel, data, replicates: int = BOOTSTRAP_REPLICATES, block=None, seed=None
) -> Bootstrap:
    """Residual bootstrap of the OE fit: y* = ŷ + η·r, r the fit's residual (scaled by
    sqrt(N / (N - p)) for the degrees of freedom the fit took), η = ±1 with probability 1/2,
    one sign per block of ``block`` consecutive samples of a trial (a dependent wild
    bootstrap, Shao, JASA 2010); the same structure refitted from the fit on each y*.

    Why this resampling: a sign flip keeps each residual at its sample, so what the
    residual does where the command does something (a rate limit's error comes with the
    fast parts of the command) stays there, which resampling blocks to other times would
    lose; one sign per block keeps the residual's autocorrelation up to the block length
    (coloured noise, or a structured model error, moves a fit more than white noise of the
    same size); E*[r*] = 0 whatever r's mean. Deterministic: the seed defaults to
    :func:`data_seed`."""
    data = [d for d in data if np.count_nonzero(d.used)]
    orders = tuple(model.orders)
    seed = data_seed(data, orders) if seed is None else int(seed)
    block = block_length(model, data) if block is None else max(1, int(block))
    theta0 = model.theta
    num, den = _split(theta0, orders)
    p = theta0.size
    n = int(sum(int(np.count_nonzero(d.used)) for d in data))
    scale = np.sqrt(n / max(n - p, 1))
    fitted = []
    for d in data:
        yhat = simulate(num, den, d.u_deg)
        r = np.where(d.used, d.y_deg - yhat, 0.0) * scale
        fitted.append((yhat, np.nan_to_num(r)))
    rng = np.random.default_rng(seed)
    thetas, failed = [], 0
    for _ in range(int(replicates)):
        star = []
        for d, (yhat, r) in zip(data, fitted, strict=True):
            signs = rng.choice((-1.0, 1.0), size=-(-d.u_deg.size // block))
            y = np.where(d.used, yhat + np.repeat(signs, block)[: d.u_deg.size] * r, np.nan)
            star.append(TrialData(d.u_deg, y))
        try:
            th = _oe_minimise(star, orders, theta0, tol=1e-10)
        except (ValueError, np.linalg.LinAlgError):
            failed += 1
            continue
        den_b = np.concatenate([[1.0], th[: orders[0]]])
        if not np.all(np.isfinite(th)) or (
            den_b.size > 1 and np.max(np.abs(np.roots(den_b))) >= 1.0
        ):
            failed += 1
            continue
        thetas.append(th)
    return Bootstrap(
        orders, np.asarray(thetas).reshape(-1, p), int(block), seed, int(replicates), failed
    )


def bootstrap_responses(boot: Bootstrap, w) -> np.ndarray:
    """(replicates, len(w)) frequency responses of the bootstrap models."""
    na, nb, nk = boot.orders
    zinv = np.exp(-1j * np.asarray(w, dtype=float))
    th = boot.thetas
    A = 1.0 + sum(th[:, i - 1, None] * zinv[None, :] ** i for i in range(1, na + 1))
    B = sum(th[:, na + i, None] * zinv[None, :] ** (nk + i) for i in range(nb))
    return B / A


def bootstrap_band(model: OeModel, boot: Bootstrap, w, level: float = BAND_LEVEL) -> Band:
    """Per-frequency bounds from the bootstrap models (see :class:`Band`); the quantiles are
    numpy's default (linear) ones."""
    w = np.asarray(w, dtype=float)
    G = model.freqresp(w)
    Gb = bootstrap_responses(boot, w)
    lo, hi = (1.0 - level) / 2.0, (1.0 + level) / 2.0
    if Gb.shape[0] == 0:
        nan = np.full(w.shape, np.nan)
        return Band(w, G, nan, nan, nan, nan, nan, level)
    mag = np.abs(Gb)
    dphase = np.degrees(np.angle(Gb / G[None, :]))
    base = np.degrees(np.angle(G))
    radius = np.quantile(np.abs(Gb - G[None, :]) / np.abs(G)[None, :], level, axis=0)
    return Band(
        w,
        G,
        np.quantile(mag, lo, axis=0),
        np.quantile(mag, hi, axis=0),
        base + np.quantile(dphase, lo, axis=0),
        base + np.quantile(dphase, hi, axis=0),
        radius,
        level,
    )


# --- residual analysis: is the linear model, and its covariance, to be believed? ----------
def _residuals(model, data):
    """Per trial: (residual, input, used mask), the residual zero where not used."""
    out = []
    for d in data:
        use = d.used
        r = np.where(use, d.y_deg - simulate(model.num, model.den, d.u_deg), 0.0)
        out.append((np.nan_to_num(r), d.u_deg, use))
    return out


def _lags(n_used: int) -> int:
    return int(max(5, min(25, n_used // 10)))


@dataclass(frozen=True)
class ResidualTests:
    """Ljung-Box on the residual's autocorrelation (lags 1..``lags``) and the chi^2 test of its
    cross-correlation with the input (lags 0..``lags``); p-values, each rejecting below
    TEST_LEVEL."""

    lags: int
    white_p: float
    independent_p: float
    max_autocorrelation: float  # the largest |rho(k)|, k >= 1
    rounding: bool = False  # the residual is at the data's rounding: nothing was tested

    @property
    def white(self) -> bool:
        return self.white_p >= TEST_LEVEL

    @property
    def independent(self) -> bool:
        return self.independent_p >= TEST_LEVEL

    @property
    def passed(self) -> bool:
        return self.white and self.independent


def residual_tests(model, data, lags: int | None = None) -> ResidualTests:
    """Whiteness of the output-error residual and its independence of the input (Ljung,
    *System Identification*, 1999, sec. 16.6): the two assumptions behind sigma^2 (J^T J)^-1."""
    trials = _residuals(model, data)
    n = sum(int(np.count_nonzero(use)) for _, _, use in trials)
    lags = _lags(n) if lags is None else int(lags)
    pairs = np.zeros(lags + 1)
    acov = np.zeros(lags + 1)
    ccov = np.zeros(lags + 1)
    ucov = np.zeros(lags + 1)
    for r, u, use in trials:
        m = use.astype(float)
        for k in range(lags + 1):
            a, b = slice(k, None), slice(0, r.size - k)
            pairs[k] += float(m[a] @ m[b])
            acov[k] += float(r[a] @ r[b])
            ccov[k] += float(r[a] @ (u[b] * m[a]))  # r(t) u(t - k)
            ucov[k] += float(u[a] @ u[b])
    y_used = np.concatenate([d.y_deg[d.used] for d in data])
    y_rms = float(np.sqrt(np.mean(y_used**2))) if y_used.size else 0.0
    if n <= lags + 1 or acov[0] <= (ROUNDING_RELATIVE * y_rms) ** 2 * n:
        # nothing to test: the model reproduces the data to their rounding (float32 on the
        # wire is ~1e-7 relative), whose residual is structured but no model error
        return ResidualTests(lags, 1.0, 1.0, 0.0, rounding=True)
    rho = (acov[1:] / np.maximum(pairs[1:], 1)) / (acov[0] / pairs[0])
    q = n * (n + 2) * float(np.sum(rho**2 / np.maximum(n - np.arange(1, lags + 1), 1)))
    white_p = float(stats.chi2.sf(q, lags))
    # cross-correlation: zeta = N r_eu' (R_e(0) R_u)^-1 r_eu ~ chi^2(lags + 1) under H0
    ntot = sum(u.size for _, u, _ in trials)
    r_eu = ccov / n
    ru = ucov / ntot
    Ru = np.array([[ru[abs(i - j)] for j in range(lags + 1)] for i in range(lags + 1)])
    re0 = acov[0] / n
    w, v = np.linalg.eigh(Ru)
    keep = w > 1e-9 * max(float(w.max()), 1e-300)
    proj = v[:, keep].T @ r_eu
    zeta = n * float(np.sum(proj**2 / w[keep])) / re0 if re0 > 0 else 0.0
    independent_p = float(stats.chi2.sf(zeta, int(np.count_nonzero(keep))))
    return ResidualTests(lags, white_p, independent_p, float(np.max(np.abs(rho))))


def hac_inflation(model, data, lags: int | None = None) -> float:
    """The smallest c >= 1 with c sigma^2 (J^T J)^-1 >= the Newey-West sandwich
    (J^T J)^-1 S (J^T J)^-1, S the Bartlett-weighted long-run covariance of the scores
    J_t r_t over ``lags`` lags (default: up to the residual's correlation length, N/4 at
    most). 1 when the residuals are white."""
    theta = model.theta
    r, J = _oe_residual_and_jac(theta, data, model.orders)
    # per trial blocks: trials are independent, so no cross-trial terms
    sizes = [int(np.count_nonzero(d.used)) for d in data]
    n = int(sum(sizes))
    if lags is None:
        rho = _pooled_autocorrelation(r, sizes, max(1, n // 4))
        bound = 2.58 / np.sqrt(n)
        inside = np.nonzero(np.abs(rho) < bound)[0]
        lags = int(inside[0]) + 1 if inside.size else max(1, n // 4)
    H = J.T @ J
    S = np.zeros_like(H)
    start = 0
    for size in sizes:
        g = J[start : start + size] * r[start : start + size, None]
        start += size
        S += g.T @ g
        for k in range(1, min(lags, size - 1) + 1):
            w = 1.0 - k / (lags + 1.0)
            c = g[k:].T @ g[:-k]
            S += w * (c + c.T)
    Hi = np.linalg.pinv(H)
    sandwich = Hi @ S @ Hi
    classic = (float(r @ r) / max(n - theta.size, 1)) * Hi
    # largest generalised eigenvalue of (sandwich, classic)
    try:
        Li = np.linalg.inv(np.linalg.cholesky(classic))
        c = float(np.max(np.linalg.eigvalsh(Li @ sandwich @ Li.T)))
    except np.linalg.LinAlgError:  # a singular covariance: compare the diagonals instead
        d = np.diag(classic)
        c = float(np.max(np.diag(sandwich)[d > 0] / d[d > 0])) if np.any(d > 0) else 1.0
    return max(1.0, c) if np.isfinite(c) else 1.0


def _pooled_autocorrelation(r, sizes, lags):
    num = np.zeros(lags + 1)
    start = 0
    for size in sizes:
        x = r[start : start + size]
        start += size
        for k in range(min(lags, size - 1) + 1):
            num[k] += float(x[k:] @ x[: size - k])
    return num[1:] / num[0] if num[0] > 0 else np.zeros(lags)


@dataclass(frozen=True)
class LinearRange:
    """Where the linear model holds. ``prefix_samples``: the longest prefix (the same number
    of samples from rest in every trial) that a linear model fits with white residuals
    independent of the input (None: no prefix does); ``model``: that fit; ``departure``:
    (trial index, sample) where that model first leaves the data by more than 4 residual
    std, None when it never does. Rates are deg per sample (of the model's response up to
    the departure: ``rate_ok``; at the departure, asked by the model and done by the
    vehicle); deviations in deg from r[0]."""

    holds_everywhere: bool
    prefix_samples: int | None
    model: OeModel | None
    departure: tuple | None
    rate_ok_deg_per_sample: float
    deviation_ok_deg: float
    model_rate_at_departure_deg_per_sample: float | None = None
    vehicle_rate_at_departure_deg_per_sample: float | None = None
    deviation_at_departure_deg: float | None = None


def _prefix(data, n):
    return [TrialData(d.u_deg, d.y_deg, d.used & (np.arange(d.u_deg.size) < n)) for d in data]


def _white_fit(data, candidates):
    """The fewest-parameter stable candidate whose residuals pass both tests, or None."""
    n_used = sum(int(np.count_nonzero(d.used)) for d in data)
    for o in sorted(candidates, key=_n_params):
        if 8 * _n_params(o) > n_used:
            continue
        try:
            m = oe_fit(data, o)
        except (IdentificationError, np.linalg.LinAlgError, ValueError):
            continue
        if m.is_stable and residual_tests(m, data).passed:
            return m
    return None


def _vehicle_rate(y, t):
    """|dy| per sample at t from the reported heading: central difference over +-2 samples
    (less noisy than one step), one-sided at the ends."""
    lo, hi = max(0, t - 2), min(y.size - 1, t + 2)
    seg = y[lo : hi + 1]
    ok = np.isfinite(seg)
    if np.count_nonzero(ok) < 2:
        return float("nan")
    idx = np.arange(lo, hi + 1)[ok]
    return float(abs(seg[ok][-1] - seg[ok][0]) / (idx[-1] - idx[0]))


def linear_range(model, data, candidates=None, tests: ResidualTests | None = None) -> LinearRange:
    """Where a linear model holds for these trials (see the module docstring). When the fit's
    residuals pass both tests, everywhere the data went; otherwise the longest prefix whose own
    fit does (bisection over prefix lengths from PREFIX_MIN_SAMPLES), and where that fit departs."""
    data = [d for d in data if np.count_nonzero(d.used)]
    tests = tests or residual_tests(model, data)

    def ranges(m, upto):
        """The model's largest rate and deviation over the first ``upto`` samples of every
        trial (None: all): the departure is the earliest over the trials, so the model holds
        before it in each."""
        rate = dev = 0.0
        for d in data:
            yhat = simulate(m.num, m.den, d.u_deg)[: d.u_deg.size if upto is None else upto]
            if yhat.size > 1:
                rate = max(rate, float(np.max(np.abs(np.diff(yhat)))))
            if yhat.size:
                dev = max(dev, float(np.max(np.abs(yhat))))
        return rate, dev

    if tests.passed:
        rate, dev = ranges(model, None)
        return LinearRange(True, None, model, None, rate, dev)
    # small models only: a prefix is short, and a large model fits anything short
    candidates = [o for o in (candidates or candidate_orders()) if _n_params(o) <= 3]
    candidates = candidates or [tuple(model.orders)]
    longest = max(d.u_deg.size for d in data)
    lo, hi, best = PREFIX_MIN_SAMPLES, longest, None
    if lo >= hi:
        return LinearRange(False, None, None, None, 0.0, 0.0)
    # bisection: the prefix fits while lo is white, fails at hi (the whole data failed)
    m = _white_fit(_prefix(data, lo), candidates)
    if m is None:
        return LinearRange(False, None, None, None, 0.0, 0.0)
    best = m
    while hi - lo > max(2, longest // 50):
        mid = (lo + hi) // 2
        m = _white_fit(_prefix(data, mid), candidates)
        if m is None:
            hi = mid
        else:
            lo, best = mid, m
    sigma = best.noise_std_deg
    departure = None
    for i, d in enumerate(data):
        yhat = simulate(best.num, best.den, d.u_deg)
        miss = d.used & (np.abs(d.y_deg - yhat) > 4.0 * sigma)
        miss[:lo] = False
        if np.any(miss):
            t = int(np.argmax(miss))
            if departure is None or t < departure[1]:
                departure = (i, t)
    if departure is None:
        rate, dev = ranges(best, None)
        return LinearRange(False, lo, best, None, rate, dev)
    i, t = departure
    rate, dev = ranges(best, t)
    yhat = simulate(best.num, best.den, data[i].u_deg)
    asked = float(abs(yhat[t] - yhat[t - 1])) if t > 0 else 0.0
    return LinearRange(
        False,
        lo,
        best,
        departure,
        rate,
        dev,
        model_rate_at_departure_deg_per_sample=asked,
        vehicle_rate_at_departure_deg_per_sample=_vehicle_rate(data[i].y_deg, t),
        deviation_at_departure_deg=float(abs(data[i].y_deg[t])),
    )


@dataclass(frozen=True)
class OrderScore:
    orders: tuple
    held_out_fit_percent: float
    held_out_rms_deg: float
    stable: bool


@dataclass(frozen=True)
class Identification:
    """The chosen model (refitted on all the data), how its order was chosen, and its fit on
    the held-out data by the model fitted without them."""

    model: OeModel
    scores: tuple  # OrderScore per candidate, in the order tried
    held_out: str  # what was held out, in words
    held_out_fit_percent: float
    fit_percent_all: float  # the final model on every sample used
    chosen_by: str  # "held-out fit" or "given"
    tolerance: float = 0.0  # relative held-out RMS within which the smaller model wins
    tests: ResidualTests | None = None  # of the final model's residuals
    band_inflation: float = 1.0  # the covariance is the white-noise one times this
    linear: LinearRange | None = None
    excluded_samples: int = 0  # reported samples left out: in or after rate saturation
    saturation_rate_deg_per_sample: float | None = None  # the rate above which they were
    bootstrap: Bootstrap | None = None  # the residual bootstrap of the final fit (its band)


def candidate_orders(max_na: int = 3, max_nb: int = 2, max_nk: int = 2) -> list[tuple]:
    """(na, nb, nk) with 1 <= na <= max_na, 1 <= nb <= max_nb, 0 <= nk <= max_nk."""
    return [
        (na, nb, nk)
        for na in range(1, max_na + 1)
        for nb in range(1, max_nb + 1)
        for nk in range(0, max_nk + 1)
    ]


def _holdout(data):
    """(estimation, validation, description): the last trial held out when there are two or
    more, else the last third of the only trial (simulated from rest over the whole trial,
    scored only there)."""
    if len(data) >= 2:
        return data[:-1], data[-1:], f"the last of {len(data)} trials"
    (d,) = data
    idx = np.flatnonzero(d.used)  # the last third of the samples used (all, unless masked)
    split = int(idx[(2 * idx.size) // 3]) if idx.size else (2 * d.u_deg.size) // 3
    if idx.size == d.u_deg.size:
        split = (2 * d.u_deg.size) // 3
    early = np.arange(d.u_deg.size) < split
    base = d.used
    return (
        [TrialData(d.u_deg, d.y_deg, base & early)],
        [TrialData(d.u_deg, d.y_deg, base & ~early)],
        f"samples {split}-{int(idx[-1]) if idx.size else d.u_deg.size - 1} of the only trial",
    )


def _rms(model, data) -> float:
    es = []
    for d in data:
        yhat = simulate(model.num, model.den, d.u_deg)
        es.append((d.y_deg - yhat)[d.used])
    e = np.concatenate(es)
    return float(np.sqrt(np.mean(e**2))) if np.all(np.isfinite(e)) else np.inf


def saturated_masks(data, linear: LinearRange) -> tuple[list, float] | None:
    """Where the linear range ends in rate saturation: each trial's data with every sample
    from the first one whose linear response (the linear stretch's model, simulated from
    rest) is faster than the rate the model was seen to hold at, to the trial's end, left
    out (after it the zero-state response is no longer the vehicle's). The rate is the smaller
    of :class:`LinearRange`'s verified model rate and the vehicle's rate at the departure.
    The search starts after the verified prefix (``prefix_samples``, where the linear model
    fits with white residuals), and in the trial where the model departs from the data the
    cut is at that departure at the latest: a limit the vehicle only just reaches (the
    reference's 0.6 deg/sample ramp against a 0.6 deg/sample limit) would otherwise put the
    cut where the model's rate first grazes the noisy vehicle rate, inside the verified
    prefix (37-40 of its 55 samples), and leave too few samples to refit.
    None when the linear model holds everywhere or no stretch of it was found."""
    if linear is None or linear.holds_everywhere or linear.model is None:
        return None
    if linear.departure is None:
        return None
    limit = linear.rate_ok_deg_per_sample
    v = linear.vehicle_rate_at_departure_deg_per_sample
    if v is not None and np.isfinite(v):
        limit = min(limit, v)
    start = int(linear.prefix_samples or 0)
    out = []
    for i, d in enumerate(data):
        yhat = simulate(linear.model.num, linear.model.den, d.u_deg)
        fast = np.abs(np.diff(yhat, prepend=0.0)) > limit
        fast[:start] = False
        if i == linear.departure[0]:
            fast[linear.departure[1] :] = True
        keep = np.ones(d.u_deg.size, dtype=bool)
        if fast.any():
            keep[int(np.argmax(fast)) :] = False
        out.append(TrialData(d.u_deg, d.y_deg, d.used & keep))
    return out, float(limit)


def identify(
    data,
    orders=None,
    candidates=None,
    tolerance: float | None = None,
    exclude_saturated: bool = True,
    replicates: int = 0,
) -> Identification:
    """Fit an OE model to ``data`` (TrialData list). With ``orders`` given, that order;
    otherwise every candidate (default :func:`candidate_orders`) is fitted on the estimation
    part and scored on the held-out part, and the fewest parameters (then the best score)
    whose held-out RMS is within ``(1 + tolerance)`` of the best stable candidate's wins.
    The default tolerance, sqrt(2 / N_held_out), is two standard errors of an RMS estimated
    from N_held_out samples: a smaller gain of a larger model is what noise alone gives it.
    (Plus 1e-6 of the held-out output's RMS, for noise-free data.) The chosen order is then
    refitted on all the data.

    ``exclude_saturated``: where the linear range ends in rate saturation
    (:func:`saturated_masks`), the fit is made again without the saturated samples (and those
    after them in each trial); ``excluded_samples`` says how many were left out, and
    ``linear`` stays the first fit's finding of where the model stops.

    ``replicates``: the residual bootstrap of the final fit (:func:`bootstrap`, on the data
    it was fitted to; 0, the default here: none; ``gcs-ilc identify`` and ``model: identify``
    ask for BOOTSTRAP_REPLICATES)."""
    data = [d for d in data if np.count_nonzero(d.used)]
    if not data:
        raise IdentificationError("no reported samples to identify from")
    est, val, held_out = _holdout(data)
    tried = [tuple(orders)] if orders is not None else list(candidates or candidate_orders())
    scores, models = [], {}
    for o in tried:
        try:
            m = oe_fit(est, o)
        except IdentificationError:
            if orders is not None:
                raise
            continue
        models[o] = m
        stable = m.is_stable
        scores.append(OrderScore(o, fit_percent(m, val), _rms(m, val), stable))
    ok = [s for s in scores if s.stable and np.isfinite(s.held_out_rms_deg)]
    if not ok:
        raise IdentificationError(
            "no stable model fits the data (orders tried: "
            + ", ".join(",".join(map(str, o)) for o in tried)
            + ")"
        )
    best = min(s.held_out_rms_deg for s in ok)
    if tolerance is None:
        n_val = sum(int(np.count_nonzero(d.used)) for d in val)
        tolerance = float(np.sqrt(2.0 / max(n_val, 1)))
    # a floor for noise-free data, where every adequate order fits to rounding error
    y_val = np.concatenate([d.y_deg[d.used] for d in val])
    floor = 1e-6 * float(np.sqrt(np.mean(y_val**2))) if y_val.size else 0.0
    near = [s for s in ok if s.held_out_rms_deg <= (1.0 + tolerance) * best + floor]
    chosen = min(near, key=lambda s: (_n_params(s.orders), s.held_out_rms_deg))
    final = oe_fit(
        data, chosen.orders, start=(models[chosen.orders].num, models[chosen.orders].den)
    )
    if not final.is_stable:
        raise IdentificationError(
            f"the model of orders {chosen.orders} fitted on all the data is unstable "
            f"(pole radius {final.pole_radius:.4g})"
        )
    tests = residual_tests(final, data)
    inflation = 1.0
    if not tests.passed:
        inflation = hac_inflation(final, data)
        final = replace(final, covariance=inflation * final.covariance)
    linear = linear_range(final, data, candidates=tried if orders is None else None, tests=tests)
    masked = saturated_masks(data, linear) if exclude_saturated else None
    if masked is not None:
        kept, limit = masked
        n_all = sum(int(np.count_nonzero(d.used)) for d in data)
        n_kept = sum(int(np.count_nonzero(d.used)) for d in kept)
        if n_kept >= 2 * PREFIX_MIN_SAMPLES and n_kept < n_all:
            try:
                sub = identify(
                    kept,
                    orders,
                    candidates,
                    tolerance,
                    exclude_saturated=False,
                    replicates=replicates,
                )
            except IdentificationError:
                sub = None
            if sub is not None:
                return replace(
                    sub,
                    linear=linear,
                    excluded_samples=n_all - n_kept,
                    saturation_rate_deg_per_sample=limit,
                )
    return Identification(
        model=final,
        scores=tuple(scores),
        held_out=held_out,
        held_out_fit_percent=chosen.held_out_fit_percent,
        fit_percent_all=fit_percent(final, data),
        chosen_by="given" if orders is not None else "held-out fit",
        tolerance=float(tolerance),
        tests=tests,
        band_inflation=float(inflation),
        linear=linear,
        bootstrap=bootstrap(final, data, replicates) if replicates > 0 else None,
    )
