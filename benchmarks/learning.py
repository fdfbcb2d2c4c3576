"""The matrix-free finite-trial check against dense linear algebra, and its speed.

    python benchmarks/learning.py [--repeat 3]

Prints a Markdown table (pasted into BENCHMARKS.md): for the default mission's filters (eq. (20),
zero-phase Butterworth Q at 0.6 Hz with the hold and zero edge rules, exact one-step-lead
inverse L) and for the mismatched scenario 2 (L from eq. (21) on the plant of eq. (20)), the
spectral radius and 2-norm of M = Q(1 - LP) from ``finite_trial_check`` (Arnoldi on filter
applications, tolerance 1e-12 on the Ritz residual) and from LAPACK on the N x N matrix at
N = 2000, their relative difference, and the matrix-free wall time at N = 2000 and, for the
nominal maps, 10^4 and 10^5. (Under mismatch the top of the spectrum is a dense cluster and the
solver falls back to ARPACK with restarts: seconds at N = 2000, much longer for long trials.)
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from gcs_ilc.core import design as dz  # noqa: E402
from gcs_ilc.core.filters import TransferFunction  # noqa: E402

P = TransferFunction([0.0, 0.01241], [0.9829, -1.775, 0.8041])  # eq. (20)
P_HAT = TransferFunction([0.0, 0.01241], [0.7175, -1.292, 0.587])  # eq. (21)


def cases():
    for edge in ("hold", "zero"):
        Q = dz.butterworth_q(0.6, 2, 0.1, zero_phase=True, edge=edge)
        yield f"nominal (eq. (20)), edge {edge}", P, Q, dz.inverse_l(P)
    Q = dz.butterworth_q(0.6, 2, 0.1, zero_phase=True, edge="hold")
    yield "mismatch (L from eq. (21)), edge hold", P, Q, dz.inverse_l(P_HAT)


def timed(fn, repeat):
    times, out = [], None
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return out, statistics.median(times)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args(argv)
    rows = []
    for name, Pp, Q, L in cases():
        free, t2k = timed(
            lambda Pp=Pp, Q=Q, L=L: dz.finite_trial_check(Pp, Q, L, 2000), args.repeat
        )
        dense, t_dense = timed(
            lambda Pp=Pp, Q=Q, L=L: dz.finite_trial_check_dense(Pp, Q, L, 2000), 1
        )
        big = {}
        for n in (10_000, 100_000) if name.startswith("nominal") else ():
            big[n] = timed(
                lambda Pp=Pp, Q=Q, L=L, n=n: dz.finite_trial_check(Pp, Q, L, n), args.repeat
            )
        d_rho = abs(free.spectral_radius - dense.spectral_radius) / dense.spectral_radius
        d_norm = abs(free.norm_2 - dense.norm_2) / dense.norm_2
        rows.append((name, free, d_rho, d_norm, t2k, t_dense, big))
    print()
    print(
        "| finite-trial map M = Q(1 - LP) | ρ (N = 2000) | ρ: matrix-free vs dense | "
        "2-norm: matrix-free vs dense | matrix-free N = 2000 | dense N = 2000 | "
        "matrix-free N = 10^4 | matrix-free N = 10^5 (ρ) |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for name, free, d_rho, d_norm, t2k, t_dense, big in rows:
        t4 = f"{big[10_000][1] * 1e3:.0f} ms" if big else "-"
        t5 = (
            f"{big[100_000][1] * 1e3:.0f} ms ({big[100_000][0].spectral_radius:.6f})"
            if big
            else "-"
        )
        print(
            f"| {name} | {free.spectral_radius:.10f} | {d_rho:.1e} | {d_norm:.1e} | "
            f"{t2k * 1e3:.0f} ms | {t_dense:.1f} s | {t4} | {t5} |"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
