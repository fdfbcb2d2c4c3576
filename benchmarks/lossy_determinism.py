"""Fly tests/data/short.yaml twice in lockstep through sitl-mock's --loss, beside a process
spinning on a core, and say whether the two run folders hold the same trial bytes and decisions.
Rerun: python benchmarks/lossy_determinism.py [--autopilot ideal|px4|ardupilot] [--loss P]
[--seed N] [--trials T] [--pairs K] [--stall N]

Each pair is two `sitl-mock --lockstep` processes flown one after the other by `gcs-ilc fly`
(pymavlink, stream transport; px4/ardupilot take off to 3 m first). Per flight: exit status,
wall seconds, packets the mock dropped each way; per pair: SAME, or which arrays of which
trials differ (DIFFER) and the decisions of the first trial that does.

``--stall N`` stands in for a loaded machine where there is none, and harder: the ground
station (this process) pauses at random points drawn from seed N (another draw for each
flight): its reader thread before 1 % of the messages it parses (up to 50 ms), the flying
thread before 0.5 % of its queue reads (up to 50 ms), and before half the trials (up to
1.5 s, between the rest and the trial). Lockstep makes wall time nothing but wall time, so
the pairs must still be the same.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import random
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from gcs_ilc.cli import main  # noqa: E402
from gcs_ilc.runs import DECISIONS  # noqa: E402
from tests.reliability.stalls import Stalls  # noqa: E402
from tests.sitl.mockproc import start_mock  # noqa: E402

SHORT = ROOT / "tests" / "data" / "short.yaml"
TAKEOFF = ["--set", "vehicle.start=takeoff", "--set", "vehicle.takeoff_altitude_m=3"]


def fly(out: Path, args) -> tuple[int, float, dict]:
    mock_args = ["--lockstep", "--mission", str(SHORT), "--loss", str(args.loss)]
    mock_args += ["--seed", str(args.seed), "--autopilot", args.autopilot]
    with start_mock(*mock_args, trace=False, ready_timeout_s=120) as mock:
        undo = args.stalls.install() if args.stalls is not None else None
        t0 = time.monotonic()
        rc = main(
            ["fly", str(SHORT), "--connect", mock.url_for_pymavlink, "--out", str(out)]
            + ["--quiet", "--trials", str(args.trials), "--set", "vehicle.lockstep=true"]
            + ["--set", "vehicle.transport=stream", "--set", "vehicle.trial_retries=6"]
            + (TAKEOFF if args.autopilot != "ideal" else [])
        )
        wall_s = time.monotonic() - t0
        if undo is not None:
            undo()
        stats = mock.stop() or {}
    return rc, wall_s, stats


def digest(out: Path) -> dict:
    d = {}
    for p in sorted((out / "trials").glob("*.npz")):
        with np.load(p) as z:
            d[p.name] = {k: hashlib.sha256(z[k].tobytes()).hexdigest() for k in z.files}
        j = json.loads(p.with_suffix(".json").read_text())
        d[p.name]["decisions"] = {k: j.get(k) for k in DECISIONS}
    return d


def main_() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--autopilot", default="ideal", choices=["ideal", "px4", "ardupilot"])
    ap.add_argument("--loss", type=float, default=0.05)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--trials", type=int, default=3)
    ap.add_argument("--pairs", type=int, default=1)
    ap.add_argument("--stall", type=int, default=None, help="pauses drawn from this seed")
    args = ap.parse_args()
    stall_seeds = random.Random(args.stall)
    same = 0
    for pair in range(args.pairs):
        busy = subprocess.Popen([sys.executable, "-c", "while True: pass"])
        try:
            tmp = Path(tempfile.mkdtemp(prefix="lossy-determinism-"))
            flights = []
            for name in ("a", "b"):
                args.stalls = None if args.stall is None else Stalls(stall_seeds.getrandbits(32))
                flights.append(fly(tmp / name, args))
                if args.stalls is not None:
                    print(f"pair {pair} {name}: paused {args.stalls.paused_s:.1f} s")
        finally:
            busy.kill()
            busy.wait()
        for rc, wall_s, st in flights:
            print(
                f"pair {pair}: exit {rc}, {wall_s:.1f} s, dropped "
                f"{st.get('tx_dropped_loss', 0)} to the ground and "
                f"{st.get('rx_dropped_loss', 0)} from it, "
                f"vehicle {st.get('vehicle_time_s', 0):.1f} s"
            )
        da, db = digest(tmp / "a"), digest(tmp / "b")
        if da == db and da:
            same += 1
            print(f"pair {pair}: SAME ({len(da)} trials)")
            continue
        print(f"pair {pair}: DIFFER")
        for name in sorted(set(da) | set(db)):
            a, b = da.get(name, {}), db.get(name, {})
            diff = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
            if diff:
                print(f"  {name}: {', '.join(diff)}")
    print(f"{same} of {args.pairs} pairs the same")
    return 0


if __name__ == "__main__":
    sys.exit(main_())
