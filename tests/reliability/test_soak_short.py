"""Soak, CI-sized: what a campaign writes per trial does not grow with the trial's index.

benchmarks/soak.py flies 1000 lockstep trials and measures memory and time; here the run
folder's writes are counted (not timed) over a 40-trial campaign: each commit writes its own
trial's files once and the state, never an earlier trial's file nor run.json, and its bytes stay
the same at trial 39 as at trial 1 but for the 17 bytes per trial the state must carry
(state.npz is rewritten whole at each commit: 22 kB at trial 1000)."""

from __future__ import annotations

import gc
import json
import os
import sys
import tracemalloc
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gcs_ilc import runs
from gcs_ilc.cli import main
from tests.sitl.mockproc import start_mock

ROOT = Path(__file__).resolve().parents[2]
SHORT = ROOT / "tests" / "data" / "short.yaml"
TRIALS = 40
#: what state.npz gains per trial: that trial's error norm (float64), convergence flag (bool)
#: and law-term count (int64), which resume needs (the rest of the state has a fixed size)
STATE_BYTES_PER_TRIAL = 8 + 1 + 8


def test_run_folder_writes_per_trial_do_not_grow_with_the_trial_index(tmp_path, monkeypatch):
    writes: list[tuple[str, int]] = []  # (name inside the run folder, bytes), in order
    atomic_write = runs._atomic_write

    def counting(path, data):
        path = Path(path)
        writes.append(
            (f"trials/{path.name}" if path.parent.name == "trials" else path.name, len(data))
        )
        atomic_write(path, data)

    monkeypatch.setattr(runs, "_atomic_write", counting)
    monkeypatch.setattr(os, "fsync", lambda fd: None)  # durability is not what is counted here
    out = tmp_path / "run"
    args = ["simulate", str(SHORT), "--trials", str(TRIALS), "--out", str(out), "--quiet"]
    assert main([*args, "--set", "ilc.compensator=none"]) == 0

    times = Counter(name for name, _ in writes)
    for k in range(TRIALS):  # each trial's files are written once: never rewritten later
        assert times[f"trials/{k:04d}.npz"] == 1 and times[f"trials/{k:04d}.json"] == 1
    assert len([n for n in times if n.startswith("trials/")]) == 2 * TRIALS
    assert times["state.npz"] == TRIALS  # the commit point, once per trial
    assert times["run.json"] <= 3  # created, running, done: not once per trial

    def sizes(name_of):
        return [next(b for n, b in writes if n == name_of(k)) for k in range(TRIALS)]

    npz = sizes(lambda k: f"trials/{k:04d}.npz")
    assert len(set(npz)) == 1, npz  # the same arrays of the same 61 samples
    summary = sizes(lambda k: f"trials/{k:04d}.json")
    assert max(summary) - min(summary) <= 32, summary  # the digits of error_norm and duration_s
    state = [b for n, b in writes if n == "state.npz"]
    # less those 17 bytes a trial, the state's size stays put once its window of recent errors
    # is full (the first trials), up to the digits of its JSON meta (4 bytes a character)
    fixed = [b - STATE_BYTES_PER_TRIAL * k for k, b in enumerate(state)][4:]
    assert max(fixed) - min(fixed) <= 4 * 32, fixed


# --- what a trial leaves for the garbage collector ----------------------------------------
# A long campaign must not pile up cyclic garbage per trial: the collector's oldest generation
# is collected seldom, and what waits for it grew the soak's heap (BENCHMARKS.md, Soak: the
# indented JSON of each trial's summary, and MAVSDK's per-datagram ctypes types). Counted, not
# timed: with the collector off, the unreachable objects a campaign of many trials leaves
# equal those of a campaign of few, once the imports' own garbage is gone (a first campaign).


def _json_containers(inner):
    """Lists, tuples and dicts of ``inner`` (a named function: hypothesis 6.177 judges a
    multi-line lambda as not using its argument and warns, which fails the test)."""
    keys = st.text() | st.integers() | st.floats() | st.booleans() | st.none()
    return st.lists(inner) | st.tuples(inner, inner) | st.dictionaries(keys, inner)


json_docs = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(),
    _json_containers,
    max_leaves=30,
)


