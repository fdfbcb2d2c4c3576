"""Start-up: ``gcs-ilc --help``, what it imports, and the time to the first trial.

    python benchmarks/startup.py [--quick] [--repeat R]

Wall times (medians of --repeat) of ``python -c pass`` (the floor), ``import gcs_ilc.cli``,
``gcs-ilc --help`` and ``gcs-ilc fly --help``; which heavy modules (numpy, scipy, yaml,
pymavlink, mavsdk, matplotlib) ``gcs-ilc --help`` imports (``python -X importtime``: none is
the goal, they are imported where a command needs them); and for ``gcs-ilc fly
missions/default.yaml`` (embedded mock, lockstep) the time from starting the command to the
first trial's ``flying`` event and to its end (``--events``), after which it is stopped
(SIGTERM).
"""

from __future__ import annotations

import argparse
import json
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
HEAVY = ("numpy", "scipy", "yaml", "pymavlink", "mavsdk", "matplotlib")
GCS = [sys.executable, "-m", "gcs_ilc.cli"]


def wall(cmd) -> float:
    t = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=ROOT)
    return time.perf_counter() - t


def heavy_imports(args) -> list[str]:
    done = subprocess.run(
        [sys.executable, "-X", "importtime", *args], capture_output=True, text=True, cwd=ROOT
    )
    names = {line.rsplit("|", 1)[-1].strip() for line in done.stderr.splitlines() if "|" in line}
    return sorted(n for n in names if n in HEAVY)


def first_trial(tmp: Path) -> tuple[float, float]:
    events = tmp / f"events-{time.monotonic_ns()}.jsonl"
    t0 = time.perf_counter()
    proc = subprocess.Popen(
        GCS
        + [
            "fly",
            str(ROOT / "missions" / "default.yaml"),
            "--out",
            str(tmp / f"run-{time.monotonic_ns()}"),
            "--quiet",
            "--events",
            str(events),
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        cwd=ROOT,
    )
    flying = ended = None
    try:
        while ended is None and proc.poll() is None and time.perf_counter() - t0 < 300:
            time.sleep(0.005)
            if not events.exists():
                continue
            for line in events.read_text().splitlines():
                try:
                    e = json.loads(line)
                except ValueError:
                    continue
                if flying is None and e.get("event") == "phase" and e.get("phase") == "flying":
                    flying = time.perf_counter() - t0
                if e.get("event") == "trial":
                    ended = time.perf_counter() - t0
                    break
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
        proc.wait()
    return flying, ended


def measure(repeat: int):
    rows = []
    for name, cmd in (
        ("`python -c pass` (the floor)", [sys.executable, "-c", "pass"]),
        ("`python -c 'import gcs_ilc.cli'`", [sys.executable, "-c", "import gcs_ilc.cli"]),
        ("`gcs-ilc --help`", GCS + ["--help"]),
        ("`gcs-ilc fly --help`", GCS + ["fly", "--help"]),
    ):
        rows.append((name, statistics.median(wall(cmd) for _ in range(repeat))))
    heavy = heavy_imports(["-m", "gcs_ilc.cli", "--help"])
    with tempfile.TemporaryDirectory() as tmpdir:
        runs = [first_trial(Path(tmpdir)) for _ in range(max(1, repeat // 3))]
    fly = [r for r in runs if r[1] is not None]
    return rows, heavy, fly


def table(result) -> str:
    rows, heavy, fly = result
    floor = rows[0][1]
    out = ["| what | median wall time | minus the floor |", "|---|---|---|"]
    for name, t in rows:
        out.append(f"| {name} | {t * 1e3:.0f} ms | {(t - floor) * 1e3:.0f} ms |")
    if fly:
        f1 = statistics.median(r[0] for r in fly)
        f2 = statistics.median(r[1] for r in fly)
        out.append(
            f"| `gcs-ilc fly missions/default.yaml`: start to trial 0 flying "
            f"| {f1 * 1e3:.0f} ms | |"
        )
        out.append(f"| the same: start to trial 0 done | {f2 * 1e3:.0f} ms | |")
    out.append("")
    out.append(
        "Heavy modules `gcs-ilc --help` imports: " + (", ".join(heavy) if heavy else "none") + "."
    )
    return "\n".join(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="3 repeats, one fly")
    ap.add_argument("--repeat", type=int, default=9)
    args = ap.parse_args(argv)
    print(table(measure(3 if args.quick else args.repeat)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
