"""The few ``scipy.signal`` functions gcs-ilc calls, with scipy's exact arithmetic, for small
inputs, without importing ``scipy.signal``.

``import scipy.signal`` costs 1-2 s of CPU (scipy 1.17 imports scipy.stats, optimize,
interpolate and spatial with it): most of the time from ``gcs-ilc fly`` to its first trial,
where the design needs one Butterworth section and its steady state, and a trial of a few
hundred samples a few recursions. Here those run as the same floating-point operations, in the
same order, as scipy's own loops (``sosfilt``'s Cython loop, ``lfilter``'s C loop, and
``butter`` / ``sosfilt_zi``'s Python code, followed line by line), so on x86-64 the results
are the same bits (tests/core/test_small_signal.py compares them over generated inputs).
Anything else (a large input, an empty one, another dtype or axis, a case only scipy's checks
handle, an error, another platform: :data:`EXACT_PLATFORM`) goes to ``scipy.signal`` itself,
imported on first use, as does every call once something else has imported it.
"""

from __future__ import annotations

import platform
import sys

import numpy as np

# A pure-Python recursion step (a sample of a section of a column) is 0.5-0.9 us here, scipy's
# C loop 0.02 us, scipy.signal's import 1-2 s. A call of more steps than SMALL_STEPS (10-20 ms)
# imports scipy.signal, and so does every call once this process has run BUDGET_STEPS here
# (0.5-0.9 s): a long computation pays the import once and then runs at C speed.
SMALL_STEPS = 20_000
BUDGET_STEPS = 1_000_000
_steps_done = 0

__all__ = ["butter", "lfilter", "sosfilt", "sosfilt_zi", "sosfiltfilt", "tf2sos"]


def _scipy():
    from scipy import signal

    return signal


#: scipy's compiled loops in x86-64 wheels do no fused multiply-add, so the loops here give
#: their bits; elsewhere (aarch64 has FMA in its base set) the last bit may differ, and which
#: path ran would depend on the process's history (its budget, what imported scipy.signal):
#: there every call is scipy's
EXACT_PLATFORM = platform.machine() in ("x86_64", "AMD64")


def _loaded() -> bool:
    """Whether scipy's loop is the one to run: not an exact platform, scipy.signal imported
    (by anything), or this module's budget used up."""
    return not EXACT_PLATFORM or "scipy.signal" in sys.modules or _steps_done > BUDGET_STEPS


def _spend(steps: int) -> None:
    global _steps_done
    _steps_done += steps


def _float_trial(x):
    """x as a float64 array of 1 or 2 dimensions, or None (scipy's path then)."""
    if not isinstance(x, np.ndarray) or x.dtype != np.float64 or x.ndim not in (1, 2):
        return None
    return x


def _columns(x: np.ndarray) -> list[list[float]]:
    return [x.tolist()] if x.ndim == 1 else x.T.tolist()


def _from_columns(cols: list[list[float]], ndim: int) -> np.ndarray:
    if ndim == 1:
        return np.array(cols[0], dtype=np.float64)
    return np.array(cols, dtype=np.float64).T.copy()


# --- sosfilt -----------------------------------------------------------------------------
def sosfilt(sos, x, axis=-1, zi=None):
    """``scipy.signal.sosfilt``; computed here for float64 sections and trials (1 or 2
    dimensions, filtered along the first) of up to :data:`SMALL_STEPS` steps."""
    xs = _float_trial(x)
    ok = (
        not _loaded()
        and xs is not None
        and isinstance(sos, np.ndarray)
        and sos.dtype == np.float64
        and sos.ndim == 2
        and sos.shape[1] == 6
        and sos.shape[0] > 0
        and (axis == 0 or (axis == -1 and xs.ndim == 1))
        and xs.size > 0
        and xs.size * sos.shape[0] <= SMALL_STEPS
        and bool(np.all(sos[:, 3] == 1.0))
    )
    n_sections = sos.shape[0] if ok else 0
    if ok and zi is not None:
        ok = (
            isinstance(zi, np.ndarray)
            and zi.dtype == np.float64
            and zi.shape == (n_sections, 2) + xs.shape[1:]
        )
    if not ok:
        return _scipy().sosfilt(sos, x, axis=axis, zi=zi)
    _spend(xs.size * n_sections)
    cols = _columns(xs)
    k = len(cols)
    if zi is None:
        states = [[[0.0, 0.0] for _ in range(n_sections)] for _ in range(k)]
    else:
        states = zi.reshape(n_sections, 2, k).transpose(2, 0, 1).tolist()  # [column][section]
    rows = sos.tolist()
    out = []
    for col, state in zip(cols, states, strict=True):
        # scipy runs the sections inside the loop over samples; each section's recursion sees
        # only its own input sequence, so section after section is the same arithmetic
        for s, (b0, b1, b2, _, a1, a2) in enumerate(rows):
            z0, z1 = state[s]
            y = [0.0] * len(col)
            for n, xn in enumerate(col):
                yn = b0 * xn + z0
                z0 = b1 * xn - a1 * yn + z1
                z1 = b2 * xn - a2 * yn
                y[n] = yn
            state[s] = [z0, z1]
            col = y
        out.append(col)
    y = _from_columns(out, xs.ndim)
    if zi is None:
        return y
    zf = np.array(states, dtype=np.float64).transpose(1, 2, 0)  # (section, state, column)
    return y, zf.reshape((n_sections, 2) + xs.shape[1:]).copy()


