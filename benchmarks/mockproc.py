"""The ``sitl-mock`` a benchmark flies against, started as its own process (campaign.py,
realtime.py, upload.py, soak.py): the same command line everywhere, and the port read from its
banner."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
READY = re.compile(r"listening on udpin:127\.0\.0\.1:(\d+)")
#: how the interpreter runs the mock: ``python -m sitl_mock``
MODULE = ("-m", "sitl_mock")


def start_mock(
    args, tree: Path = ROOT, env: dict | None = None, run=MODULE
) -> tuple[subprocess.Popen, int]:
    """``python -m sitl_mock --port 0 ARGS`` from ``tree`` (the repository root, or another
    checkout with ``env`` running its packages); returns the process and the UDP port it
    listens on once it said so. ``run`` replaces ``-m sitl_mock`` (e.g. ``-c SCRIPT ...``: a
    wrapper that runs the mock's module itself, as benchmarks/soak.py's traced mock does).
    RuntimeError (the process killed) when it ends without saying so."""
    mock = subprocess.Popen(
        [sys.executable, *map(str, run), "--port", "0", *[str(a) for a in args]],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
        cwd=tree,
        env=env,
    )
    for line in mock.stdout:
        m = READY.search(line)
        if m:
            return mock, int(m.group(1))
    mock.kill()
    mock.wait()
    where = "" if tree == ROOT else f" of {tree}"
    how = "sitl-mock" if tuple(run) == MODULE else f"sitl-mock under {run[0]} {str(run[1])[:20]}"
    command = f"{how} --port 0 {' '.join(map(str, args))}"
    raise RuntimeError(f"sitl-mock{where} did not start ({command})")
