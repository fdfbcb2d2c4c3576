"""Start-up: ``gcs-ilc --help``, what it imports, and the time to the first trial.

    python benchmarks/startup.py [--quick] [--repeat R] [--fly-repeat F] [--compare DIR]

Wall and CPU times (medians of --repeat) of ``python -c pass`` (the floor), ``import
gcs_ilc.cli``, ``gcs-ilc --help`` and ``gcs-ilc fly --help``; which heavy modules (numpy,
scipy, yaml, pymavlink, mavsdk, matplotlib) ``gcs-ilc --help`` imports (``python -X
importtime``: none is the goal, they are imported where a command needs them); and for ``gcs-ilc fly
missions/default.yaml`` (embedded mock, lockstep) the time from starting the command to the
first trial's ``flying`` event and to its end (``--events``), after which it is stopped
(SIGTERM), with the CPU time of the command up to its end (gcs-ilc and the mock it waited for).
``--compare DIR`` runs the commands and flies the gcs_ilc of another checkout DIR too (say, the
code before a change: ``git worktree add DIR COMMIT``), alternating run by run with this one.

``--whole N`` runs the whole README command ``gcs-ilc fly missions/default.yaml --out DIR`` (14
trials, the embedded mock) N times per checkout instead, alternated, and gives the time from the
start of the command to its first line (``status: connecting``), to ``connected:``, to trial
0's line, to the ``done:`` line and to the exit of the process (the mock's included: gcs-ilc
waits for it). Each checkout runs with ``PYTHONPATH`` on it, so that the embedded ``sitl-mock``
(the environment's console script) is that checkout's too. ``--stub-t-quantile`` stands in for
``core.learning._t_over_z`` without scipy.stats (the values it returns for the default
mission's two calls), to time the command as it will be once that import is gone.
"""

from __future__ import annotations

import argparse
import json
import os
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


def wall(cmd, root: Path = ROOT) -> tuple[float, float]:
    """(wall, CPU) seconds of ``cmd`` run in ``root``: the CPU (user + system, wait4) moves
    less than the wall with other jobs on the machine."""
    t = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=root)
    _, status, usage = os.wait4(proc.pid, 0)
    took = time.perf_counter() - t
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode != 0:
        raise subprocess.CalledProcessError(proc.returncode, cmd)
    return took, usage.ru_utime + usage.ru_stime


def heavy_imports(args) -> list[str]:
    done = subprocess.run(
        [sys.executable, "-X", "importtime", *args], capture_output=True, text=True, cwd=ROOT
    )
    names = {line.rsplit("|", 1)[-1].strip() for line in done.stderr.splitlines() if "|" in line}
    return sorted(n for n in names if n in HEAVY)


