"""Which MAVSDK call keeps memory: each of the mavsdk backend's per-trial calls in a loop.

    nice -n 10 python benchmarks/mavsdk_memory.py [--uploads 100] [--calls 3000] [--idle-s 60]
    nice -n 10 python benchmarks/mavsdk_memory.py --raw-datagrams 200000
    nice -n 10 python benchmarks/mavsdk_memory.py --retained 60 [--backend B] [--no-collect]
    python benchmarks/mavsdk_memory.py --freelist
    nice -n 10 python benchmarks/mavsdk_memory.py --retained 120 --at 40,80 --backend pymavlink
    nice -n 10 python benchmarks/mavsdk_memory.py --growing 60 [--first 10] [--backend B]
    nice -n 10 python benchmarks/mavsdk_memory.py --recv-churn 200000 --recv recvfrom|recv_into
    nice -n 10 python benchmarks/mavsdk_memory.py --reader 60000
    nice -n 10 python benchmarks/mavsdk_memory.py --per-trial 250 --backend pymavlink
        [--prefill-numpy-cache] [--frames 6 --at 50,150,250] [--rows FILE] [--hard-exit]

Against a real-time ``sitl-mock`` (ideal vehicle, benchmarks/mockproc.py) on 127.0.0.1, one
``MavsdkLink`` connected as ``gcs-ilc fly --backend mavsdk`` connects; then, phase by phase,
the calls a trial makes, many times over: the mission upload of a 61-item trial and its
download (gcs-ilc's own transfer through ``MavlinkDirect`` since 2026-12-18; MAVSDK's
``MissionRaw`` before, whose figures BENCHMARKS.md keeps), the offboard setpoint
(``Offboard.set_position_ned``), a message sent through ``MavlinkDirect.send_message``
(TIMESYNC) and, idle, only the incoming messages (``MavlinkDirect`` subscriptions, the vehicle's
telemetry at its own rates). Per phase: how much the Python heap (tracemalloc, started after
the connect), glibc malloc's bytes in use (``mallinfo2().uordblks``: every native library's
allocations, libcmavsdk's included, and numpy's) and VmRSS grew, per call. Python's heap flat
while malloc's bytes in use grow is memory kept inside the native library by that call.

``--raw-datagrams N`` (no mock): N datagrams of 12-600 bytes handed to a ``raw://`` Mavsdk,
through mavsdk's ``pass_received_raw_bytes`` (a ctypes array type per call, garbage once the
collector runs) and through the link's ``_raw_feeder`` (one buffer), alternated: CPU seconds,
the objects the collector freed as unreachable during the pass (and at its end), malloc's
bytes in use and free, and VmRSS.

``--retained N``: one in-process lockstep ``gcs-ilc fly`` of N trials (MAVSDK stream by default)
against a ``sitl-mock --lockstep``, under tracemalloc (6 frames) from trial 2, with snapshots
after trials 8 and N-1 (a full ``gc.collect()`` before each unless ``--no-collect``): the
Python heap's change between them and the 12 allocation sites that grew most, with their
callers. A site that grows only without the collection holds memory through cyclic garbage or a
free list (which a full collection empties). ``--at K1,K2``: snapshots after those trials too;
per window the growth per 100 trials of the Python heap, pymalloc's blocks, malloc's bytes in
use and VmRSS (tracemalloc's own tables included), the sites of the last window.

``--growing N``: the same in-process flight without tracemalloc; after trial ``--first`` and
after trial N-1 (a full collection before each) the length of every container alive (the
collector's, and the untracked dicts and tuples they hold): those that grew by one item per 10
trials or more, and those new since that hold 20 or more, with the attribute that holds them.

``--recv-churn N``: a UDP reader thread's heap with ``recvfrom(65536)`` against ``recv_into``
one buffer (see :func:`recv_churn`).

``--reader N``: the pymavlink link's own UDP reader thread (``PymavlinkLink._reader`` on a
``udpin`` mavutil connection, no vehicle) fed N datagrams of 1-4 MAVLink 2 frames (a lockstep
step's reports: ATTITUDE, POSITION_TARGET_LOCAL_NED, GLOBAL_POSITION_INT, every 10th with a
HEARTBEAT) from a plain UDP socket, one at a time, each sent when the previous one's messages
reached the subscriber (as lockstep steps); the caller keeps every message of a "trial" of 300
datagrams, then drops them (as a trial record). Printed: the reader thread's CPU per datagram
(its own clock, ``pthread_getcpuclockid``), malloc's heap (bytes in use and free, all arenas)
and VmRSS every N/5 datagrams, and a SHA-256 of every message's type and bytes in the order
received (equal digests: the same messages in the same order). Run it on two trees to compare
their readers.

``--per-trial N``: the in-process lockstep flight sampled once per trial, when it is committed,
after a full collection (see :func:`per_trial`): Theil-Sen slopes per trial of malloc's bytes in
use and free, pymalloc's blocks, the collector's objects and RssAnon. ``--prefill-numpy-cache``
fills numpy's small-buffer cache first (:func:`fill_numpy_cache`); run it with
``GLIBC_TUNABLES=glibc.malloc.tcache_count=0`` for glibc's tcache off, and under ``heaptrack``
with ``--hard-exit`` (what is alive after the last trial is then its "leaked"; diff two lengths
with ``heaptrack_print -f LONG -d SHORT -l 1``).

``--freelist``: the blocks tracemalloc still counts at ``json/encoder.py`` after compact
``json.dumps`` of dicts of 100, 1000 and 5000 keys (the C encoder's (key, value) tuples, freed
into CPython's tuple free list, which keeps up to 2000 of each size), and after a
``gc.collect()``.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import os
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
from benchmarks.mockproc import start_mock  # noqa: E402

MISSION = ROOT / "tests" / "data" / "short.yaml"


class _MallInfo2(ctypes.Structure):
    _fields_ = [
        (n, ctypes.c_size_t)
        for n in (
            "arena",
            "ordblks",
            "smblks",
            "hblks",
            "hblkhd",
            "usmblks",
            "fsmblks",
            "uordblks",
            "fordblks",
            "keepcost",
        )
    ]


_libc = ctypes.CDLL("libc.so.6")
_MOCKS: list = []  # the mocks _fly started (ended before a --hard-exit)
_libc.mallinfo2.restype = _MallInfo2


def memory() -> dict:
    rss = next(
        int(line.split()[1])
        for line in Path("/proc/self/status").read_text().splitlines()
        if line.startswith("VmRSS")
    )
    return {
        "python_b": tracemalloc.get_traced_memory()[0],
        "malloc_b": _libc.mallinfo2().uordblks,
        "rss_kb": rss,
    }


def phase(name: str, calls: int, fn) -> dict:
    """Run ``fn`` ``calls`` times (a warm-up tenth first, not counted); the growth per call."""
    for _ in range(max(1, calls // 10)):
        fn()
    before, t = memory(), time.monotonic()
    for _ in range(calls):
        fn()
    after = memory()
    row = {
        "phase": name,
        "calls": calls,
        "s": round(time.monotonic() - t, 1),
        "python_b_per_call": (after["python_b"] - before["python_b"]) / calls,
        "malloc_b_per_call": (after["malloc_b"] - before["malloc_b"]) / calls,
        "rss_kb": (before["rss_kb"], after["rss_kb"]),
    }
    print(
        f"{name}: {calls} calls in {row['s']} s; per call: Python heap "
        f"{row['python_b_per_call']:+.1f} B, malloc in use {row['malloc_b_per_call']:+.1f} B; "
        f"RSS {before['rss_kb'] / 1024:.1f} -> {after['rss_kb'] / 1024:.1f} MiB",
        flush=True,
    )
    return row


def raw_feed(datagrams: int) -> int:
    """``--raw-datagrams``: mavsdk's raw-bytes call against the link's feeder."""
    import gc
    import random

    from mavsdk import ComponentType, Configuration, Mavsdk

    from gcs_ilc.link.mavsdk_link import _raw_feeder

    m = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    m.add_any_connection("raw://")
    rnd = random.Random(1)
    data = [bytes(rnd.randrange(12, 600)) for _ in range(5000)]
    feeds = {"mavsdk pass_received_raw_bytes": m.pass_received_raw_bytes, "_raw_feeder": None}
    feeds["_raw_feeder"] = _raw_feeder(m)
    try:
        for name in [*feeds, *feeds]:
            feed = feeds[name]
            for d in data[:500]:
                feed(d)
            gc.collect()
            before, t = memory(), time.process_time()
            collected = sum(g["collected"] for g in gc.get_stats())
            for k in range(datagrams):
                feed(data[k % len(data)])
            cpu = time.process_time() - t
            found = gc.collect() + sum(g["collected"] for g in gc.get_stats()) - collected
            time.sleep(2.0)  # MAVSDK parses on its own thread: let it catch up
            after = memory()
            free = _libc.mallinfo2().fordblks
            print(
                f"{name}: {datagrams} datagrams, {cpu:.2f} CPU s ({1e6 * cpu / datagrams:.1f} us "
                f"each), {found} unreachable objects; malloc in use "
                f"{(after['malloc_b'] - before['malloc_b']) / 1024:+.0f} kB, free {free / 1024:.0f}"
                f" kB; RSS {before['rss_kb'] / 1024:.1f} -> {after['rss_kb'] / 1024:.1f} MiB",
                flush=True,
            )
    finally:
        m.destroy()
    return 0


def retained(trials: int, backend: str, collect: bool, at: tuple[int, ...] = ()) -> int:
    """``--retained``: what a flight keeps per trial (see the module docstring)."""
    import gc

    snaps, sizes = {}, {}
    at = tuple(sorted({8, *at, trials - 1}))

    def after(trial: int) -> None:
        if trial == 2:
            tracemalloc.start(6)
        if trial in at:
            if collect:
                gc.collect()
            snaps[trial] = tracemalloc.take_snapshot()
            sizes[trial] = (
                tracemalloc.get_traced_memory()[0],
                sys.getallocatedblocks(),
                _libc.mallinfo2().uordblks,
                memory()["rss_kb"],
            )

    rc = _fly(trials, backend, after)
    if rc != 0 or len(snaps) < 2:
        print(f"gcs-ilc fly exit {rc}")
        return 1
    print(
        f"{backend}, load average {os.getloadavg()[0]:.1f}, collection before each snapshot: "
        f"{collect}"
    )
    keep = [tracemalloc.Filter(False, tracemalloc.__file__)]
    for k0, k1 in zip(at, at[1:], strict=False):
        (h0, b0, m0, r0), (h1, b1, m1, r1) = sizes[k0], sizes[k1]
        per = 100 / (k1 - k0)
        print(
            f"trials {k0} -> {k1}, per 100 trials: Python heap {per * (h1 - h0) / 1024:+.1f} kB, "
            f"pymalloc blocks {per * (b1 - b0):+.0f}, malloc in use {per * (m1 - m0) / 1024:+.1f}"
            f" kB, RSS {per * (r1 - r0):+.0f} kB"
        )
    a, b = snaps[at[-2]].filter_traces(keep), snaps[at[-1]].filter_traces(keep)
    total = sum(st.size for st in b.statistics("filename"))
    total -= sum(st.size for st in a.statistics("filename"))
    print(f"Python heap from trial {at[-2]} to {at[-1]}: {total / 1024:+.1f} kB; the sites:")
    for st in b.compare_to(a, "traceback")[:12]:
        print(f"{st.size_diff:+d} B in {st.count_diff:+d} blocks")
        for row in st.traceback.format()[-8:]:
            print("   ", row)
    return 0


def _fly(trials: int, backend: str, after_trial) -> int:
    """One in-process lockstep ``gcs-ilc fly`` of ``trials`` trials against a ``sitl-mock
    --lockstep`` (MAVSDK: stream transport), ``after_trial(k)`` called once trial k is committed;
    its exit code."""
    import tempfile

    from gcs_ilc import runs
    from gcs_ilc.cli import main as gcs_ilc

    commit = runs.RunFolder.commit_trial

    def watched(self, result, state, progress):
        commit(self, result, state, progress)
        after_trial(result.trial)

    runs.RunFolder.commit_trial = watched
    rate = "1000" if backend == "mavsdk" else "3000"
    # the mock without a preloaded allocator tracer (heaptrack): that is this process's
    env = {k: v for k, v in os.environ.items() if k != "LD_PRELOAD"}
    mock, port = start_mock(
        ["--lockstep", "--mission", MISSION, "--playback-rate-hz", rate], env=env
    )
    _MOCKS.append(mock)
    url = f"udpout://127.0.0.1:{port}" if backend == "mavsdk" else f"udpout:127.0.0.1:{port}"
    sets = ["vehicle.lockstep=true", "ilc.compensator=none"]
    sets += ["vehicle.transport=stream"] * (backend == "mavsdk")
    try:
        with tempfile.TemporaryDirectory() as tmp:
            args = ["fly", str(MISSION), "--connect", url, "--backend", backend, "--quiet"]
            args += ["--trials", str(trials), "--out", f"{tmp}/run"]
            return gcs_ilc(args + [x for s in sets for x in ("--set", s)])
    finally:
        runs.RunFolder.commit_trial = commit
        mock.terminate()
        mock.wait(10)


def _sizes() -> dict[int, tuple[object, int]]:
    """Every container the collector tracks, and the untracked ones they refer to (a dict or
    tuple of atomic values only, which the collector leaves alone): id -> (object, length)."""
    import collections
    import gc

    kinds = (list, dict, set, tuple, bytearray, collections.deque, collections.OrderedDict)
    tracked = gc.get_objects()
    out = {id(o): (o, len(o)) for o in tracked if isinstance(o, kinds)}
    for o in tracked:
        for r in gc.get_referents(o):
            if isinstance(r, kinds) and id(r) not in out:
                out[id(r)] = (r, len(r))
    return out


def _name(o, depth: int = 3) -> str:
    """Where a container hangs: the attribute or key names of its referrers, ``depth`` up."""
    import gc
    import types

    path, cur = [], o
    for _ in range(depth):
        holders = [
            r
            for r in gc.get_referrers(cur)
            if not isinstance(r, types.FrameType)
            and r is not path
            and type(r) is not list
            or (type(r) is list and r is not path and len(r) < 10_000)
        ]
        found = None
        for r in holders:
            if isinstance(r, dict):
                key = next((k for k, v in r.items() if v is cur), None)
                if key is not None:
                    found = (r, f"[{key!r}]")
                    break
        if found is None:
            break
        path.append(found[1])
        owner = next(
            (x for x in gc.get_referrers(found[0]) if getattr(x, "__dict__", None) is found[0]),
            None,
        )
        if owner is not None:
            path[-1] = f"{type(owner).__module__}.{type(owner).__qualname__}.{str(found[1])[2:-2]}"
            break
        cur = found[0]
    return " <- ".join(path) or "?"


def growing(trials: int, backend: str, first: int) -> int:
    """``--growing N``: the containers (lists, dicts, sets, tuples, deques, bytearrays) alive
    both after trial ``first`` and after trial N-1 (full collection before each) whose length
    grew by at least one per 10 trials in between, and the containers new since trial ``first``
    that hold 20 items or more. No tracemalloc: a trial costs what it costs in a soak."""
    import gc

    seen: dict[int, dict] = {}

    def after(k: int) -> None:
        if k in (first, trials - 1):
            gc.collect()
            seen[k] = _sizes()

    rc = _fly(trials, backend, after)
    if rc != 0 or len(seen) < 2:
        print(f"gcs-ilc fly exit {rc}")
        return 1
    a, b = seen[first], seen[trials - 1]
    span = trials - 1 - first
    print(
        f"{backend}, load average {os.getloadavg()[0]:.1f}; containers tracked after trial "
        f"{first}: {len(a)}, after trial {trials - 1}: {len(b)}"
    )
    rows = []
    for key, (o, n) in b.items():
        old = a.get(key)
        if old is not None and old[0] is o:
            if (n - old[1]) * 10 >= span:
                rows.append((n - old[1], n, o, "grew"))
        elif n >= 20:
            rows.append((n, n, o, "new"))
    rows.sort(key=lambda r: -r[0])
    print(f"{len(rows)} grew by >= {span / 10:g} items or are new with >= 20 items:")
    for d, n, o, how in rows[:25]:
        print(f"  {how} {d:+d} -> {n} items: {type(o).__qualname__} at {_name(o)}")
    return 0


#: numpy's data cache (numpy/_core/src/multiarray/alloc.cpp): per thread, freed array buffers
#: of fewer than NPY_CACHE_BUCKETS bytes are kept, NPY_CACHE_PER_BUCKET of each byte size, for
#: the next array of that size; malloc counts them in use, tracemalloc no longer does
NPY_CACHE_BUCKETS, NPY_CACHE_PER_BUCKET = 1024, 7


def fill_numpy_cache() -> int:
    """Fill this thread's numpy data cache: NPY_CACHE_PER_BUCKET buffers of every byte size
    1 .. NPY_CACHE_BUCKETS - 1, allocated together and freed; malloc's bytes in use it added."""
    before = _libc.mallinfo2().uordblks
    for size in range(1, NPY_CACHE_BUCKETS):
        held = [np.empty(size, np.uint8) for _ in range(NPY_CACHE_PER_BUCKET)]
        del held
    return _libc.mallinfo2().uordblks - before


