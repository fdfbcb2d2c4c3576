"""Soak: N lockstep trials in one campaign, and whether memory or per-trial time grows.

    nice -n 10 python benchmarks/soak.py [--trials 1000] [--backend pymavlink|mavsdk]
        [--mission M] [--set key=value ...] [--mock-arg=ARG ...] [--interval-s 0.2] [--keep DIR]
    nice -n 10 python benchmarks/soak.py --twice --trials 50 [--set vehicle.transport=stream]
    nice -n 10 python benchmarks/soak.py --trials 400 --env MALLOC_ARENA_MAX=2 --tracemalloc F
        --trace-frames 0
    nice -n 10 python benchmarks/soak.py --trials 250 --tracemalloc F --trace-frames 0
        --per-trial-samples [--no-caches] [--mock-trace M --mock-history 3000]
        [--probe-whole-events] [--fit-from 500]

One ``gcs-ilc fly MISSION --connect ... --trials N`` against a ``sitl-mock --lockstep`` this
script starts itself on 127.0.0.1 (benchmarks/mockproc.py; the arguments campaign.py uses).
While it flies, /proc is sampled every ``--interval-s``: the resident memory (VmRSS) of gcs-ilc
and of the mock, gcs-ilc's open file descriptors and threads, and both processes' CPU time.
Each ``trial`` event of ``--events`` closes a trial; per trial the script keeps the wall time
since the previous one, both CPU times spent in it, the largest RSS sampled in it, and the bytes
its own files and the rewritten top-level files (state.npz, run.json) take in the run folder.

Printed and stored in benchmarks/results/soak-BACKEND.json: per-decile medians and the
Theil-Sen slopes (robust to the load spikes of a shared machine) per 100 trials, fitted after
the first decile (imports and first allocations done), with a verdict against the thresholds
below. The default mission is tests/data/short.yaml (61 samples of 0.1 s, 200 rest samples),
flown with ``ilc.compensator=none`` so that the law does not gain a Δ term per convergence
(which is learning, not a leak); upload transport as written in the mission.

``--twice`` is the determinism half of the soak: the campaign flown twice in lockstep with a
busy loop on the other core, samples (every array of every trial) compared byte for byte,
decisions for equality (results: benchmarks/results/soak-twice-BACKEND.json).

``--tracemalloc FILE`` separates Python's heap from the rest of gcs-ilc's memory: gcs-ilc runs
under :data:`TRACED_CHILD`, which every ``TRACE_EVERY_S`` appends to FILE (JSON lines) the
memory Python's allocators hold for live objects (``tracemalloc.get_traced_memory``), what
glibc's malloc has handed out in all (``mallinfo2().uordblks``: Python's large blocks, numpy's
arrays and every C/C++ library's, libcmavsdk's included) and VmRSS, split into RssAnon (heap,
stacks) and RssFile (pages of the program and its libraries read in); and at the end the
allocation sites (file:line, ``--trace-frames``) whose live size grew most since the first snapshot.
Tracing starts when the first trial has ended (traced, the import of pymavlink's dialect
module, one huge code object, took minutes: every allocation looks up its line), the first
snapshot when ``TRACE_FIRST_TRIALS`` trials have ended. Python-heap
flat while malloc's in-use bytes grow: the growth is in a native library, not in gcs-ilc's
objects. With ``--trace-frames 0`` the samples also count the objects CPython keeps in its free
lists (tuples of 1-20 items, floats, lists, dicts: ``sys._debugmallocstats``), which a full
collection empties and which are bounded (2000 tuples of each size at most).

``--per-trial-samples`` (with ``--tracemalloc``) samples once per trial instead, when it is
committed and after a full collection (garbage and free lists gone, the same point of every
trial), with the bytes of the learning state's per-trial history (``history_bytes``: its error
norms, convergence flags and law-term counts, which ``resume`` needs: about 50 B a trial, by
design). ``--no-caches`` removes the two bounded caches that fill during a soak and that
malloc counts as in use: numpy's small-buffer cache (filled before the flight: 7 buffers of
each size below 1 KiB, 3.6 MB) and glibc's tcache (off: ``GLIBC_TUNABLES``); what malloc's
bytes in use still gain per trial is then live memory. ``--mock-trace FILE`` samples the mock
the same way every ``MOCK_TRACE_EVERY_STEPS`` vehicle steps, ``--mock-history N`` bounding its
step history to N steps so that it fills early.

The probe counts the trials in the events file by reading on from where it stopped
(:class:`TrialCount`); ``--probe-whole-events`` reads the whole file at every sample, as it did
before 2026-12-18, which grew gcs-ilc's heap by the file's growth (BENCHMARKS.md "## Soak").
``--fit-from TRIAL`` fits every slope from that trial on.

``--env KEY=VALUE`` sets gcs-ilc's environment, e.g. ``MALLOC_ARENA_MAX=2`` (glibc malloc's
per-thread arenas limited to two).
"""

from __future__ import annotations

import argparse
import inspect
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
from benchmarks.mockproc import MODULE, start_mock  # noqa: E402
from gcs_ilc.runs import DECISIONS  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results"
MISSION = ROOT / "tests" / "data" / "short.yaml"
CLK_TCK = os.sysconf("SC_CLK_TCK")
#: Verdict: no growth when, fitted over trials past the first decile, gcs-ilc's RSS grows by less
#: than this per 100 trials (0.5 MiB over 1000 trials: below any list kept per trial of even
#: one float array of 61 samples, 0.5 kB) ...
RSS_KB_PER_100_MAX = 50.0
#: ... and its CPU time and the wall time per trial grow by less than this fraction of their
#: median per 100 trials (10 % over 1000 trials)
TIME_FRAC_PER_100_MAX = 0.01
TRACE_EVERY_S, TRACE_FIRST_TRIALS = 2.0, 20
#: ``--no-caches``: glibc's per-thread cache of freed small chunks off (mallinfo2 counts the
#: chunks it holds as in use; it fills towards 7 of each of its 64 sizes per thread)
NO_TCACHE = "glibc.malloc.tcache_count=0"


class TrialCount:
    """The trial events in gcs-ilc's events file so far (``counter()``), as
    :data:`TRACED_CHILD` counts them inside gcs-ilc's process: each call reads on from where
    the last one stopped (to its last full line), what the file gained, under 2 kB a trial.
    ``whole``: the whole file at every call, as the probe did before 2026-12-18: one buffer the
    file's size, 1.32 kB larger a trial, which malloc placed in its main heap (its mmap
    threshold near 2.4 MB since the import of pymavlink's dialect) and grew it with the file
    (BENCHMARKS.md "## Soak");
    ``last_read`` is then that buffer's (address, size)."""

    TRIAL = b'"event": "trial"'

    def __init__(self, path, whole: bool = False):
        import threading

        self.path, self.whole, self.lock = path, whole, threading.Lock()
        self.pos = self.n = 0
        self.last_read = None

    def __call__(self) -> int:
        with self.lock:
            try:
                with open(self.path, "rb") as f:
                    f.seek(0 if self.whole else self.pos)
                    chunk = f.read()
            except OSError:
                return self.n
            if self.whole:
                self.last_read = (id(chunk), len(chunk))
                return chunk.count(self.TRIAL)
            done = chunk.rfind(b"\n") + 1
            self.pos += done
            self.n += chunk.count(self.TRIAL, 0, done)
            return self.n


