"""The mock's own work in the default campaign, without sockets, waits or the ground station.

    python benchmarks/mock_replay.py [--repeat R] [--save FILE | --load FILE] [--sleep-ms MS]
                                     [--decode] [--autopilot NAME]

Flies missions/default.yaml once (``gcs-ilc fly --connect`` against a ``sitl-mock --lockstep``
that records every datagram it receives, with its wall time), then feeds the recording to a
fresh mock R times in this process (the same Server, the transport replaced by a list) and
prints the CPU seconds of each replay and a digest of every byte the mock sent. In lockstep
the mock's output is a function of what it received (and of the wall time of its heartbeats,
replayed as recorded), so two versions of the mock that print the same digest for the same
recording (``--save`` it once, ``--load`` it in the other checkout) sent the same bytes. The
CPU is the mock's work alone, with a warm cache (a live campaign's mock also pays a wake-up
per step on a shared machine: ``--sleep-ms`` sleeps that long after each datagram, so the
replay pays those wake-ups too). ``--decode`` then times the ground's parse of every datagram
the mock sent (pymavlink's ``parse_buffer`` against ``gcs_ilc.link.mavparse``, alternated, the
messages checked equal first). ``--autopilot`` flies and replays that personality instead of
the mission's (px4); a recording is replayed with the personality it was made with.
"""

from __future__ import annotations

import argparse
import hashlib
import pickle
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
MISSION = ROOT / "missions" / "default.yaml"
MOCK_ARGS = ["--lockstep", "--mission", str(MISSION), "--playback-rate-hz", "3000"]
READY = re.compile(r"listening on udpin:127\.0\.0\.1:(\d+)")
_AUTOPILOT: list[str] = []  # --autopilot NAME, when given


def serve(out: str, argv: list[str]) -> int:
    """``sitl-mock ARGV`` recording what it receives into ``out`` (pickle) when it stops."""
    import atexit

    import sitl_mock.server as server
    from sitl_mock.__main__ import main

    rec: list = []
    t0 = time.monotonic()
    recv = server.UdpTransport.recv

    def recording(self):
        datagrams = recv(self)
        if datagrams:
            rec.append((time.monotonic() - t0, list(datagrams)))
        return datagrams

    server.UdpTransport.recv = recording
    atexit.register(lambda: Path(out).write_bytes(pickle.dumps(rec)))
    return main(argv)


def record(path: Path) -> None:
    mock = subprocess.Popen(
        [sys.executable, __file__, "--serve", str(path), "--port", "0", *MOCK_ARGS, *_AUTOPILOT],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
        cwd=ROOT,
    )
    port = next(int(m.group(1)) for line in mock.stdout if (m := READY.search(line)))
    fly = [sys.executable, "-m", "gcs_ilc.cli", "fly", str(MISSION), "--quiet"]
    fly += ["--connect", f"udpout:127.0.0.1:{port}", "--set", "vehicle.lockstep=true"]
    fly += ["--out", str(path.parent / "run")]
    subprocess.run(fly, check=True, cwd=ROOT, stdout=subprocess.DEVNULL)
    mock.terminate()
    mock.wait()


class _ListTransport:
    datagram = True
    url = "replay"

    def __init__(self):
        self.incoming: list[bytes] = []
        self.digest = hashlib.sha1()
        self.sent = 0
        self.kept: list[bytes] | None = None  # every datagram sent, when asked to keep them

    def recv(self):
        out, self.incoming = self.incoming, []
        return out

    def send(self, data):
        self.digest.update(data)
        self.sent += 1
        if self.kept is not None:
            self.kept.append(data)
        return True

    def fileno(self):
        return -1

    def close(self):
        pass