def per_trial(
    trials: int,
    backend: str,
    first: int,
    frames: int,
    at: tuple[int, ...],
    rows_to=None,
    hard_exit=None,
    prefill=False,
) -> int:
    """``--per-trial N``: one in-process lockstep flight sampled at the same point of every
    trial (once it is committed), after a full ``gc.collect()`` (which also empties CPython's
    free lists), so that neither garbage nor free lists nor the phase of a trial in progress
    moves the figures: malloc's bytes in use and free (all arenas), pymalloc's blocks, the
    collector's objects and RssAnon; Theil-Sen slopes per trial from trial ``first``. With
    ``--frames F`` (> 0) under tracemalloc from trial 2, snapshots after the trials ``--at``
    (grouped by traceback, the growth between the last two) and malloc's bytes split: what
    Python's allocators took from malloc (blocks above pymalloc's 512 B, and numpy's data),
    tracemalloc's own tables, and the rest (native libraries)."""
    import gc

    from scipy.stats import theilslopes

    snaps = {}
    rows_to = rows_to or os.path.join(tempfile.gettempdir(), f"per-trial-{os.getpid()}.jsonl")
    Path(rows_to).unlink(missing_ok=True)
    at = tuple(sorted(set(at))) if frames else ()
    if prefill:
        fill_numpy_cache()
    numpy_domain = 389047  # numpy's tracemalloc domain for array data

    def python_malloc(snap) -> int:
        return sum(t.size for t in snap.traces if t.domain == numpy_domain or t.size > 512)

    def after(k: int) -> None:
        if frames and k == 2:
            tracemalloc.start(frames)
        gc.collect()
        mi = _libc.mallinfo2()
        status = dict(
            (key, int(v.split()[0]))
            for key, _, v in (r.partition(":") for r in open("/proc/self/status"))
            if key in ("RssAnon", "VmRSS")
        )
        row = dict(
            trial=k,
            malloc_in_use=mi.uordblks,
            malloc_free=mi.fordblks,
            mmapped=mi.hblkhd,
            blocks=sys.getallocatedblocks(),
            gc_objects=len(gc.get_objects()),
            rss_anon_kb=status["RssAnon"],
        )
        if tracemalloc.is_tracing():
            row["traced"] = tracemalloc.get_traced_memory()[0]
            row["tracemalloc_tables"] = tracemalloc.get_tracemalloc_memory()
            if k in at:
                snap = tracemalloc.take_snapshot()
                snaps[k] = snap
                row["python_malloc"] = python_malloc(snap)
        with open(rows_to, "a") as f:  # on file, not kept: the probe adds nothing per trial
            f.write(json.dumps(row) + "\n")
        if hard_exit and k == trials - 1:
            # under heaptrack: what is alive now is what it reports as leaked (no teardown)
            sys.stdout.flush()
            for mock in _MOCKS:
                mock.terminate()
                mock.wait(10)
            os._exit(0)

    rc = _fly(trials, backend, after)
    if rc != 0:
        print(f"gcs-ilc fly exit {rc}")
        return 1
    rows = [json.loads(line) for line in Path(rows_to).read_text().splitlines()]
    print(
        f"{backend}, {trials} trials, load average {os.getloadavg()[0]:.1f}; sampled after "
        f"every trial's commit and a full collection; slopes from trial {first}:"
    )
    fit = [r for r in rows if r["trial"] >= first]
    for key in rows[-1]:
        got = [(r["trial"], r[key]) for r in fit if key in r]
        if key == "trial" or len(got) < 3:
            continue
        x, y = (np.asarray(v, float) for v in zip(*got, strict=True))
        slope = theilslopes(y, x)[0]
        print(f"  {key}: {int(y[0])} -> {int(y[-1])}, {slope:+.1f} a trial")
    if len(snaps) >= 2:
        ks = sorted(snaps)
        a, b = snaps[ks[-2]], snaps[ks[-1]]
        # neither tracemalloc's own nor this probe's sampling (innermost frame)
        keep = [
            tracemalloc.Filter(False, tracemalloc.__file__),
            tracemalloc.Filter(False, __file__),
        ]
        r0 = next(r for r in rows if r["trial"] == ks[-2])
        r1 = next(r for r in rows if r["trial"] == ks[-1])
        n = ks[-1] - ks[-2]
        print(f"trials {ks[-2]} -> {ks[-1]}, per trial:")
        for key in ("malloc_in_use", "traced", "python_malloc", "tracemalloc_tables"):
            print(f"  {key}: {(r1[key] - r0[key]) / n:+.1f} B")
        native = (
            (r1["malloc_in_use"] - r0["malloc_in_use"])
            - (r1["python_malloc"] - r0["python_malloc"])
            - (r1["tracemalloc_tables"] - r0["tracemalloc_tables"])
        )
        print(f"  the rest of malloc in use (native): {native / n:+.1f} B")
        print("the sites that grew most (traceback):")
        for st in b.filter_traces(keep).compare_to(a.filter_traces(keep), "traceback")[:15]:
            print(f"{st.size_diff:+d} B in {st.count_diff:+d} blocks ({st.size} B now)")
            for line in st.traceback.format()[-2 * frames :]:
                print("   ", line)
    return 0


