"""Benchmarks behind BENCHMARKS.md. Rerun: python benchmarks/run.py [--repeat N]

Measures wall time of whole commands (the README's first command's campaign, simulate,
check) and of the core's hot operations, and the simulated flight time a fly campaign covers.
Times are medians over --repeat runs on whatever machine runs it; compare ratios within one run.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from gcs_ilc.core import design as dz  # noqa: E402
from gcs_ilc.core.filters import TransferFunction  # noqa: E402
from gcs_ilc.runs import RunFolder  # noqa: E402

DEFAULT = ROOT / "missions" / "default.yaml"
GCS = [sys.executable, "-m", "gcs_ilc.cli"]


def wall(cmd) -> float:
    t = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - t


def median_of(fn, repeat):
    return statistics.median(fn() for _ in range(repeat))


def flight_time_s(run_dir: Path) -> float:
    """Simulated (vehicle-clock) time the campaign covered: from the first trial's first sample
    to the last trial's last, by the vehicle's own time_boot_ms."""
    trials = RunFolder.open(run_dir).trials()
    return (trials[-1].vehicle_time_ms[-1] - trials[0].vehicle_time_ms[0]) / 1000.0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=3)
    repeat = ap.parse_args().repeat
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        counter = iter(range(10**6))

        def fly(backend="pymavlink", transport="upload", autopilot="ideal"):
            out = Path(tmp) / f"fly{next(counter)}"
            w = wall(
                GCS
                + [
                    "fly",
                    str(DEFAULT),
                    "--out",
                    str(out),
                    "--quiet",
                    "--backend",
                    backend,
                    "--set",
                    f"vehicle.transport={transport}",
                    "--set",
                    f"sitl.autopilot={autopilot}",
                ]
            )
            fly.last = out
            return w

        for backend, transport, autopilot in (
            ("pymavlink", "stream", "px4"),  # the default mission as shipped
            ("mavsdk", "stream", "px4"),
            ("pymavlink", "upload", "ideal"),
            ("pymavlink", "stream", "ideal"),
            ("mavsdk", "upload", "ideal"),
            ("mavsdk", "stream", "ideal"),
        ):
            w = median_of(lambda b=backend, t=transport, a=autopilot: fly(b, t, a), repeat)
            rows.append(
                (
                    f"`gcs-ilc fly` default mission, {autopilot}, {backend} {transport}, "
                    f"lockstep (14 trials, {flight_time_s(fly.last):.0f} s of vehicle time)",
                    w,
                )
            )

        def simulate():
            return wall(
                GCS
                + [
                    "simulate",
                    str(DEFAULT),
                    "--out",
                    str(Path(tmp) / f"sim{next(counter)}"),
                    "--quiet",
                ]
            )

        rows.append(("`gcs-ilc simulate` default mission (14 trials)", median_of(simulate, repeat)))
        rows.append(
            (
                "`gcs-ilc check` default mission",
                median_of(lambda: wall(GCS + ["check", str(DEFAULT)]), repeat),
            )
        )
        rows.append(
            (
                "python start-up + `import gcs_ilc.cli` (baseline of the above)",
                median_of(lambda: wall([sys.executable, "-c", "import gcs_ilc.cli"]), repeat),
            )
        )

    P = TransferFunction([0, 0.01241], [0.9829, -1.775, 0.8041])
    Q = dz.butterworth_q(0.6, 2, 0.1, zero_phase=True)
    L = dz.inverse_l(P)
    delta4 = dz.compensator(P, Q, L, *dz.TABLE1[4])
    for n in (251, 3000):
        x = np.random.default_rng(0).normal(size=n)

        def apply(x=x):
            t = time.perf_counter()
            for _ in range(100):
                delta4.apply(x)
            return (time.perf_counter() - t) / 100

        rows.append(
            (f"apply Δ of design 4 (zero-phase Q) to a {n}-sample trial", median_of(apply, repeat))
        )

        def finite(n=n):
            t = time.perf_counter()
            dz.finite_trial_check(P, Q, L, n)
            return time.perf_counter() - t

        rows.append(
            (
                f"finite-trial check (lifted N x N map, eigenvalues), N = {n}",
                median_of(finite, 1 if n > 1000 else repeat),
            )
        )

    print(
        f"machine: {platform.machine()}, {os.cpu_count()} cores, "
        f"Python {platform.python_version()}, "
        f"numpy {np.__version__}; median of {repeat}"
    )
    print("| what | wall time |\n|---|---|")
    for what, seconds in rows:
        shown = f"{seconds * 1e3:.2f} ms" if seconds < 1 else f"{seconds:.2f} s"
        print(f"| {what} | {shown} |")


if __name__ == "__main__":
    main()