# --- lfilter -----------------------------------------------------------------------------
def lfilter(b, a, x, axis=-1, zi=None):
    """``scipy.signal.lfilter``; computed here for a recursion (len(a) > 1) with float64 (or
    float) coefficients on a float64 trial (1 or 2 dimensions, along the first), no initial
    state, of up to :data:`SMALL_STEPS` steps."""
    xs = _float_trial(x)
    bb = np.atleast_1d(np.asarray(b))
    aa = np.atleast_1d(np.asarray(a))
    ok = (
        not _loaded()
        and zi is None
        and xs is not None
        and (axis == 0 or (axis == -1 and xs.ndim == 1))
        and xs.size > 0
        and bb.ndim == 1
        and aa.ndim == 1
        and bb.size > 0
        and aa.size > 1
        and bb.dtype == np.float64
        and aa.dtype == np.float64
        and aa[0] != 0.0
        and bool(np.all(np.isfinite(aa)))
        and bool(np.all(np.isfinite(bb)))
        and xs.size * max(aa.size, bb.size) <= SMALL_STEPS
    )
    if not ok:
        return _scipy().lfilter(b, a, x, axis=axis, zi=zi)
    n = max(aa.size, bb.size)  # both padded with zeros to one length, then divided by a[0]
    _spend(xs.size * n)
    a0 = float(aa[0])
    bn = [v / a0 for v in bb.tolist()] + [0.0] * (n - bb.size)
    an = [v / a0 for v in aa.tolist()] + [0.0] * (n - aa.size)
    out = []
    for col in _columns(xs):
        z = [0.0] * (n - 1)
        y = [0.0] * len(col)
        for k, xn in enumerate(col):
            yn = z[0] + bn[0] * xn
            for i in range(n - 2):
                z[i] = z[i + 1] + xn * bn[i + 1] - yn * an[i + 1]
            z[n - 2] = xn * bn[n - 1] - yn * an[n - 1]
            y[k] = yn
        out.append(y)
    return _from_columns(out, xs.ndim)


# --- sosfilt_zi --------------------------------------------------------------------------
def _lfilter_zi(b: np.ndarray, a: np.ndarray) -> np.ndarray:
    """scipy's ``lfilter_zi`` for a float64 section (a[0] != 0, same lengths)."""
    if a[0] != 1.0:
        b = b / a[0]
        a = a / a[0]
    n = a.shape[0]
    companion = np.zeros((n - 1, n - 1), dtype=a.dtype)  # scipy.linalg.companion(a)
    companion[0] = -a[1:] / (1.0 * a[0])
    companion[list(range(1, n - 1)), list(range(0, n - 2))] = 1
    i_minus_a = np.eye(n - 1) - companion.T
    return np.linalg.solve(i_minus_a, b[1:] - a[1:] * b[0])


def sosfilt_zi(sos):
    """``scipy.signal.sosfilt_zi``; computed here for float64 sections with a[0] != 0."""
    ok = (
        not _loaded()
        and isinstance(sos, np.ndarray)
        and sos.dtype == np.float64
        and sos.ndim == 2
        and sos.shape[1] == 6
        and bool(np.all(sos[:, 3] != 0.0))
        and bool(np.all(np.isfinite(sos)))
    )
    if not ok:
        return _scipy().sosfilt_zi(sos)
    n_sections = sos.shape[0]
    zi = np.empty((n_sections, 2), dtype=sos.dtype)
    scale = 1.0
    for section in range(n_sections):
        b = sos[section, :3]
        a = sos[section, 3:]
        zi[section, ...] = scale * _lfilter_zi(b, a)
        scale *= np.sum(b) / np.sum(a)
    return zi