#: what both traced children (gcs-ilc's and the mock's) sample: glibc malloc's bytes in use,
#: free in its arenas and mmapped (``mallinfo2``), VmRSS split into RssAnon and RssFile; and
#: ``line(out, **kw)``, one JSON line appended to ``out``
PROBE = r"""
import ctypes, json
class MI(ctypes.Structure):
    _fields_ = [(n, ctypes.c_size_t) for n in ("arena", "ordblks", "smblks", "hblks", "hblkhd",
                "usmblks", "fsmblks", "uordblks", "fordblks", "keepcost")]
libc = ctypes.CDLL("libc.so.6")
libc.mallinfo2.restype = MI
def status_kb():
    keys = {"VmRSS": "rss_kb", "RssAnon": "rss_anon_kb", "RssFile": "rss_file_kb"}
    return {keys[k]: int(v.split()[0]) for k, _, v in
            (row.partition(":") for row in open("/proc/self/status")) if k in keys}
def malloc_kw():
    mi = libc.mallinfo2()
    return dict(malloc_in_use=mi.uordblks, malloc_free=mi.fordblks, mmapped=mi.hblkhd)
def line(out, **kw):
    with open(out, "a") as f:
        f.write(json.dumps(kw) + "\n")
import collections, gc as _gc, sys as _sys
_SIZED = (dict, list, set, collections.deque, bytearray)
_first_sizes = {}
def cache_sizes(prefixes, classes):
    # what a soak could fill: every functools cache of the modules under ``prefixes``
    # (module level and class level: its currsize, and its maxsize once), the length of every
    # module- and class-level container there whose length changed since the first call, and
    # of every container attribute of the live instances of ``classes`` (found by the
    # collector's list), keyed "module.name", "module.Class.name", "Class.attr"
    caches, grown, held = {}, {}, {}
    for name, mod in list(_sys.modules.items()):
        if not name.startswith(prefixes) or mod is None:
            continue
        spaces = [(name, vars(mod))]
        spaces += [(f"{name}.{k}", vars(v)) for k, v in list(vars(mod).items())
                   if isinstance(v, type) and v.__module__ == name]
        for where, space in spaces:
            for k, v in list(space.items()):
                key = f"{where}.{k}"
                if hasattr(v, "cache_info"):
                    ci = v.cache_info()
                    caches[key] = ci.currsize
                    if key not in _first_sizes:
                        _first_sizes[key] = ci.maxsize
                        grown[key + ".maxsize"] = ci.maxsize
                elif type(v) in _SIZED or isinstance(v, (dict, collections.deque)):
                    n = len(v)
                    if _first_sizes.setdefault(key, n) != n:
                        grown[key] = n
    for o in _gc.get_objects():
        if isinstance(o, classes):
            for k, v in list(vars(o).items()):
                if isinstance(v, _SIZED):
                    key = f"{type(o).__name__}.{k}"
                    held[key] = max(held.get(key, 0), len(v))
    return dict(caches=caches, grown=grown, held=held)
"""
#: ``python -c TRACED_CHILD OUT FIRST_TRIALS EVERY_S FRAMES TRIM fly ... --events FILE``:
#: gcs-ilc under tracemalloc, started once FILE has a trial
TRACED_CHILD = (
    PROBE
    + inspect.getsource(TrialCount)
    + r"""
import atexit, gc, json, runpy, sys, threading, time, tracemalloc
from collections import Counter
out, first_trials, every_s, frames = sys.argv[1], int(sys.argv[2]), float(sys.argv[3]), int(
    sys.argv[4])
trim, collect = "t" in sys.argv[5], "c" in sys.argv[5]
per_trial, prefill = "p" in sys.argv[5], "n" in sys.argv[5]
whole, sizes = "w" in sys.argv[5], "s" in sys.argv[5]
sys.argv = ["gcs-ilc", *sys.argv[6:]]
events = sys.argv[sys.argv.index("--events") + 1]
trials = TrialCount(events, whole)
t0, first = time.monotonic(), []
def maps_kb():
    # the writable private anonymous mappings (malloc's heaps, pymalloc's arenas, stacks):
    # their size (address space committed) against their resident pages
    out, cur = dict(heap_size_kb=0, heap_rss_kb=0, anon_rw_size_kb=0, anon_rw_rss_kb=0), None
    for row in open("/proc/self/smaps"):
        head = row.split()
        if "-" in head[0] and len(head) >= 5:  # a mapping's first line
            path = head[5] if len(head) > 5 else ""
            if path == "[heap]" and trials.last_read:  # the whole-file read's buffer
                lo, hi = (int(a, 16) for a in head[0].split("-"))
                address, size = trials.last_read
                out["events_read_kb"] = size // 1024
                out["events_read_in_heap"] = lo <= address < hi
            cur = "heap" if path == "[heap]" else (
                "anon_rw" if head[1].startswith("rw") and head[1][3] == "p" and not path else None)
        elif cur and head[0] in ("Size:", "Rss:"):
            out[f"{cur}_{head[0][:-1].lower()}_kb"] += int(head[1])
    return out
def arenas():
    import os, tempfile
    with tempfile.TemporaryFile("w+") as f:  # sys._debugmallocstats writes to fd 2
        sys.stderr.flush()
        keep = os.dup(2)
        os.dup2(f.fileno(), 2)
        try:
            sys._debugmallocstats()
        finally:
            os.dup2(keep, 2)
            os.close(keep)
        f.seek(0)
        text = f.read()
    out = dict(arenas=None, freelist_objects=0, freelist_bytes=0)
    for row in text.splitlines():
        if row.startswith("# arenas allocated current"):
            out["arenas"] = int(row.split("=")[1].replace(",", ""))
        elif " free " in row and row.rstrip()[-1:].isdigit() and "=" in row:
            # "  9 free 2-sized PyTupleObjects * 40 bytes each =   360": CPython's free lists
            out["freelist_objects"] += int(row.split()[0].replace(",", ""))
            out["freelist_bytes"] += int(row.split("=")[1].replace(",", ""))
    return out
def history_bytes(state):
    # the learning state's per-trial history, which resume needs (by design: one float
    # object and three tuple slots a trial; the bools and small ints are shared objects)
    rows = (state.norms, state.converged, state.law_terms)
    return sum(map(sys.getsizeof, rows)) + sum(map(sys.getsizeof, state.norms))
def point(**extra_kw):
    if collect or per_trial:
        gc.collect()
    if trim:
        libc.malloc_trim(0)
    cur = tracemalloc.get_traced_memory()[0] if tracemalloc.is_tracing() else None
    extra = {} if frames else dict(
        blocks=sys.getallocatedblocks(), gc_objects=len(gc.get_objects()), **arenas())
    line(out, t=round(time.monotonic() - t0, 2), trials=trials(), traced=cur, **malloc_kw(),
         **extra, **extra_kw, **status_kb(), **(maps_kb() if per_trial else {}),
         **(cache_sizes(("gcs_ilc", "pymavlink"), watched()) if sizes else {}))
def watched():
    # the objects a lockstep pymavlink campaign keeps for its whole length: the link, its
    # connection, pymavlink's connection (mavfile) and parser (MAVLink), the learning state
    from gcs_ilc.link import connection, pymavlink_link
    from gcs_ilc.core import learning
    from pymavlink import mavutil  # mavutil.mavlink: the dialect in use (common)
    return tuple(c for c in (pymavlink_link.PymavlinkLink, connection.ConnectionService,
                             connection._VehicleState, mavutil.mavfile, mavutil.mavlink.MAVLink,
                             learning.LearningState) if isinstance(c, type))
def types():
    names = Counter()
    for o in gc.get_objects():
        k = type(o)
        names[f"{getattr(k, '__module__', '?')}.{getattr(k, '__qualname__', k.__name__)}"] += 1
    return names
def loop():
    try:
        sample_loop()
    except BaseException as exc:  # the sampler's own failure is recorded, not lost in stderr
        line(out, error=repr(exc))
def sample(done, **kw):
    if frames and not tracemalloc.is_tracing() and done >= 1:
        tracemalloc.start(frames)
    if not first and done >= first_trials:
        first.append(tracemalloc.take_snapshot() if frames else types())
    point(**kw)
def sample_loop():
    while True:
        time.sleep(every_s)
        sample(trials())
if per_trial:  # every sample at the same point of a trial: once it is committed
    from gcs_ilc import runs
    commit = runs.RunFolder.commit_trial
    def committed(self, result, state, progress):
        commit(self, result, state, progress)
        sample(result.trial + 1, history_bytes=history_bytes(state))
    runs.RunFolder.commit_trial = committed
if prefill:  # numpy's small-buffer cache full from the start (it fills towards its bound)
    import numpy as np
    for size in range(1, 1024):
        held = [np.empty(size, np.uint8) for _ in range(7)]
        del held
def end():
    point(at_exit=True)
    if first and not frames:
        grown = types()
        grown.subtract(first[0])
        for name, n in grown.most_common(12):
            line(out, type=name, count_diff=n)
        # what a full collection would free now: the unreachable cycles, by type, and the bytes
        # of the arrays and buffers they hold (not tracked by the collector themselves)
        gc.set_debug(gc.DEBUG_SAVEALL)
        gc.collect()
        garbage, held, seen = Counter(), Counter(), set()
        for o in gc.garbage:
            k = type(o)
            garbage[f"{getattr(k, '__module__', '?')}.{getattr(k, '__qualname__', '?')}"] += 1
            for r in gc.get_referents(o):
                if id(r) in seen or gc.is_tracked(r):
                    continue
                seen.add(id(r))
                held[type(r).__name__] += getattr(r, "nbytes", None) or sys.getsizeof(r)
        line(out, garbage_objects=len(gc.garbage), garbage_types=dict(garbage.most_common(12)),
             untracked_bytes_held=dict(held.most_common(8)))
    elif first:
        diff = tracemalloc.take_snapshot().compare_to(first[0], "traceback")
        for st in diff[:12]:
            line(out, size_diff=st.size_diff, count_diff=st.count_diff, size=st.size,
                 where=[f"{fr.filename}:{fr.lineno}" for fr in st.traceback])
atexit.register(end)
if not per_trial:
    threading.Thread(target=loop, daemon=True).start()
runpy.run_module("gcs_ilc.cli", run_name="__main__")
"""
)

