"""Which MAVSDK call keeps memory: each of the mavsdk backend's per-trial calls in a loop.

    nice -n 10 python benchmarks/mavsdk_memory.py [--uploads 100] [--calls 3000] [--idle-s 60]
    nice -n 10 python benchmarks/mavsdk_memory.py --raw-datagrams 200000
    nice -n 10 python benchmarks/mavsdk_memory.py --retained 60 [--backend B] [--no-collect]
    python benchmarks/mavsdk_memory.py --freelist

Against a real-time ``sitl-mock`` (ideal vehicle, benchmarks/mockproc.py) on 127.0.0.1, one
``MavsdkLink`` connected as ``gcs-ilc fly --backend mavsdk`` connects; then, phase by phase,
the calls a trial makes, many times over: the mission upload of a 61-item trial
(``MissionRaw.upload_mission``) and its download, the offboard setpoint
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
free list (which a full collection empties).

``--freelist``: the blocks tracemalloc still counts at ``json/encoder.py`` after compact
``json.dumps`` of dicts of 100, 1000 and 5000 keys (the C encoder's (key, value) tuples, freed
into CPython's tuple free list, which keeps up to 2000 of each size), and after a
``gc.collect()``.
"""

from __future__ import annotations

import argparse
import ctypes
import os
import sys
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


def retained(trials: int, backend: str, collect: bool) -> int:
    """``--retained``: what a flight keeps per trial (see the module docstring)."""
    import gc
    import tempfile

    from gcs_ilc import runs
    from gcs_ilc.cli import main as gcs_ilc

    snaps = {}
    commit = runs.RunFolder.commit_trial

    def watched(self, result, state, progress):
        commit(self, result, state, progress)
        if result.trial == 2:
            tracemalloc.start(6)
        if result.trial in (8, trials - 1):
            if collect:
                gc.collect()
            snaps[result.trial] = tracemalloc.take_snapshot()

    runs.RunFolder.commit_trial = watched
    rate = "1000" if backend == "mavsdk" else "3000"
    mock, port = start_mock(["--lockstep", "--mission", MISSION, "--playback-rate-hz", rate])
    url = f"udpout://127.0.0.1:{port}" if backend == "mavsdk" else f"udpout:127.0.0.1:{port}"
    sets = ["vehicle.lockstep=true", "ilc.compensator=none"]
    sets += ["vehicle.transport=stream"] * (backend == "mavsdk")
    try:
        with tempfile.TemporaryDirectory() as tmp:
            args = ["fly", str(MISSION), "--connect", url, "--backend", backend, "--quiet"]
            args += ["--trials", str(trials), "--out", f"{tmp}/run"]
            rc = gcs_ilc(args + [x for s in sets for x in ("--set", s)])
    finally:
        runs.RunFolder.commit_trial = commit
        mock.terminate()
        mock.wait(10)
    if rc != 0 or len(snaps) < 2:
        print(f"gcs-ilc fly exit {rc}")
        return 1
    a, b = snaps[8], snaps[trials - 1]
    keep = [tracemalloc.Filter(False, tracemalloc.__file__)]
    a, b = a.filter_traces(keep), b.filter_traces(keep)
    total = sum(st.size for st in b.statistics("filename"))
    total -= sum(st.size for st in a.statistics("filename"))
    print(
        f"{backend}, load average {os.getloadavg()[0]:.1f}, collection before each snapshot: "
        f"{collect}; Python heap from trial 8 to {trials - 1}: {total / 1024:+.1f} kB"
    )
    for st in b.compare_to(a, "traceback")[:12]:
        print(f"{st.size_diff:+d} B in {st.count_diff:+d} blocks")
        for row in st.traceback.format()[-8:]:
            print("   ", row)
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
    ap.add_argument("--freelist", action="store_true", help="only the tuple free list's blocks")
    args = ap.parse_args()
    if args.freelist:
        return freelist()
    if args.raw_datagrams:
        return raw_feed(args.raw_datagrams)
    if args.retained:
        return retained(args.retained, args.backend, not args.no_collect)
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
        phase("MissionRaw upload + download, 61 items", args.uploads, upload)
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