# --- butter ------------------------------------------------------------------------------
def butter(N, Wn, btype="low", analog=False, output="ba", fs=None):
    """``scipy.signal.butter``; computed here for a digital low-pass with ``fs`` given, as
    second-order sections (what the design asks for)."""
    try:
        order = int(N)
        wn = float(Wn) / (float(fs) / 2) if fs is not None else None
    except (TypeError, ValueError):
        order, wn = -1, None
    if (
        _loaded()
        or btype not in ("low", "lowpass")
        or analog
        or output != "sos"
        or isinstance(fs, bool)
        or not isinstance(fs, int | float)
        or not isinstance(Wn, int | float)
        or isinstance(Wn, bool)
        or order != N
        or order < 1
        or wn is None
        or not 0.0 < wn < 1.0
    ):
        return _scipy().butter(N, Wn, btype=btype, analog=analog, output=output, fs=fs)
    # iirfilter(N, Wn, btype="lowpass", ftype="butter", output="sos", fs=fs), line by line
    Wn = np.asarray(Wn, dtype=np.float64)
    fs = float(fs)
    Wn = Wn / (fs / 2)
    z = np.asarray([], dtype=np.float64)  # buttap(N)
    m = np.arange(-order + 1, order, 2, dtype=np.float64)
    p = -np.exp(1j * np.pi * m / (2 * order))
    k = 1.0
    fs = 2.0
    warped = 2 * fs * np.tan(np.pi * Wn / fs)
    wo = float(warped)  # lp2lp_zpk
    degree = p.shape[0] - z.shape[0]
    z, p, k = wo * z, wo * p, k * wo**degree
    fs2 = 2.0 * fs  # bilinear_zpk(z, p, k, fs=2)
    degree = p.shape[0] - z.shape[0]
    z_z = (fs2 + z) / (fs2 - z)
    p_z = (fs2 + p) / (fs2 - p)
    z_z = np.concatenate((z_z, -np.ones(degree)))
    k_z = k * np.real(np.prod(fs2 - z) / np.prod(fs2 - p))
    return _zpk2sos(z_z, p_z, k_z)


def _poly(zeros) -> np.ndarray:
    """scipy.signal._polyutils.poly."""
    zeros = np.atleast_1d(np.asarray(zeros))
    if zeros.shape[0] == 0:
        return np.asarray(1.0, dtype=np.real(zeros).dtype)
    a = np.ones((1,), dtype=zeros.dtype)
    one = np.ones_like(zeros[0])
    for zero in zeros:
        a = np.convolve(a, np.stack((one, -zero)), mode="full")
    if np.iscomplexobj(a):
        roots = np.asarray(zeros, dtype=np.complex128)
        if np.all(np.sort(np.imag(roots)) == np.sort(np.imag(np.conj(roots)))):
            a = np.asarray(np.real(a)).copy()
    return a


def _zpk2tf(z, p, k):
    z, p = np.asarray(z), np.asarray(p)
    k = np.asarray(k, dtype=np.result_type(np.real(z), np.real(p), k))
    z = np.atleast_1d(z)
    k = np.atleast_1d(k)
    b = np.multiply(k, _poly(z))
    a = np.atleast_1d(np.asarray(_poly(p)))
    return b, a


def _single_zpksos(z, p, k) -> np.ndarray:
    sos = np.zeros(6)
    b, a = _zpk2tf(z, p, k)
    sos[3 - len(b) : 3] = b
    sos[6 - len(a) : 6] = a
    return sos


