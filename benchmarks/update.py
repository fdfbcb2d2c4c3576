"""One Algorithm 1 update (eqs. (2), (10)-(11)) for N = 10^3 ... 10^6 samples: time and memory.

    python benchmarks/update.py [--quick] [--repeat R]

The default mission's filters (eq. (20), zero-phase Butterworth Q at 0.6 Hz with the hold edge,
exact one-step-lead inverse L, Δ of Table 1's design 4) and safety bounds (150 deg, 150 deg per
sample), on a smooth error of N samples. Three updates through ``learning.learn``:

- eq. (2): no Δ term yet (s_{j+1} = Q{s_j + L{e_j}}, projected onto the bounds);
- eq. (10) with two Δ terms in E (their sum is carried, so the cost is that of eq. (2));
- the update at a convergence, which builds the new term Δ{e_j} (design 4: 10 filter passes as
  written, 8 with L Q of e applied once for the two terms that share it) and the largest gain
  within the bounds.

Each is timed on the fast path (what gcs-ilc runs) and on the reference path (every filter by
the plain scipy calls, ``filters.apply_reference``, and the bounds by the per-sample loop), in
the same run: the ratio is the speed-up. Peak memory of one update is from tracemalloc (numpy
reports its arrays to it), per sample. Beside them, the same eq. (2) update with dense lifted
matrices (s' = Q_N (s + L_N e), what most ILC code does), up to the N where its two N x N
matrices fit in --dense-max-mb. Times are CPU time (``time.process_time``), medians of --repeat
runs (fewer at large N): on a shared machine the wall time also counts waiting for a core.

    python benchmarks/update.py --compare REV [--rounds 3] [--quick]

A/B in one run: the fast path of git revision REV (its ``gcs_ilc`` extracted to a temporary
folder) against the working tree's, each measured in its own child process, the two
alternating ``--rounds`` times so that a change of the machine's load falls on both; per N
and update, the median over the rounds of each side's medians, and their ratio.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
import tracemalloc
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
CODE_ENV = "GCS_ILC_UPDATE_BENCH_CODE"  # --compare: the folder whose gcs_ilc a child measures
sys.path.insert(0, os.environ.get(CODE_ENV, str(ROOT)))

from gcs_ilc.core import design as dz  # noqa: E402
from gcs_ilc.core import learning as lr  # noqa: E402
from gcs_ilc.core.filters import Filter, TransferFunction, apply_reference  # noqa: E402

P = TransferFunction([0.0, 0.01241], [0.9829, -1.775, 0.8041])  # eq. (20)


class Reference(Filter):
    """A filter applied by the reference path."""

    def __init__(self, f):
        self.f = f

    def apply(self, x):
        return apply_reference(self.f, x)


def _limit_rate_loop(out, max_step):
    prev = 0.0
    for t in range(out.size):
        out[t] = min(max(out[t], prev - max_step), prev + max_step)
        prev = out[t]


def laws():
    Q = dz.butterworth_q(0.6, 2, 0.1, zero_phase=True, edge="hold")
    L = dz.inverse_l(P)
    D = dz.compensator(P, Q, L, *dz.TABLE1[4], pl_gain=dz.exact_inverse_gain(P, L))
    common = dict(convergence="plateau", max_learning_signal_deg=150.0, max_learning_step_deg=150.0)
    fast = lr.LearningLaw(Q=Q, L=L, Delta=D, **common)
    ref = lr.LearningLaw(Q=Reference(Q), L=Reference(L), Delta=Reference(D), **common)
    return fast, ref


def states(law, n):
    """(error, {case: state}) for the three updates."""
    t = np.arange(n) / n
    e = 3.0 * np.sin(2 * np.pi * 3 * t) + 0.5 * np.cos(2 * np.pi * 17 * t)
    s = 0.1 * np.cos(2 * np.pi * 5 * t)
    plain = replace(lr.initial_state(n), s=s)
    e_a, e_b = 0.2 * e, 0.05 * e
    comp = law.Delta.apply(e_a) + law.Delta.apply(e_b)
    norm = float(np.linalg.norm(e))
    with_terms = replace(
        plain,
        s=s + comp,
        final_errors=(e_a, e_b),
        term_gains=(1.0, 1.0),
        compensation=comp,
        norms=(3 * norm, 2 * norm, norm * 1.5, norm * 1.2),
        converged=(False, True, False, True),
        law_terms=(0, 0, 1, 1),
    )
    converging = replace(plain, norms=(norm, norm), converged=(False, False), law_terms=(0, 0))
    return e, {"eq. (2)": plain, "eq. (10), 2 terms": with_terms, "adds a term": converging}


def timed(fn, repeat):
    """Median CPU seconds of fn (process time: a shared machine's waiting for a core is not
    counted, the work and its page faults are)."""
    times = []
    for _ in range(repeat):
        t0 = time.process_time()
        fn()
        times.append(time.process_time() - t0)
    return statistics.median(times)


def peak_bytes(fn):
    tracemalloc.start()
    fn()
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return peak


def measure(sizes, repeat, dense_max_mb, reference=True):
    fast_law, ref_law = laws()
    rows = []
    for n in sizes:
        reps = max(1, repeat if n <= 10**4 else repeat // 3 if n <= 10**5 else 3)
        e, cases = states(fast_law, n)
        for case, state in cases.items():
            up = lr.learn(fast_law, state, e)
            assert up.law_updated == (case == "adds a term"), case
            t_fast = timed(lambda s=state, e=e: lr.learn(fast_law, s, e), reps)
            mem = peak_bytes(lambda s=state, e=e: lr.learn(fast_law, s, e))
            t_ref, diff = float("nan"), 0.0
            if reference and (n < 10**6 or case == "eq. (2)"):  # adding a term at 10^6: minutes
                keep = lr._limit_rate
                lr._limit_rate = _limit_rate_loop
                try:
                    ref_reps = reps if n < 10**6 else 1
                    t_ref = timed(lambda s=state, e=e: lr.learn(ref_law, s, e), ref_reps)
                    ref_s = lr.learn(ref_law, state, e).state.s
                finally:
                    lr._limit_rate = keep
                diff = float(np.max(np.abs(up.state.s - ref_s)) / np.max(np.abs(ref_s)))
            rows.append(dict(n=n, case=case, fast=t_fast, ref=t_ref, mem=mem, diff=diff))
        # dense lifted matrices: Q_N and L_N built once; the update is two matrix-vector products
        if reference and 2 * n * n * 8 <= dense_max_mb * 2**20:
            Qm, Lm = fast_law.Q.lifted(n), fast_law.L.lifted(n)
            st = cases["eq. (2)"]

            def dense(st=st, Qm=Qm, Lm=Lm, e=e):
                s_free = Qm @ (st.s + Lm @ e) + st.compensation
                return lr.limit_learning_signal(s_free, 150.0, 150.0)[0]

            t_dense = timed(dense, reps)
            diff = float(np.max(np.abs(dense() - lr.learn(fast_law, st, e).state.s)))
            rows.append(dict(n=n, case="dense eq. (2)", fast=t_dense, mem=2 * n * n * 8, diff=diff))
            del Qm, Lm
    return rows


def table(rows) -> str:
    by_n = {}
    for r in rows:
        by_n.setdefault(r["n"], {})[r["case"]] = r
    out = [
        "| N | eq. (2) | eq. (10), 2 terms | adds a term (design 4) | per sample (eq. (2)) | "
        "peak memory per sample (eq. (2) / adds a term) | reference path eq. (2) (fast is Nx) | "
        "reference path adds a term (fast is Nx) | dense lifted eq. (2) (fast is Nx) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for n, c in sorted(by_n.items()):
        a, b, t = c["eq. (2)"], c["eq. (10), 2 terms"], c["adds a term"]
        d = c.get("dense eq. (2)")
        dense = f"{_ms(d['fast'])} ({d['fast'] / a['fast']:.0f}x)" if d else "does not fit"
        out.append(
            f"| {n:,} | {_ms(a['fast'])} | {_ms(b['fast'])} | {_ms(t['fast'])} | "
            f"{a['fast'] / n * 1e9:.0f} ns | {a['mem'] / n:.0f} B / {t['mem'] / n:.0f} B | "
            f"{_ms(a['ref'])} ({a['ref'] / a['fast']:.1f}x) | "
            f"{_ref(t)} | {dense} |"
        )
    worst = max(r["diff"] for r in rows if r["case"] != "dense eq. (2)")
    out.append("")
    out.append(f"Largest difference fast vs reference path, relative to max |s|: {worst:.1e}.")
    return "\n".join(out)


def _ref(r):
    if r["ref"] != r["ref"]:  # NaN: not run
        return "not run"
    return f"{_ms(r['ref'])} ({r['ref'] / r['fast']:.1f}x)"


def _ms(seconds):
    return f"{seconds * 1e3:.2f} ms" if seconds < 0.1 else f"{seconds * 1e3:.0f} ms"


CASES = ("eq. (2)", "eq. (10), 2 terms", "adds a term")


def dot_probe(calls: int = 2000) -> str:
    """--dot-probe: wall and CPU time of ``calls`` np.dot(x, x) at 10 000 and 10 001 samples
    (OpenBLAS hands a longer ddot to its threads: why learning.DOT_CHUNK is 10 000)."""
    out = []
    for n in (10_000, 10_001):
        x = np.ones(n)
        w0, c0 = time.perf_counter(), time.process_time()
        for _ in range(calls):
            x.dot(x)
        w, c = time.perf_counter() - w0, time.process_time() - c0
        out.append(f"n = {n}: {calls} calls, {w:.3f} s wall, {c:.3f} s CPU")
    return "; ".join(out) + f"; load average {os.getloadavg()[0]:.1f}"


def compare(rev: str, sizes, repeat, rounds) -> str:
    """--compare: REV's fast path (A) against the working tree's (B), alternating children."""
    with tempfile.TemporaryDirectory(prefix="gcs-ilc-update-ab-") as old:
        archive = subprocess.run(
            ["git", "archive", rev, "gcs_ilc"], cwd=ROOT, capture_output=True, check=True
        )
        subprocess.run(["tar", "-x", "-C", old], input=archive.stdout, check=True)
        load0, t0 = os.getloadavg(), time.time()
        got = {"A": [], "B": []}
        for _ in range(rounds):
            for side, code in (("A", old), ("B", str(ROOT))):
                args = [sys.executable, __file__, "--child-json", "--repeat", str(repeat)]
                args += ["--sizes", ",".join(str(n) for n in sizes)]
                out = subprocess.run(
                    args, env={**os.environ, CODE_ENV: code}, capture_output=True, check=True
                )
                got[side].append({(r["n"], r["case"]): r["fast"] for r in json.loads(out.stdout)})
        load1, wall = os.getloadavg(), time.time() - t0
    med = {
        side: {k: statistics.median(run[k] for run in runs) for k in runs[0]}
        for side, runs in got.items()
    }
    head = (
        f"`python benchmarks/update.py --compare {rev} --rounds {rounds}"
        f"{' --quick' if sizes[-1] < 10**6 else ''}`, "
        f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime(t0))}, {wall:.0f} s; load average "
        f"{load0[0]:.1f} / {load0[1]:.1f} / {load0[2]:.1f} (1 / 5 / 15 min) at the start, "
        f"{load1[0]:.1f} / {load1[1]:.1f} / {load1[2]:.1f} at the end. A = {rev}, B = the "
        f"working tree; CPU time, median of {rounds} alternating child runs' medians."
    )
    out = [head, "", "| N | " + " | ".join(f"{c}: A / B (A/B)" for c in CASES) + " |"]
    out.append("|---|" + "---|" * len(CASES))
    for n in sizes:
        cells = []
        for c in CASES:
            a, b = med["A"][(n, c)], med["B"][(n, c)]
            cells.append(f"{_ms(a)} / {_ms(b)} ({a / b:.1f}x)")
        out.append(f"| {n:,} | " + " | ".join(cells) + " |")
    return "\n".join(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="N up to 10^5, fewer repeats")
    ap.add_argument("--repeat", type=int, default=15)
    ap.add_argument("--dense-max-mb", type=float, default=600.0)
    ap.add_argument("--compare", metavar="REV", help="A/B: git revision REV against the tree")
    ap.add_argument("--rounds", type=int, default=3, help="--compare: alternations")
    ap.add_argument("--dot-probe", action="store_true", help="np.dot at 10 000 / 10 001 samples")
    ap.add_argument("--sizes", help=argparse.SUPPRESS)  # a child's N, comma-separated
    ap.add_argument("--child-json", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    sizes = [10**3, 3000, 10**4, 10**5] + ([] if args.quick else [10**6])
    if args.sizes:
        sizes = [int(v) for v in args.sizes.split(",")]
    repeat = 5 if args.quick else args.repeat
    if args.dot_probe:
        print(dot_probe())
        return 0
    if args.child_json:
        print(json.dumps(measure(sizes, repeat, 0.0, reference=False)))
        return 0
    if args.compare:
        print(compare(args.compare, sizes, repeat, args.rounds))
        return 0
    print(table(measure(sizes, repeat, args.dense_max_mb)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
