"""Where a lockstep campaign's CPU goes on each side, sampled: both processes under py-spy.

    python benchmarks/step_profile.py [--autopilot px4] [--transport stream] [--rate-hz 1000]
                                      [--keep DIR]
    python benchmarks/step_profile.py --cpu N [--frames] [--against CHECKOUT]


Flies missions/default.yaml once as ``benchmarks/campaign.py`` does (``sitl-mock --lockstep``,
``gcs-ilc fly --connect``, pymavlink), each process under ``py-spy record --format raw`` (the
ground with ``--threads``; py-spy: ``pip install -e '.[profile]'``), then prints the
share of each process's (and ground thread's) samples by what the innermost known frame of
the sample was doing (:data:`KINDS`): the mock's ticks, reports, setpoint decoding, sockets;
the ground's start-up, encoding and sending (setpoints; mission items in an upload), waits,
step bookkeeping, mission transfer; the reader's
parse, dispatch and .tlog. Sampling slows both processes (the shares, not the times, are the
result); samples in ``select`` are the mock waiting for the ground.

``--cpu N`` measures instead of sampling: N runs of ``gcs-ilc fly missions/default.yaml`` (the
embedded mock, px4, lockstep stream), each in a fresh process with the link's reader and its
lockstep calls wrapped, and prints per run the CPU (``time.thread_time``) of the reader thread
over its life and of the flying thread inside ``fly_trial`` / ``rest_at``, per lockstep step
(:data:`STEPS`), the process's CPU over the trials and rests, and the 1-min load; then the
medians. With ``--frames`` it also counts the frames the reader parsed by kind and how many
arrived when no subscription took their kind (the counting costs reader CPU: not for timing).
With ``--against CHECKOUT`` (another copy of the repository) each of the N runs is a pair, that
checkout's code first (its packages on PYTHONPATH, its mission), then this one's, and the medians
of both and their ratios are printed: an A/B in the same minutes.
"""

from __future__ import annotations

import argparse
import collections
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
MISSION = ROOT / "missions" / "default.yaml"


def _starts(*prefixes):
    return lambda f: f.startswith(prefixes)


#: (process or thread, [(kind, test of one frame "function (file:line)")]): the innermost
#: frame that some test accepts names the sample's kind; none: "other"
KINDS = {
    "mock": [
        ("waiting: select", lambda f: f.startswith("Server.run (") and "select" in f),
        ("start-up: imports", lambda f: "importlib" in f),
        ("datagram out: sendto", _starts("UdpTransport.send ", "Server._flush", "Server._write")),
        ("datagram in: recvfrom", _starts("UdpTransport.recv")),
        (
            "reports: frame and queue",
            _starts("Server._send_msg", "Server._send_fields", "frame_v2"),
        ),
        ("reports: frame and queue", _starts("_frame ")),
        ("reports: values / message objects", _starts("Autopilot._message", "Autopilot._report")),
        ("reports: values / message objects", _starts("Px4._message", "MAVLink.", "MAVLink_")),
        ("reports: stream bookkeeping", _starts("Autopilot._send_streams")),
        ("ticks: quiet", _starts("Autopilot._quiet_ticks")),
        ("ticks: full, and the plant", _starts("Autopilot._tick", "Autopilot._plant_instant")),
        ("ticks: full, and the plant", _starts("Autopilot.advance_to", "Autopilot.step ")),
        ("setpoint: accept", _starts("Px4.accept_setpoint", "Autopilot._on_setpoint")),
        ("setpoint: accept", _starts("Autopilot._on_step_setpoint", "step_in_order")),
        ("frames in: decode", _starts("FrameReader.feed", "decode_v2")),
        ("dispatch", _starts("MavlinkPeer.handle", "Server._receive")),
    ],
    "MainThread": [
        ("start-up: imports", lambda f: "importlib" in f),
        ("waiting: queue", _starts("ConnectionService._get")),
        ("messages out: sendto", _starts("mavudp.write")),
        ("messages out: .tlog", _starts("TlogWriter.write")),
        ("messages out: encode", _starts("MAVLink.", "MAVLink_", "encode_v2")),
        ("messages out: encode", _starts("heading_to_yaw_rad", "RealStream._yaw_of", "_frame_crc")),
        (
            "messages out: encode",
            _starts("RealStream._send_setpoint_frame", "ConnectionService._send "),
        ),
        ("mission transfer: retry times", _starts("MissionTransferService._transfer_retry_s")),
        ("mission transfer", _starts("MissionTransferService")),
        ("timeouts and budgets", _starts("CommandService.", "RealStream._window_probe_timeout")),
        ("timeouts and budgets", _starts("SortedDeque.", "_step_timeout_for", "_step_budget_for")),
        ("step wait: feed, probe checks", _starts("RealStream._await", "_Reports.feed")),
        ("step wait: feed, probe checks", _starts("RealStream._probe_answer", "_Steps.")),
        ("step wait: feed, probe checks", _starts("OffboardStream._await")),
        ("step bookkeeping", _starts("RealStream._window_step", "RealStream._send_hover_setpoint")),
        ("step bookkeeping", _starts("OffboardStream._window_lockstep_step")),
        ("step bookkeeping", _starts("OffboardStream._send_setpoint")),
        ("rests", _starts("RealStream._rest", "OffboardStream._rest", "OffboardStream.rest_at")),
        ("trial loop and record", _starts("RealStream._fly_stream_real", "RealStream._judge")),
        ("trial loop and record", _starts("RealStream._check", "record_from", "align_reports")),
        ("trial loop and record", _starts("OffboardStream._fly")),
        ("learning, campaign, run folder", _starts("run_campaign", "fly_one", "commit", "Run")),
    ],
    "gcs-ilc-_reader": [
        ("waiting: select", lambda f: f.startswith("PymavlinkLink._reader") and "select" in f),
        ("parse", _starts("parse_datagram", "decode_frame", "_crc16", "_frame_crc", "MAVLink")),
        ("post_message", _starts("mavfile.", "post_plain", "plain_post_ok")),
        (".tlog", _starts("TlogWriter")),
        (
            "dispatch and queue",
            _starts(
                "ConnectionService._dispatch",
                "ConnectionService._received",
                "ConnectionService._subscribed",
            ),
        ),
        ("dispatch and queue", _starts("ConnectionService._note", "SimpleQueue")),
        ("recvfrom", lambda f: f.startswith("PymavlinkLink._reader") and "recvfrom" in f),
    ],
}


