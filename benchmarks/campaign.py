"""Campaign throughput in lockstep over UDP, per personality, transport and backend.

    python benchmarks/campaign.py [--quick] [--repeat R] [--against CHECKOUT] [--case A,T,B]

Each case flies missions/default.yaml (14 trials of 25 s, 20 s rests) with ``gcs-ilc fly
--connect`` against a ``sitl-mock --lockstep`` this script starts itself (the same arguments as
fly's embedded mock: playback paced at 3000 steps/s for pymavlink, 1000 for MAVSDK), so that
it can read both processes' CPU time (``os.wait4``) and the mock's message counters
(``--stats-file``). px4 and ardupilot start landed (``vehicle.start: takeoff``, 3 m); PX4
takes only the stream transport (gcs-ilc refuses upload there).

Per case: wall time of the fly command, vehicle time (the mock's clock at the end, and the
trials' own 14 x 25 s), their ratio, the CPU time of gcs-ilc and of the mock, and the time
neither ran (wall - both CPUs: pacing, round trips and, on a shared machine, waiting for a
core). The codec floor: the messages both ways (mock counters) times the CPU pymavlink
takes to encode and decode that mix (timed in this process right after the case): what the
campaign would cost if nothing but the codec ran. The CPU of both processes is split into that
codec estimate, learning (14 updates at 251 samples, timed here), start-up (Python and the
imports of both processes, timed here) and the rest (the mock's vehicle, the link's
bookkeeping, telemetry log and run folder); "neither ran" is waiting: pacing, round trips and,
on a shared machine, queueing for a core. CPU times hold up on a busy machine far better than
wall times.

The trial time, per case, from the run folder (the trials' JSON files): the sum over the trials
of ``duration_s`` (each trial with the rest before it, as ``fly_one`` times it) and of
``link.wall_s`` (the trial's flight alone), each against the trials' own vehicle time (251
samples of 0.1 s each): what "x real time for the trial time" means beside the whole
command's wall time, which adds start-up, take-off and landing.

``--against CHECKOUT`` (another copy of the repository, e.g. ``git worktree add /tmp/old REV``)
flies every case there and here in turn, R times each (old, new, old, new, ...), both with this
Python, and prints the two tables and the medians new / old: an A/B in the same minutes, with
the frames per datagram the mock received and sent (its ``rx_datagrams`` / ``tx_datagrams``
counters against its messages).
"""

from __future__ import annotations

import argparse
import collections
import json
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
from benchmarks.mockproc import start_mock  # noqa: E402

MISSION = ROOT / "missions" / "default.yaml"
TRIAL_TIME_S = 14 * 25.0

CASES = [  # (autopilot, transport, backend)
    ("ideal", "upload", "pymavlink"),
    ("ideal", "stream", "pymavlink"),
    ("px4", "stream", "pymavlink"),
    ("ardupilot", "upload", "pymavlink"),
    ("ardupilot", "stream", "pymavlink"),
    ("ideal", "upload", "mavsdk"),
    ("ideal", "stream", "mavsdk"),
]
QUICK = CASES[:3]


#: Runs ``gcs-ilc ARGS`` (``python -c THREAD_CPU OUT ARGS``) and writes to OUT the CPU seconds
#: of each thread that ended (``time.thread_time()`` at the end of its ``run``), by name
#: and, as "prepared" and "end", the process's CPU (all threads) when the link's ``prepare``
#: (take-off, right before the campaign) began and at exit: what the lockstep steps (take-off,
#: rests, trials, landing, and the trials' run files) cost past start-up, the connection and
#: the run folder's creation
THREAD_CPU = """
import atexit, json, runpy, sys, threading, time
out, cpu, run = sys.argv[1], {}, threading.Thread.run
def timed(self):
    try:
        run(self)
    finally:
        cpu[self.name] = cpu.get(self.name, 0.0) + time.thread_time()
threading.Thread.run = timed
from gcs_ilc.link.pymavlink_link import PymavlinkLink
prepare = PymavlinkLink.prepare
def prepared(self, *args, **kwargs):
    cpu.setdefault("prepared", time.process_time())
    return prepare(self, *args, **kwargs)
PymavlinkLink.prepare = prepared
def end():
    cpu["end"] = time.process_time()
    open(out, "w").write(json.dumps(cpu))
atexit.register(end)
sys.argv = ["gcs-ilc", *sys.argv[2:]]
runpy.run_module("gcs_ilc.cli", run_name="__main__", alter_sys=True)
"""
STEP_S = 0.1  # the default mission's sample time: one lockstep step