def recv_churn(datagrams: int, how: str) -> int:
    """``--recv-churn N --recv HOW``: N datagrams of 40-700 bytes over loopback read by a
    second thread (its own malloc arena, as a link's reader thread) with ``recvfrom(65536)``
    (CPython allocates 64 KiB and shrinks it to the datagram: the rest of the 64 KiB goes
    back to malloc behind the small block) or ``recv_into`` one reused buffer and a copy of the
    datagram's size; the reader keeps the latest datagram of each of 12 kinds and the last 300
    (as the latest message of each type and a subscription queue keep messages). Printed:
    malloc's bytes in use and free, and VmRSS, every N/5 datagrams."""
    import collections
    import random
    import socket
    import threading

    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rnd = random.Random(1)
    sizes = [rnd.randrange(40, 700) for _ in range(4096)]
    got, done = [0], threading.Event()

    def reader():
        latest, recent = {}, collections.deque(maxlen=300)
        buf = bytearray(65536)
        view = memoryview(buf)
        while got[0] < datagrams:
            if how == "recvfrom":
                data, _ = rx.recvfrom(65536)
            else:
                n, _ = rx.recvfrom_into(buf)
                data = bytes(view[:n])
            latest[data[0] % 12] = data
            recent.append(data)
            got[0] += 1
        done.set()

    t = threading.Thread(target=reader, daemon=True)
    t.start()
    mark = datagrams // 5
    print(f"{how}: load average {os.getloadavg()[0]:.1f}")
    for k in range(datagrams):
        while k - got[0] > 200:  # never more in the socket than it holds
            time.sleep(0.0005)
        tx.sendto(bytes([k % 251]) * sizes[k % len(sizes)], rx.getsockname())
        if (k + 1) % mark == 0:
            while got[0] < k + 1 - 200:
                time.sleep(0.001)
            mi = _libc.mallinfo2()
            print(
                f"  {k + 1} datagrams: malloc in use {mi.uordblks / 1024:.0f} kB, free "
                f"{mi.fordblks / 1024:.0f} kB, RSS {memory()['rss_kb']} kB",
                flush=True,
            )
    done.wait(10)
    return 0