def _source_line(frame: str) -> str:
    """``function (file:line)`` -> that line of the file (to tell select from recvfrom)."""
    try:
        where = frame.rsplit("(", 1)[1].rstrip(")")
        path, line = where.rsplit(":", 1)
        return (ROOT / path).read_text().splitlines()[int(line) - 1]
    except (IndexError, ValueError, OSError):
        return ""


def kinds_of(raw: Path, who: str, thread: str | None = None) -> tuple[int, collections.Counter]:
    """(samples, samples per kind) of a py-spy raw file, one thread's when ``thread``."""
    tests = KINDS[thread or who]
    lines: dict[str, str] = {}
    out: collections.Counter = collections.Counter()
    total = 0
    for row in raw.read_text().splitlines():
        stack, _, n = row.rpartition(" ")
        if not n.isdigit():
            continue
        frames = stack.split(";")
        if thread is not None and not frames[0].endswith(f": {thread}"):
            continue
        total += int(n)
        kind = "other" if frames[1:] else "no Python frame (in C: a lock, the GIL)"
        for f in reversed(frames[1:]):
            if f not in lines:
                src = _source_line(f)
                lines[f] = f + "".join(f" {w}" for w in ("select", "recvfrom") if w in src)
            hit = next((name for name, test in tests if test(lines[f])), None)
            if hit is not None:
                kind = hit
                break
        out[kind] += int(n)
    return total, out


#: the flying thread's samples with one of these frames anywhere in the stack (inclusive)
PHASES = (
    ("inside mission transfer", "MissionTransferService."),
    ("inside a trial's stream", "._fly_stream"),
    ("inside rests", ".rest_at ("),
)


def phases_of(raw: Path, thread: str) -> collections.Counter:
    """Samples of ``thread`` per :data:`PHASES` entry (a sample may count in several)."""
    out: collections.Counter = collections.Counter()
    for row in raw.read_text().splitlines():
        stack, _, n = row.rpartition(" ")
        if n.isdigit() and stack.split(";")[0].endswith(f": {thread}"):
            for name, marker in PHASES:
                if marker in stack:
                    out[name] += int(n)
    return out


#: lockstep steps of ``fly missions/default.yaml`` (px4, stream): 14 trials, 14 rests
STEPS = 6384


