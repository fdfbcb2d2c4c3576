"""How late the PX4 companion player's setpoints leave, at normal and real-time priority.
Rerun: python benchmarks/companion_lateness.py [--samples N] [--trials T] [--rt-priority P ...]

`gcs-ilc onboard` runs as its own process between `sitl-mock --autopilot px4` (real time) and a
pymavlink ground station on loopback; each trial's record is fetched again after the trial and
each sample's lateness is its `ilc_k` stamp minus t0 + k * Ts (t0 = the `ilc_start` stamp; one
TIMESYNC offset per trial, so these are the companion's own delays). Load the machine first
(e.g. `python3 -c 'while 1: pass' &` once per core) to see what a busy computer does to it.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from gcs_ilc.onboard.protocol import encode_trial  # noqa: E402
from tests.onboard.companion_proc import CompanionProcess  # noqa: E402
from tests.onboard.test_companion_sitl import (  # noqa: E402
    COMPANION,
    as_args,
    hovering,
    is_named,
    named,
    wait_for,
)
from tests.sitl.client import Client, upload_mission  # noqa: E402
from tests.sitl.mockproc import start_mock  # noqa: E402


def lateness_ms(rt_priority: int, samples: int, trials: int) -> tuple[list[float], list[str]]:
    """Every sample's lateness (ms) over ``trials`` trials, and how each trial ended."""
    late, ends = [], []
    mock = start_mock("--autopilot", "px4", "--yaw-rate-limit-deg-s", "0", trace=False)
    comp = CompanionProcess(mock.port, "--rt-priority", str(rt_priority))
    c = Client(comp.port)
    try:
        hovering(c)
        for j in range(trials):
            tid = 100 + j
            items = encode_trial([10.0 + k for k in range(samples)], 0.1, tid)
            assert upload_mission(c, as_args(items), timeout_s=0.3, target=COMPANION) == 0
            c.mav.command_long_send(*COMPANION, 31010, 0, tid, 0, 0, 0, 0, 0, 0)
            wait_for(c, lambda m: is_named(m, "ilc_start"), 3.0, "ilc_start")
            end = wait_for(
                c, lambda m: is_named(m, "ilc_done", "ilc_stop"), samples * 0.1 + 5, "the end"
            )
            ends.append(end.name if end.name == "ilc_done" else f"ilc_stop {end.value:g}")
            c.drain(0.3)
            c.mav.command_long_send(*COMPANION, 31011, 0, tid, 0, 0, 0, 0, 0, 0)
            msgs = c.drain(1.0)
            (t0,) = {m.time_boot_ms for m in named(msgs, "ilc_start")}
            sent = {int(m.value): m.time_boot_ms for m in named(msgs, "ilc_k")}
            late += [sent[k] - (t0 + 100 * k) for k in sorted(sent)]
            time.sleep(0.5)
    finally:
        c.close()
        comp.cleanup()
        mock.cleanup()
    return late, ends


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=60)
    ap.add_argument("--trials", type=int, default=5)
    ap.add_argument("--rt-priority", type=int, nargs="+", default=[0, 10])
    args = ap.parse_args()
    load = os.getloadavg()[0]
    print(f"machine: {os.cpu_count()} cores, load {load:.1f} (1-min average) at the start")
    print("| --rt-priority | trials | how they ended | p50 ms | p99 ms | max ms |")
    print("|---|---|---|---|---|---|")
    for prio in args.rt_priority:
        late, ends = lateness_ms(prio, args.samples, args.trials)
        a = np.array(late, dtype=float)
        print(
            f"| {prio} | {args.trials} | {', '.join(ends)} | {np.percentile(a, 50):.0f} | "
            f"{np.percentile(a, 99):.0f} | {a.max():.0f} |",
            flush=True,
        )
    print(f"load {os.getloadavg()[0]:.1f} at the end")
    return 0


if __name__ == "__main__":
    sys.exit(main())
