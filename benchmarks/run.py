"""Run every benchmark behind BENCHMARKS.md and rewrite its tables.

    python benchmarks/run.py [--quick] [--only NAME ...] [--no-write]

Runs, each as its own process: update.py (one Algorithm 1 update, N = 10^3 ... 10^6),
learning.py (the finite-trial check, spectral radius and 2-norm, against LAPACK at N = 2000 and
timed to N = 10^5),
campaign.py (lockstep campaign throughput per personality, transport and backend),
realtime.py (stream jitter and alignment at 10 and 50 Hz), upload.py (600-sample upload at
0 / 10 % loss) and startup.py (--help, imports, time to the first trial). Each prints a
Markdown table; this script puts it, with the date, the machine and its load average, between
the ``<!-- bench:NAME -->`` and ``<!-- /bench:NAME -->`` markers of BENCHMARKS.md (--no-write:
print only). --quick passes --quick to each (smaller N, fewer cases and repeats: minutes, not
the better part of an hour). Wall times depend on the machine and on what else runs on it:
compare within one table.
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import re
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DOC = ROOT / "BENCHMARKS.md"
BENCHES = ("update", "learning", "campaign", "realtime", "upload", "startup")


def machine() -> str:
    import numpy
    import scipy

    cpu = "unknown CPU"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        mem_kb = int(Path("/proc/meminfo").read_text().split()[1])
        mem = f"{mem_kb / 2**20:.0f} GiB"
    except (OSError, ValueError, IndexError):
        mem = "? GiB"
    return (
        f"{cpu}, {os.cpu_count()} cores, {mem}, Python {platform.python_version()}, "
        f"numpy {numpy.__version__}, scipy {scipy.__version__}"
    )


def load() -> str:
    try:
        return "load average {:.1f} / {:.1f} / {:.1f} (1 / 5 / 15 min)".format(*os.getloadavg())
    except OSError:
        return "load average unknown"


def run_one(name: str, quick: bool, repeat: int | None = None) -> str:
    extra = (["--quick"] if quick else []) + ([] if repeat is None else ["--repeat", str(repeat)])
    cmd = [sys.executable, str(ROOT / "benchmarks" / f"{name}.py"), *extra]
    before = load()
    t0 = time.monotonic()
    done = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    took = time.monotonic() - t0
    if done.returncode != 0:
        raise SystemExit(f"{name}.py failed ({done.returncode}):\n{done.stderr[-2000:]}")
    stamp = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")
    head = (
        f"`python benchmarks/{' '.join([f'{name}.py', *extra])}`, {stamp}, "
        f"{took:.0f} s; {before} at the start, {load()} at the end."
    )
    return head + "\n\n" + done.stdout.strip()


def rewrite(text: str, name: str, body: str) -> str:
    begin, end = f"<!-- bench:{name} -->", f"<!-- /bench:{name} -->"
    pattern = re.compile(re.escape(begin) + ".*?" + re.escape(end), re.S)
    if not pattern.search(text):
        raise SystemExit(f"BENCHMARKS.md has no {begin} ... {end}")
    return pattern.sub(lambda m: f"{begin}\n{body}\n{end}", text)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument(
        "--only",
        action="append",
        choices=BENCHES,
        metavar="NAME",
        help=f"one of {', '.join(BENCHES)} (repeatable; default all)",
    )
    ap.add_argument("--repeat", type=int, help="passed to each script (default: theirs)")
    ap.add_argument("--no-write", action="store_true", help="print, leave BENCHMARKS.md alone")
    args = ap.parse_args(argv)
    print(f"machine: {machine()}", flush=True)
    for name in args.only or BENCHES:
        body = run_one(name, args.quick, args.repeat)
        print(f"\n## {name}\n\n{body}", flush=True)
        if not args.no_write:
            text = DOC.read_text()
            text = rewrite(text, "machine", f"Machine: {machine()}.")
            DOC.write_text(rewrite(text, name, body))
    return 0


if __name__ == "__main__":
    sys.exit(main())