def _cpu_child(out: str, frames: bool, mission: Path = MISSION) -> None:
    """One in-process ``fly`` with the reader and the flying thread's CPU measured (``--cpu``)."""
    import collections
    import json
    import shutil

    from gcs_ilc import cli
    from gcs_ilc.link import connection, pymavlink_link

    acc = {"reader_s": 0.0, "flying_s": 0.0}
    proc = []
    link_cls = pymavlink_link.PymavlinkLink
    reader = link_cls._reader

    def timed_reader(self):
        t0 = time.thread_time()
        try:
            return reader(self)
        finally:
            acc["reader_s"] += time.thread_time() - t0

    link_cls._reader = timed_reader

    def timing(call):
        def timed(self, *a, **k):
            proc.append(time.process_time())
            t0 = time.thread_time()
            try:
                return call(self, *a, **k)
            finally:
                acc["flying_s"] += time.thread_time() - t0
                proc.append(time.process_time())

        return timed

    for name in ("fly_trial", "rest_at"):
        setattr(link_cls, name, timing(getattr(link_cls, name)))
    kinds: collections.Counter = collections.Counter()
    unsubscribed: collections.Counter = collections.Counter()
    if frames:
        received = connection.ConnectionService._received_datagram

        def counted(self, conn, msgs, plain):
            for m in msgs:
                kind = m.get_type()
                kinds[kind] += 1
                if not self._subscribed(kind):
                    unsubscribed[kind] += 1
            return received(self, conn, msgs, plain)

        connection.ConnectionService._received_datagram = counted
    shutil.rmtree(out, ignore_errors=True)
    t0 = time.monotonic()
    cli.main(["fly", str(mission), "--out", out, "--quiet"])
    acc["wall_s"] = time.monotonic() - t0
    acc["campaign_process_s"] = proc[-1] - proc[0] if proc else None
    acc["load"] = os.getloadavg()[0]
    if frames:
        acc["frames"] = dict(kinds.most_common())
        acc["frames_no_subscriber"] = dict(unsubscribed.most_common())
    print("CPU " + json.dumps(acc))


def _cpu_run(tree: Path, out: Path, frames: bool) -> dict:
    """One ``--cpu-child`` process flying ``tree``'s code (this checkout's or another's)."""
    import json

    cmd = [sys.executable, __file__, "--cpu-child", str(out)]
    cmd += ["--mission", str(tree / "missions" / "default.yaml")]
    env = None if tree == ROOT else {**os.environ, "PYTHONPATH": str(tree)}
    done = subprocess.run(
        cmd + (["--frames"] if frames else []), cwd=tree, env=env, capture_output=True, text=True
    )
    line = [x for x in done.stdout.splitlines() if x.startswith("CPU ")]
    if done.returncode or not line:
        sys.exit(f"run in {tree} failed: {done.stderr[-2000:]}")
    return json.loads(line[-1][4:])


def _print_run(name: str, row: dict, frames: bool) -> None:
    print(
        f"{name}: reader {row['reader_s']:.3f} s, flying {row['flying_s']:.3f} s"
        f" ({1e3 * (row['reader_s'] + row['flying_s']) / STEPS:.3f} ms a step),"
        f" process in the campaign {row['campaign_process_s']:.3f} s,"
        f" wall {row['wall_s']:.2f} s, load {row['load']:.2f}"
    )
    if frames:
        print(f"  frames {row['frames']}")
        print(f"  no subscriber {row['frames_no_subscriber']}")


def _medians(rows: list) -> dict:
    import statistics

    return {k: statistics.median(r[k] for r in rows) for k in ("reader_s", "flying_s", "load")}


def _print_medians(name: str, med: dict) -> None:
    print(
        f"{name}: reader {med['reader_s']:.3f} s ({1e3 * med['reader_s'] / STEPS:.3f}"
        f" ms a step), flying {med['flying_s']:.3f} s ({1e3 * med['flying_s'] / STEPS:.3f} ms"
        f" a step), load {med['load']:.2f}"
    )