@settings(max_examples=100, deadline=None)
@given(json_docs)
def test_run_folder_json_is_json_dumps_indent_2_byte_for_byte(doc):
    assert runs.json_text(doc) == json.dumps(doc, indent=2)


def test_run_folder_json_refuses_what_json_dumps_refuses():
    for doc in (object(), {(1, 2): 3}, [np.int64(1)]):
        with pytest.raises(TypeError):
            json.dumps(doc, indent=2)
        with pytest.raises(TypeError):
            runs.json_text(doc)


def _garbage(args: list[str]) -> int:
    """The unreachable objects ``gcs-ilc ARGS`` leaves with the collector off."""
    gc.collect()
    gc.disable()
    try:
        assert main(args) == 0
    finally:
        found = gc.collect()
        gc.enable()
    return found


FEW, MANY = 2, 6  # trials of the two campaigns compared


def _left_per_campaign(tmp_path, command) -> list[int]:
    """Garbage of campaigns of 1 (the imports' own), FEW and MANY trials:
    ``command(out, trials)``."""
    return [_garbage(command(tmp_path / f"run{n}", n)) for n in (1, FEW, MANY)]


def _assert_none_per_trial(few: int, many: int) -> None:
    """Garbage per trial shows as at least MANY - FEW objects more; a flight over a socket can
    leave an object or two once, as its timing goes (a retry: 1191 against 1190 once on a
    busy machine), which is not per trial."""
    per_trial = (many - few) / (MANY - FEW)
    assert per_trial < 1, f"{per_trial:.1f} unreachable objects left per trial ({few}, {many})"


def test_a_simulated_campaign_leaves_no_garbage_per_trial(tmp_path):
    def simulate(out, trials):
        return ["simulate", str(SHORT), "--trials", str(trials), "--out", str(out), "--quiet"]

    _, few, many = _left_per_campaign(tmp_path, simulate)
    _assert_none_per_trial(few, many)


@pytest.mark.sitl
@pytest.mark.parametrize(
    "backend, transport",
    [("pymavlink", "upload"), ("mavsdk", "stream")],
)
def test_a_lockstep_flight_leaves_no_garbage_per_trial(tmp_path, backend, transport):
    if backend == "mavsdk":
        pytest.importorskip("mavsdk")
    mocks = []

    def fly(out, trials):
        mock = start_mock("--lockstep", "--mission", str(SHORT), trace=False)
        mocks.append(mock)
        url = mock.url_for_mavsdk if backend == "mavsdk" else mock.url_for_pymavlink
        return ["fly", str(SHORT), "--connect", url, "--backend", backend, "--out", str(out)] + [
            "--quiet", "--trials", str(trials), "--set", "vehicle.lockstep=true",
            "--set", f"vehicle.transport={transport}", "--set", "ilc.compensator=none",
        ]  # fmt: skip

    try:
        _, few, many = _left_per_campaign(tmp_path, fly)
    finally:
        for mock in mocks:
            mock.stop()
    _assert_none_per_trial(few, many)


def test_a_closed_link_keeps_no_queue_of_an_ended_subscription():
    """The reader keeps its subscribers' queues per message kind until the subscriptions
    change; the next message rebuilds them. A subscription that ended after the last message
    before close stayed in them with its queue (7 objects more with the link's garbage, as the
    flight's timing went: 1204 against 1197, the lockstep flight's check above failed at 1.8
    a trial). Closing the link drops them."""
    from gcs_ilc.link.pymavlink_link import PymavlinkLink

    link = PymavlinkLink("udpin:127.0.0.1:0")
    with link._subscribe("ATTITUDE", "HEARTBEAT") as q:
        assert link._subscribed("ATTITUDE") == (q,)  # as the reader's dispatch of a message
    link.close()
    kept = link._kind_queues[1].values()
    assert not any(q in queues for queues in kept)