def _cpu(ru) -> float:
    return ru.ru_utime + ru.ru_stime


def _start_mock_in(tree: Path, args) -> tuple[subprocess.Popen, int]:
    """``start_mock`` for another checkout: its sitl_mock (cwd and PYTHONPATH there)."""
    return start_mock(args, tree, _env_for(tree))


def _env_for(tree: Path) -> dict | None:
    """The environment that runs ``tree``'s packages (None: this checkout's, as installed)."""
    if tree == ROOT:
        return None
    return {**os.environ, "PYTHONPATH": str(tree)}


def fly_once(
    autopilot, transport, backend, tmp: Path, profile: Path | None = None, tree: Path = ROOT
) -> dict:
    stats_file = tmp / "stats.json"
    stats_file.unlink(missing_ok=True)
    rate = "3000" if backend == "pymavlink" else "1000"
    mission = tree / "missions" / "default.yaml"
    mock, port = _start_mock_in(
        tree,
        [
            "--lockstep",
            "--mission",
            mission,
            "--autopilot",
            autopilot,
            "--playback-rate-hz",
            rate,
            "--stats-file",
            stats_file,
        ],
    )
    url = f"udpout://127.0.0.1:{port}" if backend == "mavsdk" else f"udpout:127.0.0.1:{port}"
    out = tmp / f"run-{time.monotonic_ns()}"
    sets = [f"vehicle.transport={transport}", "vehicle.lockstep=true"]
    if autopilot != "ideal":
        sets += ["vehicle.start=takeoff", "vehicle.takeoff_altitude_m=3"]
    threads_file = tmp / "threads.json"
    threads_file.unlink(missing_ok=True)
    if profile:
        run = ["-m", "cProfile", "-o", str(profile), "-m", "gcs_ilc.cli"]
    else:  # each thread's CPU: the reader's is the link's receiving side
        run = ["-c", THREAD_CPU, str(threads_file)]
    cmd = [
        sys.executable,
        *run,
        "fly",
        str(mission),
        "--connect",
        url,
        "--backend",
        backend,
        "--out",
        str(out),
        "--quiet",
    ]
    for s in sets:
        cmd += ["--set", s]
    t0 = time.perf_counter()
    gcs = subprocess.Popen(
        cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, cwd=tree, env=_env_for(tree)
    )
    _, status, ru_gcs = os.wait4(gcs.pid, 0)
    wall = time.perf_counter() - t0
    err = gcs.stderr.read().decode(errors="replace")
    gcs.returncode = os.waitstatus_to_exitcode(status)
    mock.terminate()
    _, _, ru_mock = os.wait4(mock.pid, 0)
    mock.returncode = 0
    if gcs.returncode != 0:
        raise RuntimeError(
            f"{autopilot} {transport} {backend}: exit {gcs.returncode}: {err[-300:]}"
        )
    stats = json.loads(stats_file.read_text())
    threads = json.loads(threads_file.read_text()) if threads_file.exists() else {}
    trials = [json.loads(p.read_text()) for p in sorted((out / "trials").glob("*.json"))]
    return dict(
        wall=wall,
        gcs_cpu=_cpu(ru_gcs),
        reader_cpu=threads.get("gcs-ilc-_reader", math.nan),
        # from the link's prepare on (imports, design, connection, run folder done)
        stepping_cpu=threads.get("end", math.nan) - threads.get("prepared", math.nan),
        mock_cpu=_cpu(ru_mock),
        vehicle=float(stats["vehicle_time_s"]),
        tx=int(stats.get("tx_messages", 0)),
        rx=sum(v for k, v in stats.items() if k.startswith("rx_msg_")),
        rx_datagrams=int(stats.get("rx_datagrams", 0)),
        gcs_waits=ru_gcs.ru_nvcsw,  # voluntary context switches: each a wait that blocked
        mock_waits=ru_mock.ru_nvcsw,
        tx_datagrams=int(stats.get("tx_datagrams", 0)),
        mix=collections.Counter(
            {k[7:]: v for k, v in stats.items() if k.startswith(("tx_msg_", "rx_msg_"))}
        ),
        trials=len(trials),
        **trial_time(out),
    )