def _cpu(runs: int, frames: bool, against: Path | None = None) -> int:
    trees = [ROOT] if against is None else [against, ROOT]
    rows: dict = {tree: [] for tree in trees}
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(runs):
            for tree in trees:
                row = _cpu_run(tree, Path(tmp) / f"run{i}-{len(rows[tree])}-{tree.name}", frames)
                rows[tree].append(row)
                _print_run(f"run {i}" + ("" if against is None else f" ({tree})"), row, frames)
    for tree in trees:
        name = f"median of {runs}" + ("" if against is None else f" ({tree})")
        _print_medians(name, _medians(rows[tree]))
    if against is not None:
        old, new = _medians(rows[against]), _medians(rows[ROOT])
        print(
            f"new / old: reader {new['reader_s'] / old['reader_s']:.3f},"
            f" flying {new['flying_s'] / old['flying_s']:.3f}, both"
            f" {(new['reader_s'] + new['flying_s']) / (old['reader_s'] + old['flying_s']):.3f}"
            " (medians)"
        )
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--autopilot", default="px4")
    ap.add_argument("--transport", default="stream")
    ap.add_argument("--rate-hz", type=int, default=1000, help="py-spy samples per second")
    ap.add_argument("--keep", type=Path, help="keep the raw samples and the run here")
    ap.add_argument("--cpu", type=int, metavar="N", help="N timed runs instead of sampling")
    ap.add_argument("--frames", action="store_true", help="--cpu: count frames by kind")
    ap.add_argument("--against", type=Path, help="--cpu: another checkout, run in turn (A/B)")
    ap.add_argument("--cpu-child", help=argparse.SUPPRESS)
    ap.add_argument("--mission", type=Path, default=MISSION, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.cpu_child:
        _cpu_child(args.cpu_child, args.frames, args.mission)
        return 0
    if args.cpu:
        against = None if args.against is None else args.against.resolve()
        return _cpu(args.cpu, args.frames, against)
    with tempfile.TemporaryDirectory() as tmp:
        where = args.keep or Path(tmp)
        where.mkdir(parents=True, exist_ok=True)
        spy = [str(Path(sys.executable).parent / "py-spy")]
        if not Path(spy[0]).exists():
            sys.exit("step_profile.py needs py-spy: pip install -e '.[profile]'")
        rec = [*spy, "record", "-r", str(args.rate_hz), "--format", "raw", "-o"]
        port = 15000 + int(time.time() * 1000) % 1000
        mock_cmd = [sys.executable, "-m", "sitl_mock", "--port", str(port), "--lockstep"]
        mock_cmd += ["--mission", str(MISSION), "--autopilot", args.autopilot]
        mock_cmd += ["--playback-rate-hz", "3000"]
        mock = subprocess.Popen(
            [*rec, str(where / "mock.raw"), "--", *mock_cmd],
            cwd=ROOT,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        for line in mock.stdout:
            if "listening on" in line:
                break
        fly = [sys.executable, "-m", "gcs_ilc.cli", "fly", str(MISSION), "--quiet"]
        fly += ["--connect", f"udpout:127.0.0.1:{port}", "--backend", "pymavlink"]
        fly += ["--out", str(where / "run"), "--set", f"vehicle.transport={args.transport}"]
        fly += ["--set", "vehicle.lockstep=true"]
        if args.autopilot != "ideal":
            fly += ["--set", "vehicle.start=takeoff", "--set", "vehicle.takeoff_altitude_m=3"]
        t0 = time.perf_counter()
        subprocess.run(
            [*rec, str(where / "gcs.raw"), "--threads", "--", *fly],
            cwd=ROOT,
            check=True,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        wall = time.perf_counter() - t0
        children = Path(f"/proc/{mock.pid}/task/{mock.pid}/children").read_text().split()
        for pid in children:  # the mock py-spy started: stopped, py-spy writes its samples
            os.kill(int(pid), signal.SIGINT)
        mock.communicate(timeout=60)
        print(f"{args.autopilot}, {args.transport}, pymavlink: {wall:.1f} s wall under py-spy")
        for raw, who, thread in (
            ("mock.raw", "mock", None),
            ("gcs.raw", "gcs", "MainThread"),
            ("gcs.raw", "gcs", "gcs-ilc-_reader"),
        ):
            total, kinds = kinds_of(where / raw, who, thread)
            print(f"\n{thread or who}: {total} samples")
            for kind, n in kinds.most_common():
                print(f"  {100 * n / max(total, 1):5.1f} %  {kind}")
            if thread == "MainThread":
                for name, n in phases_of(where / raw, thread).items():
                    print(f"  ({100 * n / max(total, 1):5.1f} %  {name}, inclusive)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
