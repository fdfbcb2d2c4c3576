"""How far a real-time trial's response may be from simulate's, from what that trial recorded.

simulate's sample k is P(z)'s output for the commands switched exactly on the trial's grid
``g_j = t0 + j Ts`` (vehicle clock, ``t0`` = the ``ilc_start`` stamp), from rest at r[0]. A
vehicle whose heading is the zero-order-hold continuous equivalent of P(z) (the system whose
samples P(z) gives for a piecewise-constant input) differs from it only through its input
``u(t)``: setpoints take effect at their arrival, not on the grid, and the vehicle rests between
trials for a finite time. With ``e(t) = u(t) - u_sim(t)`` (``u_sim``: r[0] before g_0, the
float32 command j on [g_j, g_j+1)), the heading differs by ``dy(t) = (h * e)(t)``, the plant's
impulse response ``h`` applied to the measured input error: the trial's timing error
propagated through the plant. The recorded response is the heading read off the vehicle's
ATTITUDE reports at ``g_k``; its error is at most the trial's own alignment bound
(``alignment_error_deg_max``: interpolation plus 1 ms of stamp times the slope) plus the
float32 wire. So, per sample and without anything tuned::

    |fly_k - simulate_k - dy(g_k)| <= alignment_error_deg_max + WIRE_DEG + truncation

``u(t)`` is rebuilt from sitl-mock's trace: the input P(z) sampled at each instant (rows
k = -1) and every accepted setpoint's arrival (rows k = -2, arrival in ms with us resolution).
``dy`` is integrated from ``WINDOW_S`` before g_0 (``truncation`` bounds the input before
that) with the continuous equivalent computed here from scipy's matrix logarithm, not from the
mock's code. Pure: numpy and scipy, no sockets.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import linalg

# ATTITUDE.yaw and the setpoint's yaw are float32 radians in (-pi, pi]: half a float32 spacing
# at pi (2**-22 rad) is the most either rounds, 2**-23 rad in degrees.
WIRE_DEG = math.degrees(2.0**-23)
WINDOW_S = 25.0  # the input history integrated before g_0


def augmented_generator(num, den) -> np.ndarray:
    """``G`` with ``expm(G f) = [[A, B], [0, 1]]**f`` for P(z) in direct form II transposed
    (state ``z``, ``y = z[0] + b0 x``): the zero-order-hold continuous equivalent, per sample."""
    n = max(len(num), len(den))
    b = np.array(list(num) + [0.0] * (n - len(num))) / den[0]
    a = np.array(list(den) + [0.0] * (n - len(den))) / den[0]
    m = n - 1
    phi = np.zeros((m + 1, m + 1))
    for i in range(m):
        phi[i, 0] = -a[i + 1]
        if i + 1 < m:
            phi[i, i + 1] = 1.0
        phi[i, m] = b[i + 1] - a[i + 1] * b[0]
    phi[m, m] = 1.0
    gen = linalg.logm(phi)
    assert np.max(np.abs(np.imag(gen))) < 1e-9, "P(z) has no real continuous equivalent"
    return np.real(gen), float(b[0])


def response_to_input(gen, b0, t_switch_ms, u_after, t_query_ms, ts_ms) -> np.ndarray:
    """The continuous equivalent's output, from zero state before the first switch, for the
    piecewise-constant input that becomes ``u_after[i]`` at ``t_switch_ms[i]`` (increasing),
    at the times ``t_query_ms`` (increasing)."""
    m = gen.shape[0] - 1
    s = np.zeros(m + 1)
    t_prev, out, i = t_switch_ms[0], [], 0
    for tq in t_query_ms:
        while i < len(t_switch_ms) and t_switch_ms[i] <= tq:
            s = linalg.expm(gen * ((t_switch_ms[i] - t_prev) / ts_ms)) @ s
            s[m] = u_after[i]
            t_prev = t_switch_ms[i]
            i += 1
        sq = linalg.expm(gen * ((tq - t_prev) / ts_ms)) @ s
        out.append(sq[0] + b0 * sq[m])
    return np.array(out)


def impulse_tail_deg_per_deg(gen, t_from_s: float, ts_s: float, until_s: float = 200.0) -> float:
    """``integral of |h(t)| dt`` over [t_from_s, until_s] (the effect of a unit input error
    older than ``t_from_s``; past 200 s it is below 1e-80 for a plant whose poles are within
    0.95), on a 10 ms grid with |h| at the larger end of each step."""
    m = gen.shape[0] - 1
    dt = 1e-2 / ts_s
    step = linalg.expm(gen * dt)
    s = linalg.expm(gen * (t_from_s / ts_s)) @ gen[:, m]  # d/dt of the unit-step response
    total, prev = 0.0, abs(s[0])
    for _ in range(int((until_s - t_from_s) / 1e-2)):
        s = step @ s
        cur = abs(s[0])
        total += max(prev, cur) * dt
        prev = cur
    return total


def plant_input(trace_rows, r0_deg: float):
    """(switch times ms, inputs) of the yaw input P(z) was given, from the mock's trace:
    the input sampled at each instant and every setpoint arrival between instants."""
    events = []
    for t_ms, k, target, arrival_ms, _ in trace_rows:
        if k == -1:
            events.append((float(t_ms), 0, target))  # on an instant, before an arrival there
        elif k == -2:
            events.append((arrival_ms, 1, target))
    events.sort(key=lambda e: (e[0], e[1]))
    times, values, prev = [], [], r0_deg
    for t, _, u in events:
        u = prev + ((u - prev + 180.0) % 360.0 - 180.0)
        times.append(t)
        values.append(u)
        prev = u
    return np.array(times), np.array(values)


def timing_error_response(plant, trace_rows, t0_ms, ts_ms, commands_deg, r0_deg, n):
    """``dy(g_k)``, k < n, and the truncation bound (deg): see the module docstring.
    ``commands_deg``: the float32 commands simulate was given (continuous degrees)."""
    gen, b0 = augmented_generator(plant.num, plant.den)
    t_act, u_act = plant_input(trace_rows, r0_deg)
    start = t0_ms - WINDOW_S * 1000.0
    grid = t0_ms + ts_ms * np.arange(n)
    before = t_act < start
    u_start = u_act[before][-1] if before.any() else r0_deg
    keep = (t_act >= start) & (t_act <= grid[-1])
    t_act = np.concatenate([[start], t_act[keep]])
    u_act = np.concatenate([[u_start], u_act[keep]])
    # e(t) = u(t) - u_sim(t) on the union of both switch times
    t_sim = np.concatenate([[start], grid])
    u_sim = np.concatenate([[r0_deg], commands_deg[:n]])
    times = np.union1d(t_act, t_sim)
    e = (
        u_act[np.searchsorted(t_act, times, side="right") - 1]
        - (u_sim[np.searchsorted(t_sim, times, side="right") - 1])
    )
    dy = response_to_input(gen, b0, times, e, grid, ts_ms)
    # the input before the window: at most the largest |u - r0| the trace shows
    worst = float(np.max(np.abs(plant_input(trace_rows, r0_deg)[1] - r0_deg)))
    tail = impulse_tail_deg_per_deg(gen, WINDOW_S, ts_ms / 1000.0)
    return dy, worst * tail


def trial_arrivals(trace_rows, t0_ms: float, ts_ms: float, commands_deg, tol_deg: float = 2e-5):
    """The arrival (ms) of each command's setpoint: the commands, in order, as a subsequence of
    the setpoints accepted from a sample before the trial's first grid time to a sample after
    its last (the companion's hover setpoints just before sample 0 and the ground station's
    after the trial may be among them). None when the commands are not all there in order."""
    n = len(commands_deg)
    lo, hi = t0_ms - ts_ms, t0_ms + (n + 1) * ts_ms
    rows = [(r[3], r[2]) for r in trace_rows if r[1] == -2 and lo <= r[3] < hi]
    out, j = [], 0
    for t, yaw in rows:
        if j < n and abs((yaw - commands_deg[j] + 180.0) % 360.0 - 180.0) < tol_deg:
            if j == 0 or t >= t0_ms + (j - 0.5) * ts_ms:
                out.append(t)
                j += 1
    return out if j == n else None


DROP_REASONS = {1: "not in OFFBOARD", 2: "frame", 3: "force", 4: "invalid"}


def arrivals_gap(trace_rows, t0_ms: float, ts_ms: float, commands_deg, tol_deg: float = 2e-5):
    """Why :func:`trial_arrivals` found no arrivals, in words, for a failure's message: the
    first command not found (where the subsequence broke) and the accepted setpoints near its
    grid time (arrival ms from t0, yaw)."""
    n = len(commands_deg)
    lo, hi = t0_ms - ts_ms, t0_ms + (n + 1) * ts_ms
    rows = [(r[3], r[2]) for r in trace_rows if r[1] == -2 and lo <= r[3] < hi]
    j = 0
    for t, yaw in rows:
        if j < n and abs((yaw - commands_deg[j] + 180.0) % 360.0 - 180.0) < tol_deg:
            if j == 0 or t >= t0_ms + (j - 0.5) * ts_ms:
                j += 1
    if j == n:
        return "all found"
    g = t0_ms + j * ts_ms
    near = [
        (round(r[3] - t0_ms, 3), r[2])
        for r in trace_rows
        if r[1] == -2 and g - 3 * ts_ms <= r[3] < g + 3 * ts_ms
    ]
    # rows k = -3 (sitl-mock --trace-drops): setpoints the vehicle dropped, and why
    dropped = [
        (round(r[3] - t0_ms, 3), r[2], DROP_REASONS.get(int(r[4]), r[4]))
        for r in trace_rows
        if r[1] == -3 and g - 3 * ts_ms <= r[3] < g + 3 * ts_ms
    ]
    return (
        f"command {j} of {n} ({float(commands_deg[j])!r} deg, grid {j * ts_ms:g} ms after t0) not "
        f"found; {len(rows)} setpoints accepted in the window; near it: {near}; dropped near it "
        f"(ms from t0, yaw, why): {dropped}"
    )