#: ``python -c TLOG_FLUSH_CHILD fsync|as-is OUT fly ...``: gcs-ilc with ``TlogWriter.flush`` as
#: it was before 2026-12-18 (``fsync``: the file also fsynced, a second time per trial beside
#: ``close``'s) or as it is (``as-is``), both arms through the same wrapper (``--tlog-flush``),
#: which times every ``os.fsync`` and at exit writes to OUT (JSON) their count and seconds, of
#: all files and of the .tlog files
TLOG_FLUSH_CHILD = r"""
import atexit, json, os, runpy, sys, time
how, out = sys.argv[1], sys.argv[2]
sys.argv = ["gcs-ilc", *sys.argv[3:]]
calls = dict(all=0, all_s=0.0, tlog=0, tlog_s=0.0)
fsync = os.fsync
def timed(fd):
    try:
        name = os.readlink(f"/proc/self/fd/{fd}")
    except OSError:
        name = ""
    t = time.perf_counter()
    try:
        fsync(fd)
    finally:
        dt = time.perf_counter() - t
        calls["all"] += 1
        calls["all_s"] += dt
        if ".tlog" in name:
            calls["tlog"] += 1
            calls["tlog_s"] += dt
os.fsync = timed
atexit.register(lambda: open(out, "w").write(json.dumps(calls)))
if how == "fsync":
    from gcs_ilc.link import tlog
    def flush(self):
        with self._lock:
            if self._file is None:
                return
            self._file.flush()
            os.fsync(self._file.fileno())
    tlog.TlogWriter.flush = flush
runpy.run_module("gcs_ilc.cli", run_name="__main__")
"""

#: ``python -c MOCK_TRACED OUT EVERY HISTORY sitl-mock-args...``: the mock (ideal vehicle),
#: sampled in its own main loop every EVERY vehicle steps after a full collection (JSON lines
#: to OUT: steps, malloc's bytes in use and free, pymalloc's blocks, the collector's objects,
#: the step history's length, RssAnon); HISTORY > 0 replaces ``vehicle.HISTORY_STEPS`` (the
#: bounded telemetry history, 100 000 steps, about 30 MB when full) so that it fills early
MOCK_TRACED = (
    PROBE
    + r"""
import gc, runpy, sys
out, every, history = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
with_sizes = sys.argv[4] == "sizes"
if sys.argv[4] == "sizes":
    del sys.argv[4]
sys.argv = ["sitl-mock", *sys.argv[4:]]
import sitl_mock.vehicle as vehicle
import sitl_mock.autopilot as autopilot, sitl_mock.server as server
classes = tuple(c for c in (getattr(autopilot, "Autopilot", None), getattr(server, "Server", None))
                if isinstance(c, type))
if history > 0:
    vehicle.HISTORY_STEPS = history
steps = [0]
step = vehicle.Vehicle.step
def counted(self):
    step(self)
    steps[0] += 1
    if steps[0] % every:
        return
    gc.collect()
    sizes = cache_sizes(("sitl_mock",), (vehicle.Vehicle, *classes)) if with_sizes else {}
    line(out, steps=steps[0], **malloc_kw(), blocks=sys.getallocatedblocks(),
         gc_objects=len(gc.get_objects()), history=len(self._history), **status_kb(), **sizes)
vehicle.Vehicle.step = counted
runpy.run_module("sitl_mock", run_name="__main__")
"""
)
MOCK_TRACE_EVERY_STEPS = 2000


def _status(pid: int) -> dict:
    out = {}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        key, _, value = line.partition(":")
        if key in ("VmRSS", "Threads"):
            out[key] = int(value.split()[0])
    return out


def _cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK  # utime, stime


def _fds(pid: int) -> int:
    return len(os.listdir(f"/proc/{pid}/fd"))


def _size(p: Path) -> int:
    try:
        return p.stat().st_size
    except OSError:
        return 0


def sample(gcs_pid: int, mock_pid: int) -> dict | None:
    try:
        g, m = _status(gcs_pid), _status(mock_pid)
        return dict(
            t=time.monotonic(),
            rss_kb=g["VmRSS"],
            threads=g["Threads"],
            fds=_fds(gcs_pid),
            cpu_s=_cpu_s(gcs_pid),
            mock_rss_kb=m["VmRSS"],
            mock_cpu_s=_cpu_s(mock_pid),
        )
    except (OSError, KeyError, ValueError, IndexError):
        return None  # the process just ended