def test_mavsdk_raw_bytes_are_fed_without_a_ctypes_type_per_datagram():
    """mavsdk's ``pass_received_raw_bytes`` makes an array type per datagram length (garbage
    once the collector runs); the link's feeder hands the same bytes over from one buffer."""
    pytest.importorskip("mavsdk")
    from mavsdk import ComponentType, Configuration, Mavsdk

    from gcs_ilc.link.mavsdk_link import _raw_feeder

    m = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    try:
        m.add_any_connection("raw://")
        datagrams = [bytes([0xFD]) + bytes(n) for n in range(20, 120)]  # 100 lengths
        feed = _raw_feeder(m)
        assert feed != m.pass_received_raw_bytes  # this mavsdk has what the feeder needs
        for name, fn in (("feeder", feed), ("mavsdk", m.pass_received_raw_bytes)):
            gc.collect()
            gc.disable()
            try:
                for d in datagrams:
                    fn(d)
            finally:
                left = gc.collect()
                gc.enable()
            if name == "feeder":
                assert left == 0
            else:  # the wrapper's: what the feeder avoids (shows the count sees it)
                assert left >= len(datagrams)
    finally:
        m.destroy()


# --- the UDP reader's allocations per datagram --------------------------------------------
# ``sock.recvfrom(65535)`` allocates 64 KiB for every call (the failed ones as well) and
# shrinks it to the datagram; the batched reader kept the last datagram alive while the next
# call allocated, and the soak's malloc heap grew with free space (BENCHMARKS.md, Soak,
# 2026-12-18 03:49). The reader now reads into one buffer. Checked without timing: the traced
# peak above what is kept over 40 datagrams, which each such call raises by 64 KiB.
def test_udp_reader_allocates_no_datagram_sized_buffer_per_read():
    from tests.link.udp_reader import READER_KINDS, step_frames, udp_reader

    with udp_reader(*READER_KINDS) as (send, q, _):
        send(b"".join(step_frames(0)))
        got = [q.get(timeout=5.0) for _ in range(3)]  # the reader is in its loop
        tracemalloc.start(1)
        try:
            tracemalloc.reset_peak()
            for k in range(1, 41):
                send(b"".join(step_frames(k)))
                got += [q.get(timeout=5.0) for _ in range(3)]
            current, peak = tracemalloc.get_traced_memory()
        finally:
            tracemalloc.stop()
    assert len(got) == 123
    assert peak - current < 32 * 1024, (peak, current)  # 64 KiB per recvfrom before


# --- what a campaign keeps per trial --------------------------------------------------------
# The soak's memory growth (BENCHMARKS.md, Soak, 2026-12-18 06:49) is bounded caches filling
# (numpy's small-buffer cache, glibc's tcache, CPython's free lists and its type attribute
# cache) and the learning state's per-trial history, which resume needs: one error norm (a
# float object), a convergence flag and a law-term count (shared objects) and a slot in each
# of the three tuples, 48 bytes a trial. Counted, not timed: the live Python heap at the
# commits of two trials, after a full collection (which also empties the free lists) and with
# the type attribute cache emptied (its 4096 entries keep the attribute-name strings numpy and
# scipy build per call, e.g. ``getattr(xp, f"atleast_{ndim}d")``: +180 to +330 B a trial until
# it is full). Beside the history it must not grow by an object a trial.
HISTORY_BYTES_PER_TRIAL = 24 + 3 * 8  # the norm's float object, three tuple slots


def _history_bytes(state) -> int:
    rows = (state.norms, state.converged, state.law_terms)
    return sum(map(sys.getsizeof, rows)) + sum(map(sys.getsizeof, state.norms))


def _live_python_heap() -> int:
    gc.collect()
    sys._clear_type_cache()
    return tracemalloc.get_traced_memory()[0]


def test_a_campaign_keeps_per_trial_only_its_learning_history(tmp_path, monkeypatch):
    # from trial 21 on the history's tuples are longer than CPython's tuple free lists take
    # (20 items), so neither count holds a tuple reused from memory allocated before tracing
    first, last = 21, 81
    seen: dict[int, tuple[int, int]] = {}
    commit = runs.RunFolder.commit_trial

    def watched(self, result, state, progress):
        commit(self, result, state, progress)
        if result.trial in (first, last):
            seen[result.trial] = (_live_python_heap(), _history_bytes(state))

    monkeypatch.setattr(runs.RunFolder, "commit_trial", watched)
    monkeypatch.setattr(os, "fsync", lambda fd: None)
    out = tmp_path / "run"
    args = ["simulate", str(SHORT), "--trials", str(last + 1), "--out", str(out), "--quiet"]
    gc.collect()  # the free lists emptied: what the campaign allocates from here on is traced
    tracemalloc.start(1)
    try:
        assert main([*args, "--set", "ilc.compensator=none"]) == 0
    finally:
        tracemalloc.stop()
    (heap0, hist0), (heap1, hist1) = seen[first], seen[last]
    trials = last - first
    assert hist1 - hist0 == HISTORY_BYTES_PER_TRIAL * trials
    beside = (heap1 - heap0) - (hist1 - hist0)
    # a few hundred bytes either way are the order of the tests before this one (-7.5 B and
    # +9.3 B a trial over 30 trials); one object kept a trial is 32 B or more
    assert beside < 16 * trials, f"{beside / trials:+.1f} B a trial beside the history"