def _cplxreal(z):
    z = np.atleast_1d(z)
    if z.size == 0:
        return z, z
    tol = 100 * np.finfo((1.0 * z).dtype).eps
    z = z[np.lexsort((abs(z.imag), z.real))]
    real_indices = abs(z.imag) <= tol * abs(z)
    zr = z[real_indices].real
    if len(zr) == len(z):
        return np.array([]), zr
    z = z[~real_indices]
    zp = z[z.imag > 0]
    zn = z[z.imag < 0]
    if len(zp) != len(zn):
        raise ValueError("Array contains complex value with no matching conjugate.")
    same_real = np.diff(zp.real) <= tol * abs(zp[:-1])
    diffs = np.diff(np.concatenate(([0], same_real, [0])))
    run_starts = np.nonzero(diffs > 0)[0]
    run_stops = np.nonzero(diffs < 0)[0]
    for i in range(len(run_starts)):
        start = run_starts[i]
        stop = run_stops[i] + 1
        for chunk in (zp[start:stop], zn[start:stop]):
            chunk[...] = chunk[np.lexsort([abs(chunk.imag)])]
    if any(abs(zp - zn.conj()) > tol * abs(zn)):
        raise ValueError("Array contains complex value with no matching conjugate.")
    zc = (zp + zn.conj()) / 2
    return zc, zr


def _nearest_real_complex_idx(fro, to, which):
    order = np.argsort(np.abs(fro - to))
    if which == "any":
        return order[0]
    mask = np.isreal(fro[order])
    if which == "complex":
        mask = ~mask
    return order[np.nonzero(mask)[0][0]]


def _zpk2sos(z, p, k) -> np.ndarray:
    """scipy's ``zpk2sos(z, p, k)`` for a digital filter (pairing "nearest")."""
    z, p = map(np.asarray, (z, p))
    k = np.asarray(k)
    p = np.concatenate((p, np.zeros(max(len(z) - len(p), 0))))
    z = np.concatenate((z, np.zeros(max(len(p) - len(z), 0))))
    n_sections = (max(len(p), len(z)) + 1) // 2
    if len(p) % 2 == 1:
        p = np.concatenate((p, [0.0]))
        z = np.concatenate((z, [0.0]))
    z = np.concatenate(_cplxreal(z))
    p = np.concatenate(_cplxreal(p))
    if not np.isreal(k):
        raise ValueError("k must be real")
    k = k.real

    def idx_worst(p):  # digital: the closest to the unit circle
        return np.argmin(np.abs(1 - np.abs(p)))

    sos = np.zeros((n_sections, 6))
    for si in range(n_sections - 1, -1, -1):
        p1_idx = idx_worst(p)
        p1 = p[p1_idx]
        p = np.delete(p, p1_idx)
        if np.isreal(p1) and np.isreal(p).sum() == 0:
            z1_idx = _nearest_real_complex_idx(z, p1, "real")
            z1 = z[z1_idx]
            z = np.delete(z, z1_idx)
            sos[si] = _single_zpksos([z1, 0], [p1, 0], 1)
        elif (
            len(p) + 1 == len(z)
            and not np.isreal(p1)
            and np.isreal(p).sum() == 1
            and np.isreal(z).sum() == 1
        ):
            z1_idx = _nearest_real_complex_idx(z, p1, "complex")
            z1 = z[z1_idx]
            z = np.delete(z, z1_idx)
            sos[si] = _single_zpksos([z1, z1.conj()], [p1, p1.conj()], 1)
        else:
            if np.isreal(p1):
                prealidx = np.flatnonzero(np.isreal(p))
                p2_idx = prealidx[idx_worst(p[prealidx])]
                p2 = p[p2_idx]
                p = np.delete(p, p2_idx)
            else:
                p2 = p1.conj()
            if len(z) > 0:
                z1_idx = _nearest_real_complex_idx(z, p1, "any")
                z1 = z[z1_idx]
                z = np.delete(z, z1_idx)
                if not np.isreal(z1):
                    sos[si] = _single_zpksos([z1, z1.conj()], [p1, p2], 1)
                elif len(z) > 0:
                    z2_idx = _nearest_real_complex_idx(z, p1, "real")
                    z2 = z[z2_idx]
                    z = np.delete(z, z2_idx)
                    sos[si] = _single_zpksos([z1, z2], [p1, p2], 1)
                else:
                    sos[si] = _single_zpksos([z1], [p1, p2], 1)
            else:
                sos[si] = _single_zpksos([], [p1, p2], 1)
    sos[0][:3] *= k
    return sos


# --- always scipy's ----------------------------------------------------------------------
def sosfiltfilt(*args, **kwargs):
    """``scipy.signal.sosfiltfilt`` (the ``odd`` / ``even`` edge rules only)."""
    return _scipy().sosfiltfilt(*args, **kwargs)


def tf2sos(*args, **kwargs):
    """``scipy.signal.tf2sos`` (recursions above order 2 only)."""
    return _scipy().tf2sos(*args, **kwargs)