def start(opts, mission: Path, work: Path, out: Path, extra=(), learn_only=True):
    """A ``sitl-mock --lockstep`` on a free port, and the ``gcs-ilc fly`` command against it
    (``learn_only``: with ``ilc.compensator=none``)."""
    rate = "3000" if opts.backend == "pymavlink" else "1000"
    traced = getattr(opts, "mock_trace", None)
    run = MODULE
    if traced:  # the mock under MOCK_TRACED
        Path(traced).unlink(missing_ok=True)
        run = ("-c", MOCK_TRACED, traced, MOCK_TRACE_EVERY_STEPS, opts.mock_history)
        run += ("sizes",) * bool(getattr(opts, "cache_sizes", False))
    mock, port = start_mock(
        [
            "--lockstep",
            "--mission",
            mission,
            "--playback-rate-hz",
            rate,
            "--stats-file",
            work / "mock-stats.json",
            *(opts.mock_arg or []),
        ],
        run=run,
    )
    url = f"udpout://127.0.0.1:{port}" if opts.backend == "mavsdk" else f"udpout:127.0.0.1:{port}"
    sets = ["vehicle.lockstep=true", *(["ilc.compensator=none"] * learn_only), *(opts.set or [])]
    cmd = [sys.executable, "-m", "gcs_ilc.cli", "fly", str(mission), "--connect", url]
    if getattr(opts, "tracemalloc", None):
        Path(opts.tracemalloc).unlink(missing_ok=True)
        trace = [opts.tracemalloc, str(TRACE_FIRST_TRIALS), str(TRACE_EVERY_S)]
        flags = "t" * opts.malloc_trim + "c" * opts.gc_collect + "p" * opts.per_trial_samples
        flags += "n" * opts.no_caches + "w" * opts.probe_whole_events
        flags += "s" * opts.cache_sizes
        trace += [str(opts.trace_frames), flags or "-"]
        cmd = [sys.executable, "-c", TRACED_CHILD, *trace, *cmd[3:]]
    elif getattr(opts, "tlog_flush", None):
        fsyncs = str(work / "fsyncs.json")
        cmd = [sys.executable, "-c", TLOG_FLUSH_CHILD, opts.tlog_flush, fsyncs, *cmd[3:]]
    cmd += ["--backend", opts.backend, "--trials", str(opts.trials), "--out", str(out)]
    cmd += ["--quiet", *extra]
    for s in sets:
        cmd += ["--set", s]
    return mock, cmd, sets


#: per trial, the largest of the samples taken during it
PEAKS = ("rss_kb", "mock_rss_kb", "fds", "threads")


def soak(opts) -> dict:
    work = Path(tempfile.mkdtemp(prefix="gcs-ilc-soak-"))
    out, events = work / "run", work / "events.jsonl"
    mission = Path(opts.mission).resolve()
    mock, cmd, sets = start(opts, mission, work, out, ["--events", str(events)])
    load_before = os.getloadavg()
    t0 = time.monotonic()
    env = os.environ | dict(kv.split("=", 1) for kv in opts.env or [])
    if getattr(opts, "no_caches", False):
        env["GLIBC_TUNABLES"] = NO_TCACHE
    gcs = subprocess.Popen(
        cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, cwd=ROOT, env=env
    )
    trials: list[dict] = []
    window: list[dict] = []  # samples since the last trial ended
    last = None  # the sample that closed the previous trial
    pos = 0  # bytes of the events file read so far
    while True:
        running = gcs.poll() is None
        s = sample(gcs.pid, mock.pid) if running else None
        if s:
            window.append(s)
        if events.exists():
            with open(events, "rb") as f:
                f.seek(pos)
                chunk = f.read()
            done = chunk.rfind(b"\n") + 1
            pos += done
            for line in chunk[:done].splitlines():
                ev = json.loads(line)
                if ev["event"] != "trial":
                    continue
                now = window[-1] if window else last
                if now is None:
                    continue
                k = int(ev["trial"])
                stem = out / "trials" / f"{k:04d}"
                own = sum(_size(stem.with_suffix(x)) for x in (".npz", ".json", ".tlog"))
                top = sum(_size(out / x) for x in ("state.npz", "run.json", "mission.yaml"))
                summary = json.loads(stem.with_suffix(".json").read_text())
                prev_t = last["t"] if last else t0
                prev_elapsed = trials[-1]["elapsed_s"] if trials else None
                trials.append(
                    dict(
                        trial=k,
                        valid=bool(ev["valid"]),
                        elapsed_s=float(ev["elapsed_s"]),
                        wall_s=None
                        if prev_elapsed is None
                        else round(float(ev["elapsed_s"]) - prev_elapsed, 4),
                        duration_s=summary.get("duration_s"),
                        sampled_wall_s=round(now["t"] - prev_t, 3),
                        cpu_s=None if last is None else round(now["cpu_s"] - last["cpu_s"], 3),
                        mock_cpu_s=None
                        if last is None
                        else round(now["mock_cpu_s"] - last["mock_cpu_s"], 3),
                        **{k: max(w[k] for w in window or [now]) for k in PEAKS},
                        trial_bytes=own,
                        state_npz_bytes=_size(out / "state.npz"),
                        top_bytes=top,
                    )
                )
                last, window = now, []
        if not running:
            break
        time.sleep(opts.interval_s)
    err = gcs.stderr.read().decode(errors="replace")
    wall = time.monotonic() - t0
    mock.terminate()
    mock.wait(10)
    fsyncs = (
        json.loads((work / "fsyncs.json").read_text()) if (work / "fsyncs.json").exists() else None
    )
    folder = sum(p.stat().st_size for p in out.rglob("*") if p.is_file()) if out.exists() else 0
    files = sum(1 for p in out.rglob("*") if p.is_file()) if out.exists() else 0
    if opts.keep:
        shutil.copytree(out, opts.keep, dirs_exist_ok=True)
    shutil.rmtree(work, ignore_errors=True)
    return dict(
        command=f"nice -n {os.nice(0)} python benchmarks/soak.py " + " ".join(opts.argv),
        gcs_ilc_command=" ".join(["gcs-ilc", *cmd[cmd.index("fly") :]]).replace(str(work), "TMP"),
        gcs_ilc_env=list(opts.env or []),
        backend=opts.backend,
        mission=str(mission.relative_to(ROOT)) if mission.is_relative_to(ROOT) else str(mission),
        sets=sets,
        trials_asked=opts.trials,
        exit_code=gcs.returncode,
        stderr_tail=err.strip()[-400:],
        wall_s=round(wall, 1),
        run_folder_bytes=folder,
        run_folder_files=files,
        machine=machine(),
        load_before=[round(x, 2) for x in load_before],
        load_after=[round(x, 2) for x in os.getloadavg()],
        niceness=os.nice(0),
        started_utc=time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime(time.time() - wall)),
        **({} if fsyncs is None else dict(tlog_flush=opts.tlog_flush, fsyncs=fsyncs)),
        trials=trials,
    )