def replay(rec, sleep_s: float = 0.0, kept: list | None = None) -> tuple[float, str, int]:
    """(CPU seconds, digest of what was sent, datagrams sent) of one replay; every datagram
    sent appended to ``kept`` if given."""
    from sitl_mock.__main__ import build_parser, config_from_args
    from sitl_mock.server import Server

    cfg = config_from_args(build_parser().parse_args([*MOCK_ARGS, *_AUTOPILOT, "--port", "0"]))
    transport = _ListTransport()
    transport.kept = kept
    server = Server(cfg, transport=transport)
    c0 = time.process_time()
    for t, datagrams in rec:
        now = server.t0 + t
        transport.incoming = datagrams
        server._receive(now)
        server.vehicle.tick(now)
        server._flush(now)
        if sleep_s:
            time.sleep(sleep_s)
    return time.process_time() - c0, transport.digest.hexdigest()[:12], transport.sent


def decode(datagrams: list[bytes], repeat: int) -> None:
    """The ground's parse of what the mock sent: pymavlink's ``parse_buffer`` against
    ``mavparse.parse_datagram`` (with ``parse_buffer`` for what it declines), alternated, CPU
    seconds of each over all datagrams; the messages compared field by field first."""
    from gcs_ilc.link.mav import mavlink
    from gcs_ilc.link.mavparse import parse_datagram

    def parser():
        mav = mavlink.MAVLink(None)
        mav.robust_parsing = True
        return mav

    def old(mav, data):
        return mav.parse_buffer(data) or ()

    def new(mav, data):
        msgs = parse_datagram(mav, data)
        return msgs if msgs is not None else mav.parse_buffer(data) or ()

    def described(m):
        fields = sorted((k, repr(v)) for k, v in vars(m).items() if k != "_header")
        return type(m).__name__, fields, sorted(vars(m._header).items())

    a, b = parser(), parser()
    msgs = 0
    for data in datagrams:
        x, y = old(a, data), new(b, data)
        assert [described(m) for m in x] == [described(m) for m in y]
        msgs += len(x)
    times: dict[str, list[float]] = {"parse_buffer": [], "parse_datagram": []}
    for _ in range(repeat):
        for name, fn in (("parse_buffer", old), ("parse_datagram", new)):
            mav = parser()
            c0 = time.process_time()
            for data in datagrams:
                fn(mav, data)
            times[name].append(time.process_time() - c0)
    for name, ts in times.items():
        runs = " / ".join(f"{t:.3f}" for t in ts)
        med = statistics.median(ts)
        print(
            f"decode {name}: {runs} s CPU; median {med:.3f} s, {med / msgs * 1e6:.1f} us a message"
        )
    print(f"decode: {len(datagrams)} datagrams, {msgs} messages, the same messages both ways")


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--serve"]:
        return serve(argv[1], argv[2:])
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--save", type=Path, help="keep the recording in this file")
    ap.add_argument("--load", type=Path, help="replay this recording instead of flying")
    ap.add_argument("--sleep-ms", type=float, default=0.0, help="after each datagram")
    ap.add_argument(
        "--decode", action="store_true", help="then time the ground's parse of what was sent"
    )
    ap.add_argument("--autopilot", help="this personality instead of the mission's")
    args = ap.parse_args(argv)
    if args.autopilot:
        _AUTOPILOT[:] = ["--autopilot", args.autopilot]
    if args.load:
        rec = pickle.loads(args.load.read_bytes())
    else:
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "received.pkl"
            record(path)
            rec = pickle.loads(path.read_bytes())
        if args.save:
            args.save.write_bytes(pickle.dumps(rec))
    kept: list[bytes] = []
    runs = [replay(rec, args.sleep_ms / 1e3, kept if i == 0 else None) for i in range(args.repeat)]
    for cpu, digest, sent in runs:
        print(f"replay: {cpu:.2f} s CPU, {sent} datagrams sent, digest {digest}")
    print(f"median {statistics.median(r[0] for r in runs):.2f} s CPU")
    if args.decode:
        decode(kept, max(args.repeat, 3))
    return 0


if __name__ == "__main__":
    sys.exit(main())
