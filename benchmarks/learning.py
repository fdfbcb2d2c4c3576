"""The matrix-free finite-trial check against dense linear algebra, and its speed.

    python benchmarks/learning.py [--repeat 3] [--quick]

Prints a Markdown table (pasted into BENCHMARKS.md): for the default mission's filters (eq. (20),
zero-phase Butterworth Q at 0.6 Hz with the hold and zero edge rules, exact one-step-lead
inverse L) and for the mismatched scenario 2 (L from eq. (21) on the plant of eq. (20)), the
spectral radius and 2-norm of M = Q(1 - LP) from ``finite_trial_check`` and from LAPACK at
N = 2000, their relative difference, and the wall time of ``finite_trial_check`` at N = 2000,
10^4 and 10^5 (with how ρ was obtained at N = 10^5, and the CPU time of the N = 10^5 check:
on a loaded machine the wall time is mostly waiting for a core), with the time of one
application of M at N = 10^5 in the same run (the machine is shared: compare ratios).

The dense reference: LAPACK on M where its top eigenvalue stands apart (nominal); under
mismatch the top is a cluster of a strongly non-normal map whose eigenvalues LAPACK cannot
resolve on M itself (column "LAPACK on M"), so the reference is LAPACK on D M D^-1,
D = diag(r^t), at r = 0.92 and 0.93 (equal eigenvalues; the table shows the two agree).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from gcs_ilc.core import design as dz  # noqa: E402
from gcs_ilc.core.filters import TransferFunction  # noqa: E402
from gcs_ilc.core.similarity import scaled_apply  # noqa: E402

P = TransferFunction([0.0, 0.01241], [0.9829, -1.775, 0.8041])  # eq. (20)
P_HAT = TransferFunction([0.0, 0.01241], [0.7175, -1.292, 0.587])  # eq. (21)


def cases():
    for edge in ("hold", "zero"):
        Q = dz.butterworth_q(0.6, 2, 0.1, zero_phase=True, edge=edge)
        yield f"nominal (eq. (20)), edge {edge}", P, Q, dz.inverse_l(P)
    for edge in ("hold", "zero"):
        Q = dz.butterworth_q(0.6, 2, 0.1, zero_phase=True, edge=edge)
        yield f"mismatch (L from eq. (21)), edge {edge}", P, Q, dz.inverse_l(P_HAT)


def balanced_dense_radius(Pp, Q, L, n, r) -> float:
    M = Q * (1.0 - L * Pp)
    return float(np.max(np.abs(np.linalg.eigvals(scaled_apply(M, np.eye(n), r)))))


def timed(fn, repeat):
    times, cpus, out = [], [], None
    for _ in range(repeat):
        t, c = time.perf_counter(), time.process_time()
        out = fn()
        times.append(time.perf_counter() - t)
        cpus.append(time.process_time() - c)
    timed.cpu = statistics.median(cpus)
    return out, statistics.median(times)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--quick", action="store_true", help="one repeat")
    args = ap.parse_args(argv)
    if args.quick:
        args.repeat = 1
    rows = []
    x = np.random.default_rng(0).standard_normal(100_000)
    for name, Pp, Q, L in cases():
        free, t2k = timed(
            lambda Pp=Pp, Q=Q, L=L: dz.finite_trial_check(Pp, Q, L, 2000), args.repeat
        )
        dense = dz.finite_trial_check_dense(Pp, Q, L, 2000)
        ref = dense.spectral_radius
        agree = "-"
        if name.startswith("mismatch"):
            a, b = (balanced_dense_radius(Pp, Q, L, 2000, r) for r in (0.92, 0.93))
            ref, agree = a, f"{abs(a - b) / a:.0e}"
        big = {
            n: timed(lambda Pp=Pp, Q=Q, L=L, n=n: dz.finite_trial_check(Pp, Q, L, n), args.repeat)
            for n in (10_000, 100_000)
        }
        cpu_1e5 = timed.cpu
        M = Q * (1.0 - L * Pp)
        _, t_apply = timed(lambda M=M: M.apply(x), args.repeat)
        d_rho = abs(free.spectral_radius - ref) / ref
        d_norm = abs(free.norm_2 - dense.norm_2) / dense.norm_2
        rows.append((name, free, dense, ref, agree, d_rho, d_norm, t2k, big, cpu_1e5, t_apply))
    print()
    print(
        "| finite-trial map M = Q(1 - LP) | ρ (N = 2000) | LAPACK on M | LAPACK reference "
        "(D M D^-1 at r = 0.92 vs 0.93) | ρ vs reference | 2-norm vs LAPACK | N = 2000 | "
        "N = 10^4 | N = 10^5 (ρ, how) | CPU, N = 10^5 | "
        "||M||_2 at N = 10^5 [upper], how | one M.apply, N = 10^5 |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for name, free, dense, ref, agree, d_rho, d_norm, t2k, big, t1, t_apply in rows:
        print(
            f"| {name} | {free.spectral_radius:.10f} | {dense.spectral_radius:.10f} | "
            f"{ref:.10f} ({agree}) | {d_rho:.1e} | {d_norm:.1e} | {t2k:.2f} s | "
            f"{big[10_000][1]:.2f} s | {big[100_000][1]:.2f} s "
            f"({big[100_000][0].spectral_radius:.10f}, "
            f"{big[100_000][0].spectral_radius_method}) | {t1:.2f} s | "
            f"{big[100_000][0].norm_2:.10f} "
            f"[{big[100_000][0].norm_2_upper:.10f}], {big[100_000][0].norm_2_method} | "
            f"{t_apply * 1e3:.0f} ms |"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