def first_trial(tmp: Path, root: Path = ROOT) -> tuple[float, float, float]:
    events = tmp / f"events-{time.monotonic_ns()}.jsonl"
    t0 = time.perf_counter()
    proc = subprocess.Popen(
        GCS
        + [
            "fly",
            str(root / "missions" / "default.yaml"),
            "--out",
            str(tmp / f"run-{time.monotonic_ns()}"),
            "--quiet",
            "--events",
            str(events),
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        cwd=root,  # python -m: that checkout's gcs_ilc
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
        _, status, usage = os.wait4(proc.pid, 0)  # wait4: the CPU time too
        proc.returncode = os.waitstatus_to_exitcode(status)
    return flying, ended, usage.ru_utime + usage.ru_stime


#: ``--stub-t-quantile``: _t_over_z's values for the default mission (scipy 1.17), set on
#: gcs_ilc.core.learning as it is imported, so scipy.stats is never imported
_STUB_T = """
import importlib.machinery, sys
_T = {(3.0, 1): 78.6004993201561, (3.0, 2): 6.402248070502864}
class _Stub:
    def find_spec(self, name, path=None, target=None):
        if name != "gcs_ilc.core.learning":
            return None
        spec = importlib.machinery.PathFinder.find_spec(name, path)
        run = spec.loader.exec_module
        def exec_module(module):
            run(module)
            module._t_over_z = lambda z, dof: _T[(z, dof)]
        spec.loader.exec_module = exec_module
        return spec
sys.meta_path.insert(0, _Stub())
"""

#: (mark, the start of its line) for ``--whole``
WHOLE_MARKS = (
    ("first line", "status: connecting"),
    ("connected", "connected:"),
    ("trial 0", "trial   0 "),
    ("done", "done:"),
)


def whole_command(tmp: Path, root: Path, stub: bool) -> dict[str, float]:
    """Seconds from the start of ``gcs-ilc fly missions/default.yaml --out DIR`` in ``root`` to
    each of WHOLE_MARKS (stdout and stderr, as the lines come) and to its exit; "final" is
    the final |e| it printed."""
    code = (
        _STUB_T if stub else ""
    ) + "import sys\nfrom gcs_ilc.cli import main\nsys.exit(main())\n"
    out = tmp / f"run-{time.monotonic_ns()}"
    env = {**os.environ, "PYTHONPATH": str(root)}
    cmd = [sys.executable, "-c", code, "fly", "missions/default.yaml", "--out", str(out)]
    marks: dict = {}
    t0 = time.perf_counter()
    proc = subprocess.Popen(
        cmd, cwd=root, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )
    for line in proc.stdout:
        now = time.perf_counter() - t0
        for name, start in WHOLE_MARKS:
            if name not in marks and line.startswith(start):
                marks[name] = now
        if line.startswith("done:"):
            marks["final"] = line.split("final |e| = ")[1].split()[0]
    proc.wait()
    marks["exit"] = time.perf_counter() - t0
    proc.stdout.close()
    if proc.returncode != 0:
        raise subprocess.CalledProcessError(proc.returncode, cmd)
    return marks


def whole_table(n: int, compare: Path | None, stub: bool) -> str:
    trees = ([("before", compare)] if compare else []) + [("this tree", ROOT)]
    runs: dict[str, list] = {name: [] for name, _ in trees}
    loads = [os.getloadavg()[0]]
    with tempfile.TemporaryDirectory() as tmpdir:
        for _ in range(n):
            for name, root in trees:  # alternated: the same load for both
                runs[name].append(whole_command(Path(tmpdir), root, stub))
                loads.append(os.getloadavg()[0])
    names = [m for m, _ in WHOLE_MARKS] + ["exit"]
    out = [
        "| checkout (runs) | " + " | ".join(names) + " | done to exit | final |e| |",
        "|---" * (len(names) + 3) + "|",
    ]
    for name, rs in runs.items():
        med = {m: statistics.median(r[m] for r in rs) for m in names}
        finals = sorted({r["final"] for r in rs})
        out.append(
            f"| {name} ({len(rs)}) | "
            + " | ".join(f"{med[m]:.3f} s" for m in names)
            + f" | {med['exit'] - med['done']:.3f} s | {', '.join(finals)} |"
        )
    out.append("")
    out.append(
        f"Medians; 1-min load {min(loads):.1f}-{max(loads):.1f} over the runs"
        + ("; core.learning's Student quantile stubbed (no scipy.stats)." if stub else ".")
    )
    return "\n".join(out)


def measure(repeat: int, fly_repeat: int | None = None, compare: Path | None = None):
    trees = ([("before", compare)] if compare else []) + [("", ROOT)]
    rows = []
    for name, cmd in (
        ("`python -c pass` (the floor)", [sys.executable, "-c", "pass"]),
        ("`python -c 'import gcs_ilc.cli'`", [sys.executable, "-c", "import gcs_ilc.cli"]),
        ("`gcs-ilc --help`", GCS + ["--help"]),
        ("`gcs-ilc fly --help`", GCS + ["fly", "--help"]),
    ):
        times: dict[str, list[tuple[float, float]]] = {tree: [] for tree, _ in trees}
        for _ in range(repeat):
            for tree, root in trees:  # alternated, each in its checkout (python -m, -c: cwd)
                times[tree].append(wall(cmd, root))
        for tree, _ in trees:
            which = f" ({tree})" if tree and not name.startswith("`python -c pass") else ""
            if which or tree == "":
                walls, cpus = zip(*times[tree], strict=True)
                rows.append((name + which, statistics.median(walls), statistics.median(cpus)))
    heavy = heavy_imports(["-m", "gcs_ilc.cli", "--help"])
    runs: dict[str, list] = {name: [] for name, _ in trees}
    with tempfile.TemporaryDirectory() as tmpdir:
        for _ in range(fly_repeat or max(1, repeat // 3)):
            for name, root in trees:  # alternated: the same load for both
                runs[name].append(first_trial(Path(tmpdir), root))
    fly = {name: [r for r in rs if r[1] is not None] for name, rs in runs.items()}
    return rows, heavy, fly


def table(result) -> str:
    rows, heavy, fly = result
    floor, floor_cpu = rows[0][1], rows[0][2]
    out = [
        "| what | median wall time | minus the floor | median CPU | minus the floor's |",
        "|---|---|---|---|---|",
    ]
    for name, t, cpu in rows:
        out.append(
            f"| {name} | {t * 1e3:.0f} ms | {(t - floor) * 1e3:.0f} ms "
            f"| {cpu * 1e3:.0f} ms | {(cpu - floor_cpu) * 1e3:.0f} ms |"
        )
    for tree, runs in fly.items():
        if not runs:
            continue
        f1, f2, cpu = (statistics.median(r[i] for r in runs) for i in range(3))
        which = f" ({tree}, {len(runs)} runs)" if tree else f" ({len(runs)} runs)"
        out.append(
            f"| `gcs-ilc fly missions/default.yaml`{which}: start to trial 0 flying "
            f"| {f1 * 1e3:.0f} ms | | | |"
        )
        out.append(f"| the same: start to trial 0 done | {f2 * 1e3:.0f} ms | | | |")
        out.append(f"| the same: to the stop after trial 0 (mock included) | | | {cpu:.2f} s | |")
    out.append("")
    out.append(
        "Heavy modules `gcs-ilc --help` imports: " + (", ".join(heavy) if heavy else "none") + "."
    )
    return "\n".join(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="3 repeats, one fly")
    ap.add_argument("--repeat", type=int, default=9)
    ap.add_argument("--fly-repeat", type=int, help="fly runs (default: repeat // 3)")
    ap.add_argument("--compare", type=Path, metavar="DIR", help="another checkout, alternated")
    ap.add_argument("--whole", type=int, metavar="N", help="N runs of the whole README command")
    ap.add_argument(
        "--stub-t-quantile", action="store_true", help="--whole without scipy.stats (see above)"
    )
    args = ap.parse_args(argv)
    if args.whole:
        print(whole_table(args.whole, args.compare, args.stub_t_quantile))
        return 0
    repeat = 3 if args.quick else args.repeat
    print(table(measure(repeat, args.fly_repeat, args.compare)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