def twice(opts) -> dict:
    """``--twice``: the same campaign (the mission's own compensator: its law updates and guard
    decisions are compared too) flown twice in lockstep, a busy loop keeping the other core
    busy, each against its own fresh mock; every trial's arrays compared byte for byte,
    its decisions (DECISIONS of the trial's JSON) for equality, and state.npz byte for byte."""
    work = Path(tempfile.mkdtemp(prefix="gcs-ilc-twice-"))
    mission = Path(opts.mission).resolve()
    busy = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    runs, walls, codes = [work / "a", work / "b"], [], []
    load_before = os.getloadavg()
    try:
        for out in runs:
            mock, cmd, sets = start(opts, mission, work, out, learn_only=False)
            t0 = time.monotonic()
            done = subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, cwd=ROOT)
            walls.append(round(time.monotonic() - t0, 1))
            codes.append(done.returncode)
            mock.terminate()
            mock.wait(10)
    finally:
        busy.kill()
        busy.wait()
    a, b = runs
    names = sorted(p.name for p in (a / "trials").glob("*.npz"))
    differ, decisions, worst = [], [], 0.0
    flown = Counter()  # what the compared campaign decided (run a)
    for name in names:
        with np.load(a / "trials" / name) as za, np.load(b / "trials" / name) as zb:
            for k in za.files:
                if k not in zb.files or za[k].tobytes() != zb[k].tobytes():
                    differ.append(f"{name}:{k}")
                    if k in zb.files and za[k].shape == zb[k].shape:
                        worst = max(worst, float(np.max(np.abs(za[k] - zb[k]))))
        ja = json.loads((a / "trials" / name).with_suffix(".json").read_text())
        jb = json.loads((b / "trials" / name).with_suffix(".json").read_text())
        flown.update(k for k in ("valid", "law_updated", "converged") if ja.get(k))
        if {k: ja.get(k) for k in DECISIONS} != {k: jb.get(k) for k in DECISIONS}:
            decisions.append(name)
    state_same = False
    if (a / "state.npz").exists() and (b / "state.npz").exists():
        with np.load(a / "state.npz") as sa, np.load(b / "state.npz") as sb:
            state_same = sa.files == sb.files and all(
                sa[k].tobytes() == sb[k].tobytes() for k in sa.files
            )
    res = dict(
        command=f"nice -n {os.nice(0)} python benchmarks/soak.py " + " ".join(opts.argv),
        backend=opts.backend,
        mission=str(mission.relative_to(ROOT)) if mission.is_relative_to(ROOT) else str(mission),
        sets=sets,
        exit_codes=codes,
        wall_s=walls,
        trials_compared=len(names),
        trials_valid_law_updated_converged=[
            flown[k] for k in ("valid", "law_updated", "converged")
        ],
        same_trial_files=names == sorted(p.name for p in (b / "trials").glob("*.npz")),
        arrays_differing=differ[:20],
        n_arrays_differing=len(differ),
        max_abs_difference=worst,
        trials_with_different_decisions=decisions[:20],
        state_npz_identical=state_same,
        machine=machine(),
        load_before=[round(x, 2) for x in load_before],
        load_after=[round(x, 2) for x in os.getloadavg()],
        niceness=os.nice(0),
    )
    res["identical"] = bool(
        names and res["same_trial_files"] and not differ and not decisions and state_same
    )
    shutil.rmtree(work, ignore_errors=True)
    return res


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
        kb = int(Path("/proc/meminfo").read_text().split()[1])
        mem = f"{kb / 2**20:.0f} GiB"
    except (OSError, ValueError, IndexError):
        mem = "? GiB"
    return f"{cpu}, {os.cpu_count()} cores, {mem}, Python {platform.python_version()}"


def theil_sen(x, y) -> float:
    """Median of the pairwise slopes (scipy's Theil-Sen): one load spike does not tilt it."""
    from scipy.stats import theilslopes

    x, y = np.asarray(x, float), np.asarray(y, float)
    ok = np.isfinite(y)
    if ok.sum() < 3:
        return float("nan")
    return float(theilslopes(y[ok], x[ok])[0])


def theil_sen_ci(x, y, alpha: float = 0.95) -> tuple[float, float]:
    """The confidence interval of :func:`theil_sen`'s slope (scipy's, at ``alpha``)."""
    from scipy.stats import theilslopes

    x, y = np.asarray(x, float), np.asarray(y, float)
    ok = np.isfinite(y)
    if ok.sum() < 3:
        return float("nan"), float("nan")
    r = theilslopes(y[ok], x[ok], alpha=alpha)
    return float(r[2]), float(r[3])


#: the trials at which the results give gcs-ilc's and the mock's RSS (median of the 21 trials
#: centred on each; of the last 11 for a run that ends there)
RSS_AT = (100, 500, 1000, 1500, 2000, 3000)