def trial_time(run: Path) -> dict:
    """What a user calls the trial time, from a run folder: the sum over its trials of
    ``duration_s`` (fly_one: the rest before the trial, then the trial; from the trial's JSON)
    and of ``link.wall_s`` (the trial's flight alone, ``fly_trial``), and the vehicle time
    the trials cover (their samples times the sample time)."""
    import numpy as np

    duration = flight = vehicle = 0.0
    for p in sorted((run / "trials").glob("*.json")):
        t = json.loads(p.read_text())
        duration += t.get("duration_s", math.nan)
        flight += t.get("link", {}).get("wall_s", math.nan)
        with np.load(p.with_suffix(".npz")) as z:
            vehicle += z["time_s"].size * STEP_S
    return dict(trials_duration=duration, trials_flight=flight, trials_vehicle=vehicle)


def codec_costs(names) -> dict:
    """CPU seconds to encode one message of each type with pymavlink and decode it again."""
    from pymavlink.dialects.v20 import common as mav

    enc = mav.MAVLink(None, srcSystem=1, srcComponent=1)
    dec = mav.MAVLink(None)
    out = {}
    for name in names:
        cls = getattr(mav, f"MAVLink_{name.lower()}_message", None)
        if cls is None:
            continue
        fields = [0] * len(cls.fieldnames)
        for i, (f, t) in enumerate(zip(cls.fieldnames, cls.fieldtypes, strict=True)):
            length = (
                cls.array_lengths[cls.ordered_fieldnames.index(f)]
                if f in cls.ordered_fieldnames
                else 0
            )
            if t == "char":
                fields[i] = b"x"
            elif length:
                fields[i] = [0] * length
        msg = cls(*fields)
        buf = msg.pack(enc)
        reps = 2000
        t0 = time.process_time()
        for _ in range(reps):
            buf = msg.pack(enc)
        t_enc = (time.process_time() - t0) / reps
        t0 = time.process_time()
        for _ in range(reps):
            dec.parse_buffer(buf)
        t_dec = (time.process_time() - t0) / reps
        out[name] = t_enc + t_dec
    return out


def cpu_of(cmd) -> float:
    """CPU seconds (user + system) of a command run to the end."""
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=ROOT)
    _, _, ru = os.wait4(proc.pid, 0)
    return _cpu(ru)


def startup_cpu() -> float:
    """CPU of starting both processes: Python and the imports a fly and a mock make."""
    gcs = "import gcs_ilc.cli, gcs_ilc.campaign, gcs_ilc.link.pymavlink_link, gcs_ilc.laws"
    return cpu_of([sys.executable, "-c", gcs]) + cpu_of(
        [sys.executable, "-c", "import sitl_mock.__main__"]
    )


