"""Start ``sitl-mock`` as a separate process on a free loopback UDP port, for tests.

    from tests.sitl.mockproc import start_mock
    with start_mock("--lockstep", "--seed", "3") as mock:
        conn = mavutil.mavlink_connection(mock.url_for_pymavlink)   # udpout:127.0.0.1:PORT
        ...                                                        # MAVSDK: mock.url_for_mavsdk
    mock.stats   # the mock's counters (JSON it wrote on exit), after stop()

The mock listens with ``udpin:127.0.0.1:0`` (``--port 0``), so the kernel picks the port and
there is no race; the helper reads the port from the mock's ready line. ``stop()`` sends
SIGTERM, waits, kills if needed, and is safe to call twice.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
from pathlib import Path

READY = re.compile(r"^sitl-mock: listening on udpin:127\.0\.0\.1:(\d+)\s*$")


def _command() -> list[str]:
    exe = shutil.which("sitl-mock", path=str(Path(sys.executable).parent))
    return [exe] if exe else [sys.executable, "-m", "sitl_mock"]


class MockProcess:
    """A running ``sitl-mock``; see the module docstring."""

    def __init__(self, args: tuple[str, ...], ready_timeout_s: float = 10.0, trace: bool = True):
        self._dir = tempfile.mkdtemp(prefix="sitl-mock-")
        self.stats_path = os.path.join(self._dir, "stats.json")
        self.trace_path = os.path.join(self._dir, "trace.csv")
        self.stderr_path = os.path.join(self._dir, "stderr.txt")
        cmd = _command() + ["--port", "0", "--stats-file", self.stats_path]
        if trace:
            cmd += ["--trace-file", self.trace_path]
        cmd += list(args)
        self._stderr = open(self.stderr_path, "w")  # noqa: SIM115 - closed in stop()
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=self._stderr, text=True)
        self.stats: dict | None = None
        self.port = self._wait_ready(ready_timeout_s)

    def _wait_ready(self, timeout_s: float) -> int:
        found: list[int] = []

        def read():
            line = self.proc.stdout.readline()
            m = READY.match(line)
            if m:
                found.append(int(m.group(1)))

        t = threading.Thread(target=read, daemon=True)
        t.start()
        t.join(timeout_s)
        if not found:
            self.stop()
            err = self.stderr_text().strip()
            shutil.rmtree(self._dir, ignore_errors=True)
            raise RuntimeError(f"sitl-mock did not become ready: {err}")
        return found[0]

    @property
    def url_for_pymavlink(self) -> str:
        return f"udpout:127.0.0.1:{self.port}"

    @property
    def url_for_mavsdk(self) -> str:
        return f"udpout://127.0.0.1:{self.port}"

    def stderr_text(self) -> str:
        try:
            return Path(self.stderr_path).read_text()
        except OSError:
            return ""

    def trace(self) -> list[tuple[int, int, float, float, float]]:
        """Every plant step the mock made, in full double precision (read after ``stop()``):
        (time_boot_ms, playback_index or -1, target_deg, heading_deg, reported_deg)."""
        rows = []
        for line in Path(self.trace_path).read_text().splitlines():
            t, k, target, heading, reported = line.split(",")
            rows.append((int(t), int(k), float(target), float(heading), float(reported)))
        return rows

    def stop(self, timeout_s: float = 5.0) -> dict | None:
        """Stop the mock (SIGTERM, then SIGKILL) and return its counters."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        if self.proc.stdout is not None:
            self.proc.stdout.close()
        if not self._stderr.closed:
            self._stderr.close()
        if self.stats is None and os.path.exists(self.stats_path):
            with open(self.stats_path) as f:
                self.stats = json.load(f)
        return self.stats

    def cleanup(self) -> None:
        self.stop()
        shutil.rmtree(self._dir, ignore_errors=True)

    def __enter__(self) -> MockProcess:
        return self

    def __exit__(self, *exc) -> bool:
        self.stop()
        return False


def start_mock(*args: str, ready_timeout_s: float = 30.0, trace: bool = True) -> MockProcess:
    """Start ``sitl-mock --port 0 ARGS...`` and wait until it is listening.

    ``args`` are any sitl-mock options but ``--port``/``--connect`` (the helper owns the port).
    ``trace=False`` skips the per-step trace file (long campaigns). Raises RuntimeError, with
    the mock's stderr, if it exits or does not become ready in time."""
    return MockProcess(tuple(str(a) for a in args), ready_timeout_s, trace)