def analyse(res: dict, fit_from: int | None = None) -> dict:
    rows = [r for r in res["trials"] if r["wall_s"] is not None and r["cpu_s"] is not None]
    n = len(rows)
    keys = ("wall_s", "cpu_s", "mock_cpu_s", "rss_kb", "mock_rss_kb", "fds", "threads")
    deciles = []
    for d in range(10):
        part = rows[d * n // 10 : (d + 1) * n // 10]
        if part:
            med = {k: float(np.median([r[k] for r in part])) for k in keys}
            deciles.append(
                dict(
                    first=part[0]["trial"],
                    last=part[-1]["trial"],
                    **med,
                    trial_bytes=max(r["trial_bytes"] for r in part),
                    state_npz_bytes=part[-1]["state_npz_bytes"],
                )
            )
    fit = rows[n // 10 :] if fit_from is None else [r for r in rows if r["trial"] >= fit_from]
    x = [r["trial"] for r in fit]
    slopes = {k: 100 * theil_sen(x, [r[k] for r in fit]) for k in keys}
    slopes["trial_bytes"] = 100 * theil_sen(x, [r["trial_bytes"] for r in fit])
    slopes["state_npz_bytes"] = 100 * theil_sen(x, [r["state_npz_bytes"] for r in fit])
    med = {k: float(np.median([r[k] for r in fit])) if fit else float("nan") for k in keys}
    ci = {
        k: [round(100 * v, 6) for v in theil_sen_ci(x, [r[k] for r in fit])]
        for k in ("wall_s", "cpu_s", "rss_kb", "mock_rss_kb")
    }
    rss_at = {}
    for at in RSS_AT:
        near = [r for r in rows if abs(r["trial"] + 1 - at) <= 10] if at <= n + 1 else []
        if near:
            rss_at[str(at)] = dict(
                rss_kb=float(np.median([r["rss_kb"] for r in near])),
                mock_rss_kb=float(np.median([r["mock_rss_kb"] for r in near])),
            )
    # the same slopes over consecutive windows of the fitted trials (a quarter each, 100 at
    # least): a cache filling towards its bound shows as slopes that fall window by window
    size = max(100, len(fit) // 4)
    windows = []
    for i in range(0, len(fit) - size // 2, size):
        part = fit[i : i + size]
        xs = [r["trial"] for r in part]
        windows.append(
            dict(
                first=part[0]["trial"],
                last=part[-1]["trial"],
                **{k: round(100 * theil_sen(xs, [r[k] for r in part]), 6) for k in keys[:5]},
                wall_s_median=float(np.median([r["wall_s"] for r in part])),
                cpu_s_median=float(np.median([r["cpu_s"] for r in part])),
            )
        )
    checks = {
        "rss_kb": slopes["rss_kb"] < RSS_KB_PER_100_MAX,
        "mock_rss_kb": slopes["mock_rss_kb"] < RSS_KB_PER_100_MAX,
        "cpu_s": slopes["cpu_s"] < TIME_FRAC_PER_100_MAX * med["cpu_s"],
        "wall_s": slopes["wall_s"] < TIME_FRAC_PER_100_MAX * med["wall_s"],
        "fds": slopes["fds"] <= 0.0,
        "threads": slopes["threads"] <= 0.0,
    }
    done = len(res["trials"])
    flat = all(checks.values())
    verdict = (
        f"{'no growth' if flat else 'GROWS: ' + ', '.join(k for k, v in checks.items() if not v)}"
        + (
            ""
            if res["exit_code"] == 0
            else f"; stopped after {done} trials (exit {res['exit_code']})"
        )
    )
    return dict(
        deciles=deciles,
        slopes_per_100=slopes,
        slopes_per_100_ci95=ci,
        rss_at_trial=rss_at,
        windows_per_100=windows,
        fit_medians=med,
        checks=checks,
        fitted="past the first decile" if fit_from is None else f"from trial {fit_from}",
        verdict=verdict,
        trials_done=done,
    )


TRACE_COLUMNS = (
    "traced",
    "blocks",
    "freelist_objects",
    "freelist_bytes",
    "gc_objects",
    "malloc_in_use",
    "malloc_free",
    "rss_anon_kb",
    "rss_kb",
    "history_bytes",
    "heap_size_kb",
    "heap_rss_kb",
    "anon_rw_size_kb",
    "anon_rw_rss_kb",
    "events_read_kb",
)


def trace_summary(path, fit_from: int | None = None) -> dict:
    """``--tracemalloc FILE``'s samples: first and last value and the Theil-Sen slope per 100
    trials of each column, from trial ``TRACE_FIRST_TRIALS + 2`` on (the first snapshot
    taken; ``fit_from``: from that trial), and the lines the child wrote at its end (growing
    types or sites, garbage)."""
    rows = [json.loads(line) for line in Path(path).read_text().splitlines() if line.strip()]
    start = TRACE_FIRST_TRIALS + 2 if fit_from is None else fit_from
    points = [r for r in rows if "trials" in r and r["trials"] >= start and not r.get("at_exit")]
    out: dict = {"samples": len(points), "end": [r for r in rows if "trials" not in r]}
    if points:
        out["trials"] = [points[0]["trials"], points[-1]["trials"]]
    seen = [r for r in points if "events_read_in_heap" in r]
    if seen:  # --probe-whole-events: where its buffer was
        heap = [r["trials"] for r in seen if r["events_read_in_heap"]]
        out["events_reads_in_heap"] = dict(
            of=len(seen), n=len(heap), first_trial=heap[0] if heap else None
        )
    # from the first sample: a cache full before the fitted trials shows when it filled
    every = [r for r in rows if "trials" in r and not r.get("at_exit")]
    out["sizes"] = sizes_summary(every, "trials")
    size = max(100, len(points) // 4)
    out["windows"] = [
        dict(first=part[0]["trials"], last=part[-1]["trials"])
        | {k: v["per_100"] for k, v in _columns(part, "trials", TRACE_COLUMNS, 100).items()}
        for part in (points[i : i + size] for i in range(0, len(points) - size // 2, size))
    ]
    return out | _columns(points, "trials", TRACE_COLUMNS, 100)


def sizes_summary(points: list[dict], x: str) -> dict:
    """``--cache-sizes``: of each cache and container the samples name, its size at the
    first sample, at the samples nearest to 1/10, 1/2 and the end of the run, its largest, and
    the x (trial or step) at which it last changed; the functools caches' ``maxsize``."""
    got = [r for r in points if "caches" in r]
    if not got:
        return {}
    out: dict = {}
    marks = [got[0], got[len(got) // 10], got[len(got) // 2], got[-1]]
    for group in ("caches", "grown", "held"):
        names = sorted({k for r in got for k in r.get(group, {}) if not k.endswith(".maxsize")})
        rows = {}
        for k in names:
            seq = [(r[x], r[group].get(k)) for r in got if k in r.get(group, {})]
            last_change = next(
                (seq[i][0] for i in range(len(seq) - 1, 0, -1) if seq[i][1] != seq[i - 1][1]),
                seq[0][0],
            )
            rows[k] = dict(
                at={str(m[x]): m[group].get(k) for m in marks},
                max=max(v for _, v in seq),
                last_changed_at=last_change,
            )
        out[group] = rows
    out["maxsize"] = {
        k[: -len(".maxsize")]: v
        for r in got
        for k, v in r.get("grown", {}).items()
        if k.endswith(".maxsize")
    }
    return out


def _columns(points: list[dict], x: str, columns, per_x: float) -> dict:
    """Of each column the samples have (3 at least): its first and last value and its
    Theil-Sen slope against ``x``, times ``per_x`` (per 100 trials)."""
    out = {}
    for k in columns:
        got = [(r[x], r[k]) for r in points if r.get(k) is not None]
        if len(got) >= 3:
            xs, ys = zip(*got, strict=True)
            out[k] = dict(first=ys[0], last=ys[-1], per_100=round(per_x * theil_sen(xs, ys), 1))
    return out


def _columns_text(t: dict, columns) -> str:
    unit = {"traced": "B", "malloc_in_use": "B", "malloc_free": "B"}
    return "; ".join(
        f"{k} {t[k]['first']} -> {t[k]['last']} ({t[k]['per_100']:+g} {unit.get(k, '')}/100)"
        for k in columns
        if k in t
    )


MOCK_TRACE_COLUMNS = ("malloc_in_use", "malloc_free", "blocks", "gc_objects", "rss_anon_kb")


def mock_trace_summary(path, trials: int) -> dict:
    """``--mock-trace FILE``'s samples from the first with the step history full (its bound
    reached) and 1/10 of the steps past it: first and last value and the Theil-Sen slope per
    100 trials (steps per trial: the run's steps over its trials)."""
    rows = [json.loads(line) for line in Path(path).read_text().splitlines() if line.strip()]
    if not rows:
        return {"samples": 0}
    full = max(r["history"] for r in rows)
    at = next(r["steps"] for r in rows if r["history"] == full)
    skip = at + (rows[-1]["steps"] - at) // 10
    points = [r for r in rows if r["steps"] >= skip]
    per_trial = rows[-1]["steps"] / max(trials, 1)
    out = dict(samples=len(points), history=full, full_at_steps=at, steps_per_trial=per_trial)
    out["steps"] = [points[0]["steps"], points[-1]["steps"]] if points else None
    out["sizes"] = sizes_summary(rows, "steps")
    return out | _columns(points, "steps", MOCK_TRACE_COLUMNS, 100 * per_trial)


def mock_trace_text(t: dict) -> str:
    return (
        f"--mock-trace, history {t.get('history')} steps (full at step {t.get('full_at_steps')}),"
        f" steps {t.get('steps')} ({t.get('steps_per_trial', 0):.0f} a trial), "
        f"{t['samples']} samples: "
        + _columns_text(t, MOCK_TRACE_COLUMNS)
        + (f"\nSizes that changed (value@step):\n{sizes_text(t['sizes'])}" * bool(t.get("sizes")))
    )


def sizes_text(sizes: dict) -> str:
    """The caches and containers whose size changed over the samples: first -> ... -> last
    (largest, the sample where it last changed), and a functools cache's maxsize."""
    out = []
    for group in ("caches", "grown", "held"):
        for k, v in sizes.get(group, {}).items():
            seq = list(v["at"].values())
            if len({x for x in seq if x is not None}) < 2 and v["max"] == seq[-1] == seq[0]:
                continue
            bound = sizes.get("maxsize", {}).get(k)
            out.append(
                f"  {group} {k}: "
                + " -> ".join(f"{x}@{at}" for at, x in v["at"].items())
                + f" (max {v['max']}, last changed at {v['last_changed_at']}"
                + (f", maxsize {bound}" if bound is not None else "")
                + ")"
            )
    return "\n".join(out)


def trace_text(t: dict) -> str:
    head = f"--tracemalloc, trials {t.get('trials')}, {t['samples']} samples: "
    text = head + _columns_text(t, TRACE_COLUMNS)
    for w in t.get("windows", []):
        text += f"\n  trials {w['first']}-{w['last']}, per 100: " + ", ".join(
            f"{k} {w[k]:+g}"
            for k in ("rss_kb", "malloc_in_use", "heap_rss_kb", "history_bytes")
            if k in w
        )
    if t.get("sizes"):
        text += "\nSizes that changed (value@trial):\n" + sizes_text(t["sizes"])
    if "events_reads_in_heap" in t:
        h = t["events_reads_in_heap"]
        text += (
            f"\nThe probe's whole-file reads of the events file: {h['n']} of {h['of']} in "
            f"malloc's main heap (the first after trial {h['first_trial']})"
        )
    if "history_bytes" in t:
        h = t["history_bytes"]["per_100"]
        text += (
            f"\nOf it by design: the learning state's per-trial history, {h:+g} B/100 trials "
            f"({h / 100:.0f} B a trial: an error norm, a convergence flag, a law-term count)"
        )
        if "rss_kb" in t:
            text += f"; RSS beside it {t['rss_kb']['per_100'] - h / 1024:+.1f} kB/100"
        if "malloc_in_use" in t:
            text += f", malloc in use beside it at most {t['malloc_in_use']['per_100']:+g} B/100"
    return text + "".join(f"\n  {json.dumps(e)}" for e in t["end"])


def table(res: dict, a: dict) -> str:
    out = [
        "| trials | wall / trial | gcs-ilc CPU / trial | mock CPU / trial | gcs-ilc RSS | "
        "mock RSS | fds | threads | a trial's files (max) | state.npz (last) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for d in a["deciles"]:
        out.append(
            f"| {d['first']}-{d['last']} | {d['wall_s'] * 1e3:.0f} ms | {d['cpu_s'] * 1e3:.0f} ms"
            f" | {d['mock_cpu_s'] * 1e3:.0f} ms | {d['rss_kb'] / 1024:.1f} MiB | "
            f"{d['mock_rss_kb'] / 1024:.1f} MiB | {d['fds']:.0f} | {d['threads']:.0f} | "
            f"{d['trial_bytes']} | {d['state_npz_bytes']} |"
        )
    s, m = a["slopes_per_100"], a["fit_medians"]
    out += [
        "",
        f"Theil-Sen slopes per 100 trials ({a['fitted']}): "
        f"gcs-ilc RSS {s['rss_kb']:+.1f} kB, mock RSS {s['mock_rss_kb']:+.1f} kB, "
        f"wall / trial {s['wall_s'] * 1e3:+.2f} ms ({100 * s['wall_s'] / m['wall_s']:+.2f} %), "
        f"gcs-ilc CPU / trial {s['cpu_s'] * 1e3:+.2f} ms "
        f"({100 * s['cpu_s'] / m['cpu_s']:+.2f} %), fds {s['fds']:+.2f}, threads "
        f"{s['threads']:+.2f}, state.npz {s['state_npz_bytes']:+.0f} B, "
        f"a trial's files {s['trial_bytes']:+.0f} B.",
        "95 % intervals of the slopes per 100 trials: "
        + "; ".join(
            f"{k} [{lo * (1e3 if k.endswith('_s') else 1):+.2f}, "
            f"{hi * (1e3 if k.endswith('_s') else 1):+.2f}] {'ms' if k.endswith('_s') else 'kB'}"
            for k, (lo, hi) in a["slopes_per_100_ci95"].items()
        )
        + ". RSS (median of 21 trials) at trial "
        + ", ".join(
            f"{at}: {v['rss_kb']:.0f} kB (mock {v['mock_rss_kb']:.0f})"
            for at, v in a["rss_at_trial"].items()
        )
        + ".",
        "By window (slopes per 100 trials): "
        + "; ".join(
            f"{w['first']}-{w['last']}: RSS {w['rss_kb']:+.1f} kB, mock {w['mock_rss_kb']:+.1f} kB,"
            f" wall {w['wall_s'] * 1e3:+.2f} ms (median {w['wall_s_median'] * 1e3:.0f}), CPU "
            f"{w['cpu_s'] * 1e3:+.2f} ms (median {w['cpu_s_median'] * 1e3:.0f})"
            for w in a["windows_per_100"]
        )
        + ".",
        f"Thresholds: RSS < {RSS_KB_PER_100_MAX:g} kB, time < "
        f"{100 * TIME_FRAC_PER_100_MAX:g} % of the median, fds and threads <= 0. "
        f"Verdict: **{a['verdict']}** ({a['trials_done']} trials, {res['wall_s']:.0f} s, "
        f"run folder {res['run_folder_bytes'] / 1e6:.1f} MB in {res['run_folder_files']} files).",
    ]
    return "\n".join(out)


def stored(res: dict, a: dict) -> str:
    """The results file: everything indented but the per-trial rows, kept as one line per
    column (``trials.COLUMN[i]`` is trial ``trials.trial[i]``)."""
    head = {k: v for k, v in res.items() if k != "trials"} | {"analysis": a}
    rows = res["trials"]
    cols = {k: [r[k] for r in rows] for k in (rows[0] if rows else {})}
    body = ",\n".join(f"  {json.dumps(k)}: {json.dumps(v)}" for k, v in cols.items())
    return json.dumps(head, indent=1)[:-2] + ',\n "trials": {\n' + body + "\n }\n}\n"


#: ``python -c HISTORY_ALONE OUT STEPS EVERY BOUND dict|ring``: the mock's step history alone
#: (``sitl_mock/vehicle.py`` ``Vehicle.step``: one record a step into an ``OrderedDict`` keyed
#: by time_boot_ms, the oldest popped past BOUND; ``ring``: the same records in a list of BOUND
#: slots allocated once, slot = step mod BOUND), sampled every EVERY steps: malloc in use and
#: free, RssAnon, the history's length (JSON lines to OUT)
HISTORY_ALONE = (
    PROBE
    + r"""
import sys
from collections import OrderedDict
out, steps, every, bound, how = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(
    sys.argv[4]), sys.argv[5]
hist = OrderedDict() if how == "dict" else [None] * bound
for step in range(steps):
    t_ms = 100 * step
    rec = (0.001 * step, 0.5, float(step % 360), step % 61)
    if how == "dict":
        hist[t_ms] = rec
        if len(hist) > bound:
            hist.popitem(last=False)
    else:
        hist[step % bound] = (t_ms, rec)
    if step % every == 0:
        line(out, steps=step, **malloc_kw(), **status_kb())
"""
)


def history_alone(opts) -> int:
    """``--history-alone STEPS``: :data:`HISTORY_ALONE` for both kinds, one after the other;
    prints RssAnon and malloc's bytes at every 10th sample and where RssAnon stepped."""
    res = {}
    for how in ("dict", "ring"):
        out = Path(tempfile.mkdtemp(prefix="gcs-ilc-history-")) / "h.jsonl"
        t = time.monotonic()
        args = [out, opts.history_alone, 2000, opts.mock_history or 100_000, how]
        subprocess.run([sys.executable, "-c", HISTORY_ALONE, *map(str, args)], check=True)
        rows = [json.loads(x) for x in out.read_text().splitlines()]
        steps = [
            dict(at=b["steps"], rss_anon_kb=[a["rss_anon_kb"], b["rss_anon_kb"]],
                 malloc_in_use=[a["malloc_in_use"], b["malloc_in_use"]],
                 malloc_free=[a["malloc_free"], b["malloc_free"]])
            for a, b in zip(rows, rows[1:], strict=False)
            if abs(b["rss_anon_kb"] - a["rss_anon_kb"]) > 500
        ]  # fmt: skip
        res[how] = dict(
            seconds=round(time.monotonic() - t, 1),
            rss_anon_kb={r["steps"]: r["rss_anon_kb"] for r in rows[:: max(1, len(rows) // 10)]},
            last=rows[-1],
            steps_over_500_kb=steps,
        )
        shutil.rmtree(out.parent, ignore_errors=True)
    print(json.dumps(res, indent=1))
    if not opts.no_write:
        name = f"soak-history-alone{'-' + opts.tag if opts.tag else ''}.json"
        info = dict(
            command=f"nice -n {os.nice(0)} python benchmarks/soak.py " + " ".join(opts.argv),
            machine=machine(),
            load=[round(x, 2) for x in os.getloadavg()],
        )
        (RESULTS / name).write_text(json.dumps(info | res, indent=1) + "\n")
        print(f"wrote {RESULTS / name}")
    return 0


def reanalyse(opts) -> int:
    """``--reanalyse RESULTS``: the stored per-trial columns analysed again."""
    path = Path(opts.reanalyse)
    res = json.loads(path.read_text())
    res.pop("analysis", None)
    cols = res["trials"]
    res["trials"] = [dict(zip(cols, row, strict=True)) for row in zip(*cols.values(), strict=True)]
    if opts.tracemalloc and Path(opts.tracemalloc).exists():
        res["tracemalloc"] = trace_summary(opts.tracemalloc, opts.fit_from)
    if opts.mock_trace and Path(opts.mock_trace).exists():
        res["mock_trace"] = mock_trace_summary(opts.mock_trace, len(res["trials"]))
    a = analyse(res, opts.fit_from)
    print(table(res, a))
    if "tracemalloc" in res:
        print("\n" + trace_text(res["tracemalloc"]))
    if res.get("mock_trace", {}).get("samples"):
        print("\n" + mock_trace_text(res["mock_trace"]))
    if not opts.no_write:
        path.write_text(stored(res, a))
        print(f"\nwrote {path}")
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--trials", type=int, default=1000)
    ap.add_argument("--backend", choices=("pymavlink", "mavsdk"), default="pymavlink")
    ap.add_argument("--mission", default=str(MISSION))
    ap.add_argument("--set", action="append", help="passed to gcs-ilc fly (repeatable)")
    ap.add_argument(
        "--mock-arg", action="append", help="passed to sitl-mock (repeatable; --mock-arg=--x)"
    )
    ap.add_argument(
        "--env",
        action="append",
        metavar="KEY=VALUE",
        help="set in gcs-ilc's environment (repeatable), e.g. MALLOC_ARENA_MAX=2",
    )
    ap.add_argument(
        "--mock-trace",
        metavar="FILE",
        help=f"sample the mock every {MOCK_TRACE_EVERY_STEPS} vehicle steps (after a full "
        "collection) to FILE: malloc, pymalloc blocks, the collector's objects, its step "
        "history, RssAnon",
    )
    ap.add_argument(
        "--mock-history",
        type=int,
        default=0,
        help="with --mock-trace: the mock's step history bound instead of 100 000 steps",
    )
    ap.add_argument(
        "--fit-from",
        type=int,
        metavar="TRIAL",
        help="fit the slopes from this trial on (default: past the first decile; the "
        f"--tracemalloc samples from trial {TRACE_FIRST_TRIALS + 2})",
    )
    ap.add_argument("--interval-s", type=float, default=0.2, help="/proc sampling period")
    ap.add_argument("--keep", help="copy the run folder here")
    ap.add_argument("--tag", default="", help="results file soak-BACKEND[-TAG].json")
    ap.add_argument("--no-write", action="store_true", help="print only")
    ap.add_argument(
        "--tracemalloc",
        metavar="FILE",
        help="run gcs-ilc under tracemalloc; Python heap, malloc in use and RSS to FILE",
    )
    ap.add_argument(
        "--trace-frames",
        type=int,
        default=8,
        help="frames per traced allocation (1 is cheaper: a slowed stream trial gets MAVSDK "
        "re-sends in lockstep); 0: no tracemalloc, but pymalloc's live blocks "
        "(sys.getallocatedblocks), its arenas, the collector's objects, and at the end the "
        "types whose count grew (fast: no per-allocation cost)",
    )
    ap.add_argument(
        "--malloc-trim",
        action="store_true",
        help="with --tracemalloc: glibc malloc_trim(0) at every sample, which hands the free "
        "heap back (RSS flat with it: the growth was free heap kept, not live memory)",
    )
    ap.add_argument(
        "--gc-collect",
        action="store_true",
        help="with --tracemalloc: a full gc.collect() before every sample (growth that goes "
        "with it was cyclic garbage waiting for the collector's oldest generation)",
    )
    ap.add_argument(
        "--per-trial-samples",
        action="store_true",
        help="with --tracemalloc: sample once per trial, after its commit and a full "
        "gc.collect() (the same point of every trial; free lists emptied), instead of every "
        f"{TRACE_EVERY_S:g} s; with the bytes of the learning state's per-trial history",
    )
    ap.add_argument(
        "--no-caches",
        action="store_true",
        help="with --tracemalloc: numpy's small-buffer cache filled before the flight and "
        f"glibc's tcache off ({NO_TCACHE}), the two bounded caches that fill during a soak",
    )
    ap.add_argument(
        "--probe-whole-events",
        action="store_true",
        help="with --tracemalloc: the probe counts the trials by reading the whole events file "
        "at every sample, as before 2026-12-18 (a buffer the file's size, 1.32 kB more a "
        "trial: it fragmented gcs-ilc's heap); with --per-trial-samples each sample says "
        "whether that buffer was in malloc's main heap",
    )
    ap.add_argument(
        "--cache-sizes",
        action="store_true",
        help="with --tracemalloc (and --mock-trace): every sample also records the size of "
        "every functools cache of gcs_ilc and pymavlink (sitl_mock in the mock's), the "
        "module- and class-level containers whose length changed, and the container "
        "attributes of the link, pymavlink's connection and parser and the learning state "
        "(the vehicle, autopilot and server in the mock's)",
    )
    ap.add_argument(
        "--tlog-flush",
        choices=("fsync", "as-is"),
        help="A/B of the .tlog's fsyncs (not with --tracemalloc): gcs-ilc through a wrapper "
        "that gives TlogWriter.flush its fsync back (fsync: two per trial, as before "
        "2026-12-18) or leaves it as it is (as-is: one, close's)",
    )
    ap.add_argument(
        "--twice",
        action="store_true",
        help="determinism: fly the campaign twice with the other core busy and compare",
    )
    ap.add_argument(
        "--history-alone",
        type=int,
        metavar="STEPS",
        help="no flight: the mock's step history alone for STEPS steps (its OrderedDict, then a "
        "ring of as many slots), malloc and RssAnon every 2000 steps (--mock-history: its "
        "bound instead of 100 000)",
    )
    ap.add_argument(
        "--reanalyse",
        metavar="RESULTS",
        help="analyse a results file again (this script's analysis as it is now; with "
        "--tracemalloc/--mock-trace FILE their samples too), print it and store it back",
    )
    opts = ap.parse_args(argv)
    opts.argv = sys.argv[1:] if argv is None else list(argv)
    if opts.reanalyse:
        return reanalyse(opts)
    if opts.history_alone:
        return history_alone(opts)
    if opts.twice:
        res = twice(opts)
        print(json.dumps(res, indent=1))
        if not opts.no_write:
            RESULTS.mkdir(parents=True, exist_ok=True)
            name = f"soak-twice-{opts.backend}{'-' + opts.tag if opts.tag else ''}.json"
            (RESULTS / name).write_text(json.dumps(res, indent=1) + "\n")
            print(f"wrote {RESULTS / name}")
        return 0 if res["identical"] else 1
    res = soak(opts)
    if opts.tracemalloc and Path(opts.tracemalloc).exists():
        res["tracemalloc"] = trace_summary(opts.tracemalloc, opts.fit_from)
    if opts.mock_trace and Path(opts.mock_trace).exists():
        res["mock_trace"] = mock_trace_summary(opts.mock_trace, len(res["trials"]))
    a = analyse(res, opts.fit_from)
    print(
        f"{res['command']}\nstarted {res['started_utc']}, {res['machine']}, nice "
        f"{res['niceness']}, load {res['load_before']} before, {res['load_after']} after\n"
    )
    print(table(res, a))
    if "tracemalloc" in res:
        print("\n" + trace_text(res["tracemalloc"]))
    if res.get("mock_trace", {}).get("samples"):
        print("\n" + mock_trace_text(res["mock_trace"]))
    if res["exit_code"] != 0:
        print(f"\ngcs-ilc exit {res['exit_code']}: {res['stderr_tail']}")
    if not opts.no_write:
        RESULTS.mkdir(parents=True, exist_ok=True)
        name = f"soak-{opts.backend}{'-' + opts.tag if opts.tag else ''}.json"
        (RESULTS / name).write_text(stored(res, a))
        print(f"\nwrote {RESULTS / name}")
    return 0 if res["exit_code"] == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