def reader(datagrams: int) -> int:
    """``--reader N`` (see the module docstring)."""
    import hashlib

    from gcs_ilc.link.mav import mavutil
    from tests.link.udp_reader import udp_reader

    mavlink = mavutil.mavlink
    enc = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    kinds = ("ATTITUDE", "POSITION_TARGET_LOCAL_NED", "GLOBAL_POSITION_INT", "HEARTBEAT")

    def step(k: int) -> tuple[bytes, int]:
        t_ms = 100 * k
        frames = [
            mavlink.MAVLink_attitude_message(t_ms, 0.0, 0.0, (k % 628) / 100, 0.0, 0.0, 0.1),
            mavlink.MAVLink_position_target_local_ned_message(
                t_ms, 1, 0b100111111111, 0, 0, 0, 0, 0, 0, 0, 0, 0, (k % 314) / 100, 0
            ),
        ]
        if k % 2:
            frames.append(
                mavlink.MAVLink_global_position_int_message(t_ms, 0, 0, 0, 0, 0, 0, 0, k % 36000)
            )
        if k % 10 == 0:
            frames.append(mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3))
        return b"".join(bytes(m.pack(enc)) for m in frames), len(frames)

    digest = hashlib.sha256()
    with udp_reader(*kinds) as (send, q, thread):
        clock = time.pthread_getcpuclockid(thread.ident)
        kept: list = []
        mark = datagrams // 5
        print(f"load average {os.getloadavg()[0]:.1f}; {datagrams} datagrams")
        cpu0, start = time.clock_gettime(clock), time.monotonic()
        for k in range(datagrams):
            data, frames = step(k)
            send(data)
            for _ in range(frames):
                msg = q.get(timeout=5.0)
                digest.update(msg.get_type().encode() + bytes(msg.get_msgbuf()))
                kept.append(msg)
            if (k + 1) % 300 == 0:
                kept = []
            if (k + 1) % mark == 0:
                cpu = time.clock_gettime(clock) - cpu0
                mi = _libc.mallinfo2()
                print(
                    f"  {k + 1} datagrams: reader CPU {1e6 * cpu / (k + 1):.1f} us a datagram, "
                    f"malloc in use {mi.uordblks / 1024:.0f} kB, free {mi.fordblks / 1024:.0f} "
                    f"kB, RSS {memory()['rss_kb']} kB ({time.monotonic() - start:.0f} s)",
                    flush=True,
                )
    print(f"messages in order: sha256 {digest.hexdigest()[:16]}")
    return 0