# --- the soak's own probe -------------------------------------------------------------------
# benchmarks/soak.py --tracemalloc runs a probe inside gcs-ilc's process that counts the trials
# in gcs-ilc's events file (1.32 kB a trial). Until 2026-12-18 it read the whole file at every
# sample: one buffer the file's size, a little larger each trial, which malloc placed in its
# main heap (its mmap threshold near 2.4 MB since the import of pymavlink's dialect) and which
# grew the heap 132 kB every 100 trials past trial ~500: the "RSS growth" those soaks measured
# (BENCHMARKS.md, Soak, 2026-12-18 09:49). Counted, not timed: a read allocates what the file
# gained, not the file.
def test_the_soak_probe_reads_only_what_the_events_file_gained(tmp_path):
    from benchmarks.soak import TrialCount

    events = tmp_path / "events.jsonl"
    trial = json.dumps({"event": "trial", "trial": 0, "notes": "x" * 1300}) + "\n"
    phase = json.dumps({"event": "phase", "phase": "resting", "trial": 1}) + "\n"
    events.write_text(trial * 500)
    size = events.stat().st_size

    def peak_of(count) -> tuple[int, int]:
        tracemalloc.start(1)
        try:
            tracemalloc.reset_peak()
            n = count()
            current, peak = tracemalloc.get_traced_memory()
        finally:
            tracemalloc.stop()
        return n, peak - current

    count, whole = TrialCount(events), TrialCount(events, whole=True)
    assert count() == 500 and whole() == 500
    with open(events, "a") as f:
        f.write(trial + phase + trial[:40])  # one trial more, and the next one's line half written
    n, read = peak_of(count)
    assert n == 501
    assert read < 16 * 1024, read
    _, read_whole = peak_of(whole)  # the probe before: the whole file, every sample
    assert read_whole > size
    with open(events, "a") as f:
        f.write(trial[40:])  # the half-written line completed
    assert count() == 502


# benchmarks/soak.py --cache-sizes: what the probe says of each cache and container it finds
# (a soak's evidence that what fills is bounded). Counted on a module made here.
def test_the_soak_probe_names_each_cache_its_size_and_what_grew(monkeypatch):
    import functools
    import types

    from benchmarks.soak import PROBE

    probe: dict = {}
    exec(PROBE, probe)  # noqa: S102 - the probe's own text, as gcs-ilc's process runs it
    mod = types.ModuleType("gcs_ilc_probe_case")

    @functools.lru_cache(maxsize=4)
    def cached(x):
        return x

    class Held:
        def __init__(self):
            self.queue, self.name = [], "not a container"

    mod.cached, mod.table, mod.Held, mod.FIXED = cached, {}, Held, (1, 2)
    Held.__module__ = mod.__name__
    monkeypatch.setitem(sys.modules, mod.__name__, mod)
    held = Held()
    first = probe["cache_sizes"](("gcs_ilc_probe_case",), (Held,))
    assert first["caches"] == {"gcs_ilc_probe_case.cached": 0}
    assert first["grown"] == {"gcs_ilc_probe_case.cached.maxsize": 4}  # named once
    assert first["held"] == {"Held.queue": 0}
    for x in range(10):
        cached(x)
    mod.table.update(a=1, b=2)
    held.queue.append(1)
    then = probe["cache_sizes"](("gcs_ilc_probe_case",), (Held,))
    assert then == dict(
        caches={"gcs_ilc_probe_case.cached": 4},  # full at its bound
        grown={"gcs_ilc_probe_case.table": 2},  # changed since the first call
        held={"Held.queue": 1},
    )
