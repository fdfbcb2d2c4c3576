"""Benchmark of ``gcs-ilc sweep`` behind BENCHMARKS.md. Rerun: python benchmarks/sweep.py

The grid of 4 designs x 20 seeds on missions/paper_scenario2.yaml (80 simulations of 14
trials), three ways: ``gcs-ilc sweep --jobs 2`` (two worker processes), ``--jobs 1`` (the same
simulations one by one in one process), and 80 ``gcs-ilc simulate`` commands one after
another (one process and one run folder each). The sweeps alternate, --repeat times each;
medians of the whole command and of the simulations alone (the ``wall time`` the sweep
prints: from the first simulation's start to the last one's result). Wall times on whatever
machine runs it, which may be shared: compare within one run.
"""

from __future__ import annotations

import argparse
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
MISSION = ROOT / "missions" / "paper_scenario2.yaml"
GCS = [sys.executable, "-m", "gcs_ilc.cli"]
GRID = ["--grid", "ilc.compensator.design=1,2,3,4", "--grid", "sitl.seed=1..20"]


def sweep(jobs: int, out: Path) -> tuple[float, float]:
    t = time.perf_counter()
    cmd = [*GCS, "sweep", str(MISSION), *GRID, "--jobs", str(jobs), "-o", str(out)]
    text = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
    whole = time.perf_counter() - t
    return whole, float(re.search(r"^wall time ([0-9.]+) s$", text, re.M).group(1))


def _timed_point(point, root):
    from gcs_ilc.sweep import simulate_point

    t, c = time.perf_counter(), time.process_time()
    simulate_point(str(MISSION), [], point, root, None)
    return time.perf_counter() - t, time.process_time() - c


def per_simulation_ms(jobs: int, root: Path) -> tuple[float, float]:
    """Median wall and CPU time of one simulation measured inside the process that runs it:
    how much each worker gets done, whatever the others on the machine are doing (the CPU
    time is what the simulation costs; wall above it is waiting for a core)."""
    from concurrent.futures import ProcessPoolExecutor

    import gcs_ilc.campaign  # noqa: F401  (loaded before the workers fork, as the sweep does)
    from gcs_ilc.sweep import grid_points, parse_grid

    points = grid_points(parse_grid(["ilc.compensator.design=1,2,3,4", "sitl.seed=1..20"]))
    if jobs == 1:
        times = [_timed_point(p, str(root)) for p in points]
    else:
        with ProcessPoolExecutor(jobs) as pool:
            times = list(pool.map(_timed_point, points, [str(root)] * len(points), chunksize=10))
    wall, cpu = zip(*times, strict=True)
    return 1000 * statistics.median(wall), 1000 * statistics.median(cpu)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument(
        "--skip-separate",
        action="store_true",
        help="leave out the 80 separate gcs-ilc simulate commands (minutes on a busy machine)",
    )
    args = ap.parse_args()
    load0 = os.getloadavg()
    times: dict[int, list] = {args.jobs: [], 1: []}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for i in range(args.repeat):
            for jobs in (args.jobs, 1):
                times[jobs].append(sweep(jobs, tmp / f"jobs{jobs}-{i}"))
        per_sim = {j: per_simulation_ms(j, tmp / f"per-sim-{j}") for j in (args.jobs, 1)}
        t0 = time.perf_counter()
        for design in (1, 2, 3, 4) if not args.skip_separate else ():
            for seed in range(1, 21):
                out = tmp / f"sim-{design}-{seed}"
                sets = ["--set", f"ilc.compensator.design={design}", "--set", f"sitl.seed={seed}"]
                subprocess.run(
                    [*GCS, "simulate", str(MISSION), "--quiet", "--out", str(out), *sets],
                    check=True,
                    stdout=subprocess.DEVNULL,
                )
        separate = time.perf_counter() - t0
    med = {j: [statistics.median(x[k] for x in v) for k in (0, 1)] for j, v in times.items()}
    print(
        f"machine: {os.cpu_count()} CPUs, Python {sys.version.split()[0]}; medians of {args.repeat}"
    )
    print("| what | whole command | simulations alone |\n|---|---|---|")
    for jobs in (args.jobs, 1):
        print(
            f"| `gcs-ilc sweep` 4 designs x 20 seeds, `--jobs {jobs}` "
            f"| {med[jobs][0]:.2f} s | {med[jobs][1]:.2f} s |"
        )
    if not args.skip_separate:
        print(
            "| the same 80 as `gcs-ilc simulate` commands, one after another "
            f"| {separate:.2f} s | |"
        )
    j = args.jobs
    print(
        f"\none simulation, timed inside the process that runs it (median of 80): "
        f"{per_sim[j][0]:.1f} ms wall / {per_sim[j][1]:.1f} ms CPU in each of {j} workers, "
        f"{per_sim[1][0]:.1f} ms wall / {per_sim[1][1]:.1f} ms CPU alone"
    )
    load = os.getloadavg()
    print(f"load average (1, 5, 15 min) at the start: {load0[0]:.2f} {load0[1]:.2f} {load0[2]:.2f}")
    print(f"load average (1, 5, 15 min) at the end: {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")
    print(
        f"\nsimulations alone, --jobs {j} vs --jobs 1: {med[1][1] / med[j][1]:.2f}x faster; "
        f"whole command: {med[1][0] / med[j][0]:.2f}x"
        + (
            ""
            if args.skip_separate
            else f"; sweep --jobs {j} vs separate commands: {separate / med[j][0]:.1f}x"
        )
    )


if __name__ == "__main__":
    main()