def freelist() -> int:
    """``--freelist`` (see the module docstring)."""
    import gc
    import json

    tracemalloc.start(1)

    def at_encoder() -> int:
        stats = tracemalloc.take_snapshot().statistics("lineno")
        return sum(st.count for st in stats if "json/encoder.py" in str(st.traceback[0]))

    for n in (100, 1000, 5000):
        json.dumps({f"k{j}": j for j in range(n)})
        kept = at_encoder()
        gc.collect()
        print(f"{n} keys: {kept} blocks kept at json/encoder.py, {at_encoder()} after gc.collect()")
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--uploads", type=int, default=100)
    ap.add_argument("--calls", type=int, default=3000)
    ap.add_argument("--idle-s", type=float, default=60.0)
    ap.add_argument("--raw-datagrams", type=int, help="only the raw-bytes comparison, N each")
    ap.add_argument("--retained", type=int, metavar="N", help="only an N-trial flight's growth")
    ap.add_argument("--backend", choices=("mavsdk", "pymavlink"), default="mavsdk")
    ap.add_argument("--no-collect", action="store_true", help="with --retained")
    ap.add_argument(
        "--at",
        default="",
        help="with --retained: more trials to take a snapshot after (comma-separated); the "
        "growth per 100 trials between each two, the sites of the last window",
    )
    ap.add_argument("--freelist", action="store_true", help="only the tuple free list's blocks")
    ap.add_argument(
        "--growing", type=int, metavar="N", help="only the containers that grow over N trials"
    )
    ap.add_argument("--first", type=int, default=10, help="with --growing: the first snapshot")
    ap.add_argument("--recv-churn", type=int, metavar="N", help="only the UDP reader's heap")
    ap.add_argument("--recv", choices=("recvfrom", "recv_into"), default="recvfrom")
    ap.add_argument("--reader", type=int, metavar="N", help="only the link's UDP reader")
    ap.add_argument("--per-trial", type=int, metavar="N", help="only N trials, each sampled")
    ap.add_argument(
        "--hard-exit",
        action="store_true",
        help="with --per-trial: os._exit after the last trial's sample (under heaptrack: what "
        "is alive then is reported as leaked)",
    )
    ap.add_argument(
        "--prefill-numpy-cache",
        action="store_true",
        help="with --per-trial: fill numpy's small-buffer cache before the flight",
    )
    ap.add_argument("--rows", help="with --per-trial: every trial's sample to this file")
    ap.add_argument("--frames", type=int, default=0, help="with --per-trial: tracemalloc frames")
    args = ap.parse_args()
    if args.per_trial:
        at = tuple(int(k) for k in args.at.split(",") if k)
        return per_trial(
            args.per_trial,
            args.backend,
            args.first,
            args.frames,
            at,
            args.rows,
            args.hard_exit,
            args.prefill_numpy_cache,
        )
    if args.reader:
        return reader(args.reader)
    if args.freelist:
        return freelist()
    if args.raw_datagrams:
        return raw_feed(args.raw_datagrams)
    if args.recv_churn:
        return recv_churn(args.recv_churn, args.recv)
    if args.growing:
        return growing(args.growing, args.backend, args.first)
    if args.retained:
        at = tuple(int(k) for k in args.at.split(",") if k)
        return retained(args.retained, args.backend, not args.no_collect, at)
    from gcs_ilc.link.mavsdk_link import MavsdkLink

    mock, port = start_mock(["--mission", MISSION])
    link = MavsdkLink(f"udpout://127.0.0.1:{port}", transport="upload", lockstep=False)
    try:
        link.connect()
        print(f"load average {os.getloadavg()[0]:.1f}; connected to sitl-mock on port {port}")
        tracemalloc.start(1)
        commands = 10.0 + 20.0 * np.sin(np.arange(61) / 5.0)
        items = link._items(commands)
        step = [0]

        def idle():
            time.sleep(0.1)

        def upload():
            link.upload_mission(items)
            link.download_mission()

        def setpoint():
            step[0] += 1
            link._send_setpoint(float(step[0] % 360))

        def timesync():
            link._send("timesync", 0, time.monotonic_ns())

        phase(f"idle {args.idle_s:g} s (incoming messages only)", int(10 * args.idle_s), idle)
        phase("mission upload + download, 61 items (MavlinkDirect)", args.uploads, upload)
        phase("Offboard.set_position_ned", args.calls, setpoint)
        phase("MavlinkDirect.send_message (TIMESYNC)", args.calls, timesync)
        top = tracemalloc.take_snapshot().statistics("lineno")[:5]
        print("largest Python allocation sites now:")
        for st in top:
            print(f"  {st.size / 1024:.0f} kB in {st.count} blocks: {st.traceback[0]}")
    finally:
        link.close()
        mock.terminate()
        mock.wait(10)
    return 0


if __name__ == "__main__":
    sys.exit(main())
