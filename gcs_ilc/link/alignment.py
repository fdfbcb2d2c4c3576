"""The response of a trial on its own sample grid, from telemetry stamped by the vehicle's clock.

A real autopilot stamps ATTITUDE with its estimator's sample time (PX4) or its send time
(ArduPilot), at a rate of its own, never on the trial's grid. Sample k of a trial is the heading
at vehicle time ``t0 + k * Ts`` (``t0``: when setpoint 0 took effect on the vehicle). It is
found by linear interpolation between the two reports that bracket it, in unwrapped degrees;
where those two are further apart than ``max_gap_ms`` (reports lost, or sent too rarely), or
the grid time lies outside the reports, the sample is NaN: never invented, never extrapolated.

The alignment error of a sample is bounded by two terms, both measured from the reports:

* interpolation: a smooth curve differs from its chord over an interval of length ``h`` by at
  most ``h^2 / 8 * |y''|``; a heading with a kink inside the interval (a slope change ``ds``,
  e.g. a vehicle whose target changes at one instant) by up to ``h * ds / 4``. Both are covered
  by ``h^2 * D``, ``D`` the largest second divided difference of the reports within two
  intervals of it (at least ``ds / (2 h)`` across a kink, also when a lost report made ``h``
  longer than its neighbours; at least ``|y''|`` near a smooth curve);
* timing: an uncertainty ``dt`` of ``t0`` (clock offset, stamp resolution) moves the sample by
  at most ``dt * |y'|``, ``|y'|`` the slope of the bracketing interval.

Pure: numpy only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def _wrap(deg):
    w = np.fmod(np.asarray(deg, dtype=float) + 180.0, 360.0)
    w = np.where(w <= 0.0, w + 360.0, w)
    return w - 180.0


def unwrap_sequence_deg(heading_deg) -> np.ndarray:
    """Wrapped headings in report order made continuous (each step taken as the short way
    round, so reports must come faster than half a turn apart)."""
    h = np.asarray(heading_deg, dtype=float)
    if h.size == 0:
        return h.copy()
    steps = _wrap(np.diff(h))
    return np.concatenate([[h[0]], h[0] + np.cumsum(steps)])


@dataclass(frozen=True)
class Aligned:
    """A trial's response on its grid: ``heading_deg`` wrapped (NaN where missing),
    ``error_deg`` the bound on each sample's alignment error (NaN where missing),
    ``grid_ms`` the vehicle time of each sample."""

    heading_deg: np.ndarray
    error_deg: np.ndarray
    grid_ms: np.ndarray
    report_interval_ms: float  # median spacing of the reports used
    interpolated: bool = True  # False: only reports at the grid times were taken

    @property
    def missing(self) -> int:
        return int(np.count_nonzero(np.isnan(self.heading_deg)))

    @property
    def max_error_deg(self) -> float:
        e = self.error_deg[np.isfinite(self.error_deg)]
        return float(e.max()) if e.size else float("nan")

    def stats(self) -> dict:
        """The numbers a TrialRecord keeps about its alignment."""
        e = self.error_deg[np.isfinite(self.error_deg)]
        return {
            "alignment": "interpolated" if self.interpolated else "reports at the sample instants",
            "alignment_error_deg_max": float(e.max()) if e.size else None,
            "alignment_error_deg_median": float(np.median(e)) if e.size else None,
            "report_interval_ms_median": self.report_interval_ms,
            "samples_not_reported": self.missing,
        }


def _sorted_reports(t: np.ndarray, h: np.ndarray):
    """The reports as :func:`align_reports` samples them: by time (the first of equal times
    kept), headings unwrapped; their median interval (ms) and, per interval, the largest
    |y''| around it (second divided differences of the reports)."""
    order = np.argsort(t, kind="stable")
    t, h = t[order], h[order]
    keep = np.concatenate([[True], np.diff(t) > 0])
    t, h = t[keep], h[keep]
    y = unwrap_sequence_deg(h)
    interval = float(np.median(np.diff(t))) if t.size > 1 else float("nan")
    curv = np.zeros(max(t.size - 1, 0))
    if t.size >= 3:
        d1 = np.diff(y) / np.diff(t)
        d2 = np.abs(2.0 * np.diff(d1) / (t[2:] - t[:-2]))
        # interval i (t[i], t[i+1]) touches second differences i-1 and i; take the largest of
        # i-2 .. i+1, so that a lost report (a longer interval) still sees the kink beside it
        padded = np.concatenate([[d2[0], d2[0]], d2, [d2[-1], d2[-1]]])
        curv = np.max(np.stack([padded[j : j + t.size - 1] for j in range(4)]), axis=0)
    return t, y, interval, curv


def align_reports(
    t_ms,
    heading_deg,
    t0_ms: float,
    ts_ms: float,
    n: int,
    max_gap_ms: float,
    t0_uncertainty_ms: float = 0.0,
    interpolate: bool = True,
) -> Aligned:
    """Sample ``n`` grid times ``t0_ms + k * ts_ms`` from reports ``(t_ms, heading_deg)``
    (any order, duplicates by time keep the first). See the module docstring. With
    ``interpolate`` false only a report stamped at a grid time gives that sample (reports on
    the grid, as in lockstep): any other sample is NaN."""
    if n < 0 or ts_ms <= 0 or max_gap_ms <= 0:
        raise ValueError(
            f"expected n >= 0, ts_ms > 0, max_gap_ms > 0, got {n}, {ts_ms}, {max_gap_ms}"
        )
    t = np.asarray(t_ms, dtype=float)
    h = np.asarray(heading_deg, dtype=float)
    if t.shape != h.shape or t.ndim != 1:
        raise ValueError(
            f"t_ms and heading_deg must be 1-D of one length, got {t.shape}, {h.shape}"
        )
    grid = t0_ms + np.arange(n) * ts_ms
    out = np.full(n, np.nan)
    err = np.full(n, np.nan)
    if t.size == 0:
        return Aligned(out, err, grid, float("nan"))
    t, y, interval, curv = _sorted_reports(t, h)
    exact_tol = 1e-6
    # all grid times at once, each as the per-sample rule: a report stamped at the grid time
    # (the first at or after it, within exact_tol) gives the sample; else, interpolating, the
    # two reports around it when their gap is bridged; the same float operations in the same
    # order per sample (tests/link/test_alignment_vector.py compares it with the loop it replaced)
    j = np.searchsorted(t, grid)
    jc = np.minimum(j, t.size - 1)
    exact = (j < t.size) & (np.abs(t[jc] - grid) <= exact_tol)
    if exact.any():
        je = jc[exact]
        slope = np.zeros(je.size)
        if t.size > 1:
            a = np.maximum(je - 1, 0)
            b = np.minimum(je + 1, t.size - 1)
            near = t[b] - t[a] <= 2 * max_gap_ms
            a, b = a[near], b[near]
            slope[near] = np.abs((y[b] - y[a]) / (t[b] - t[a]))
        out[exact] = y[je]
        err[exact] = t0_uncertainty_ms * slope
    if interpolate:
        between = ~exact & (j > 0) & (j < t.size)
        jb = j[between]
        span = t[jb] - t[jb - 1]
        bridged = ~(span > max_gap_ms)  # a gap the interpolation does not bridge stays NaN
        k = np.flatnonzero(between)[bridged]
        jb, span = jb[bridged], span[bridged]
        i = jb - 1
        f = (grid[k] - t[i]) / span
        out[k] = y[i] + f * (y[jb] - y[i])
        slope = np.abs((y[jb] - y[i]) / span)
        err[k] = span * span * curv[i] + t0_uncertainty_ms * slope
    return Aligned(np.where(np.isnan(out), np.nan, _wrap(out)), err, grid, interval, interpolate)