def learning_cpu_per_trial() -> float:
    """CPU of one Algorithm 1 update at the default's 251 samples (design 4: an upper bound)."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import update

    from gcs_ilc.core import learning as lr

    law, _ = update.laws()
    e, cases = update.states(law, 251)
    t0 = time.process_time()
    for _ in range(50):
        for st in cases.values():
            lr.learn(law, st, e)
    return (time.process_time() - t0) / 150


def _row(case, runs) -> dict:
    keys = ("wall", "gcs_cpu", "reader_cpu", "stepping_cpu", "mock_cpu", "vehicle")
    keys += ("trials_duration", "trials_flight", "trials_vehicle")
    med = {k: statistics.median(r[k] for r in runs) for k in keys}
    last = runs[-1]
    # the codec timed right after the case, in the same conditions
    costs = codec_costs(sorted(last["mix"]))
    known = {k: v for k, v in last["mix"].items() if k in costs}
    codec_s = sum(costs[k] * v for k, v in known.items())
    return dict(
        case=case,
        **med,
        tx=last["tx"],
        rx=last["rx"],
        trials=last["trials"],
        codec_s=codec_s,
        codec_rate=sum(known.values()) / codec_s,
        runs=runs,
    )


def measure_against(cases, repeat, other: Path):
    """Each case flown in ``other`` and here in turn, ``repeat`` times each: (old, new) rows."""
    old_rows, new_rows = [], []
    with tempfile.TemporaryDirectory() as tmpdir:
        tmp = Path(tmpdir)
        for case in cases:
            old, new = [], []
            try:
                for _ in range(repeat):
                    old.append(fly_once(*case, tmp, tree=other))
                    new.append(fly_once(*case, tmp))
            except RuntimeError as exc:
                old_rows.append(dict(case=case, error=str(exc)))
                new_rows.append(dict(case=case, error=str(exc)))
                continue
            old_rows.append(_row(case, old))
            new_rows.append(_row(case, new))
    startup = startup_cpu()
    learn = learning_cpu_per_trial()
    for r in old_rows + new_rows:
        r["startup_cpu"], r["learn_cpu"] = startup, learn * r.get("trials", 0)
    return old_rows, new_rows


def _per_datagram(row) -> str:
    """Frames per datagram the mock received / sent (its counters, the case's last run)."""
    last = row["runs"][-1]
    if not last.get("rx_datagrams") or not last.get("tx_datagrams"):
        return "?"
    return f"{last['rx'] / last['rx_datagrams']:.2f} / {last['tx'] / last['tx_datagrams']:.2f}"


def _per_step(row, key) -> str:
    """Median CPU ``key`` of a row's runs per lockstep step (its vehicle time / STEP_S), ms."""
    return f"{1e3 * row[key] / (row['vehicle'] / STEP_S):.3f} ms"


def _waits(row) -> str:
    """Median voluntary context switches of gcs-ilc / the mock (``ru_nvcsw``, all threads):
    how often a thread blocked and had to be woken."""
    runs = row["runs"]
    g = statistics.median(r.get("gcs_waits", math.nan) for r in runs)
    m = statistics.median(r.get("mock_waits", math.nan) for r in runs)
    return f"{g:.0f} / {m:.0f}"


def ratios(old_rows, new_rows) -> str:
    """Medians new / old per case: wall, CPU of each process, both; and every run's numbers."""
    out = [
        "| autopilot, transport, backend | wall new / old | CPU gcs-ilc | its reader thread "
        "| gcs-ilc a step from prepare on, old ; new (new / old) | its reader a step, old ; new "
        "| CPU mock | CPU both | frames a datagram to / from the vehicle, old ; new "
        "| blocking waits gcs-ilc / mock, old ; new "
        "| runs: wall old / new (s) | runs: CPU both old / new (s) "
        "| trials' duration_s, old ; new (new / old) | trials' link.wall_s, old ; new |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for o, n in zip(old_rows, new_rows, strict=True):
        if "error" in o:
            continue
        both = [r["gcs_cpu"] + r["mock_cpu"] for r in o["runs"]]
        both_n = [r["gcs_cpu"] + r["mock_cpu"] for r in n["runs"]]
        walls = " / ".join(f"{r['wall']:.1f}" for r in o["runs"])
        walls_n = " / ".join(f"{r['wall']:.1f}" for r in n["runs"])
        out.append(
            f"| {', '.join(o['case'])} | {n['wall'] / o['wall']:.2f}x | "
            f"{n['gcs_cpu'] / o['gcs_cpu']:.2f}x | {n['reader_cpu'] / o['reader_cpu']:.2f}x | "
            f"{_per_step(o, 'stepping_cpu')} ; {_per_step(n, 'stepping_cpu')} "
            f"({n['stepping_cpu'] / o['stepping_cpu']:.2f}x) | "
            f"{_per_step(o, 'reader_cpu')} ; {_per_step(n, 'reader_cpu')} | "
            f"{n['mock_cpu'] / o['mock_cpu']:.2f}x | "
            f"{statistics.median(both_n) / statistics.median(both):.2f}x | "
            f"{_per_datagram(o)} ; {_per_datagram(n)} | {_waits(o)} ; {_waits(n)} | "
            f"{walls} ; {walls_n} | "
            f"{' / '.join(f'{c:.1f}' for c in both)} ; {' / '.join(f'{c:.1f}' for c in both_n)} | "
            f"{_s(o['trials_duration'])} ; {_s(n['trials_duration'])} "
            f"({n['trials_duration'] / o['trials_duration']:.2f}x) | "
            f"{_s(o['trials_flight'])} ; {_s(n['trials_flight'])} |"
        )
    return "\n".join(out)


def measure(cases, repeat):
    rows = []
    with tempfile.TemporaryDirectory() as tmpdir:
        tmp = Path(tmpdir)
        for case in cases:
            runs = []
            for _ in range(repeat):
                try:
                    runs.append(fly_once(*case, tmp))
                except RuntimeError as exc:
                    rows.append(dict(case=case, error=str(exc)))
                    break
            if not runs:
                continue
            rows.append(_row(case, runs))
    startup = startup_cpu()
    learn = learning_cpu_per_trial()
    for r in rows:
        r["startup_cpu"], r["learn_cpu"] = startup, learn * r.get("trials", 0)
    return rows


def _s(seconds):
    return f"{seconds:.2f} s" if seconds >= 0.1 else f"{seconds * 1e3:.0f} ms"


def table(rows) -> str:
    out = [
        "| autopilot, transport, backend | trials | wall | vehicle time | x real time "
        "(all / trials only) | CPU gcs-ilc + mock | gcs-ilc's reader thread | "
        "of which codec (floor) | learning | "
        "start-up | the rest | neither ran | messages to / from vehicle | wall / floor | "
        "the trials: sum of duration_s (rest + trial), x real time | "
        "sum of link.wall_s (the flights), x real time |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        name = ", ".join(r["case"])
        if "error" in r:
            out.append(f"| {name} | failed: {r['error'][:160]} |" + " |" * 14)
            continue
        cpu = r["gcs_cpu"] + r["mock_cpu"]
        idle = max(0.0, r["wall"] - cpu)
        rest = max(0.0, cpu - r["codec_s"] - r["learn_cpu"] - r["startup_cpu"])
        out.append(
            f"| {name} | {r['trials']} | {_s(r['wall'])} | {r['vehicle']:.0f} s | "
            f"{r['vehicle'] / r['wall']:.0f}x / {TRIAL_TIME_S / r['wall']:.0f}x | "
            f"{_s(r['gcs_cpu'])} + {_s(r['mock_cpu'])} | {_s(r['reader_cpu'])} | "
            f"{_s(r['codec_s'])} "
            f"({100 * r['codec_s'] / cpu:.0f} %, {r['codec_rate']:.0f} msg/s) | "
            f"{_s(r['learn_cpu'])} | {_s(r['startup_cpu'])} | {_s(rest)} | {_s(idle)} | "
            f"{r['rx']} / {r['tx']} | {r['wall'] / r['codec_s']:.1f}x | "
            f"{_s(r['trials_duration'])}, {r['trials_vehicle'] / r['trials_duration']:.0f}x | "
            f"{_s(r['trials_flight'])}, {r['trials_vehicle'] / r['trials_flight']:.0f}x |"
        )
    return "\n".join(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument(
        "--quick",
        action="store_true",
        help="ideal upload/stream and px4, once each (unless --repeat)",
    )
    ap.add_argument(
        "--repeat", type=int, help="runs per case (default 3; 1 with --quick unless --against)"
    )
    ap.add_argument("--against", type=Path, help="another checkout: fly both in turn (A/B)")
    ap.add_argument("--case", help="only this case, e.g. px4,stream,pymavlink")
    args = ap.parse_args(argv)
    cases = QUICK if args.quick else CASES
    # an A/B keeps 3 pairs by default, --quick or not (a single pair says little on a shared
    # machine); --quick alone flies each case once
    quick_once = args.quick and args.against is None
    repeat = args.repeat if args.repeat is not None else (1 if quick_once else 3)
    if args.case:
        cases = [tuple(args.case.split(","))]
    if args.against is not None:
        old, new = measure_against(cases, repeat, args.against.resolve())
        print(f"Old ({args.against}):\n\n{table(old)}\n\nNew ({ROOT}):\n\n{table(new)}\n")
        print(ratios(old, new))
        return 0
    print(table(measure(cases, repeat)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
