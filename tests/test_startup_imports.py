"""What ``fly`` loads on its way to the vehicle: no module it never uses, no BLAS threads in
the embedded mock."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from gcs_ilc import flight

ROOT = Path(__file__).resolve().parent.parent


def _run(code: str) -> str:
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return done.stdout.strip()


def test_pymavlink_comes_without_its_mavlink_1_dialect_which_stays_importable():
    code = (
        "import sys, gcs_ilc.link.mav as m\n"
        "print('pymavlink.dialects.v10.all' in sys.modules, m.mavlink.WIRE_PROTOCOL_VERSION)\n"
        "import pymavlink.dialects.v10.all as v1\n"
        "print(v1.WIRE_PROTOCOL_VERSION)\n"
    )
    assert _run(code).split() == ["False", "2.0", "1.0"]


@pytest.mark.skipif(not Path("/proc/self/environ").exists(), reason="needs /proc")
@pytest.mark.parametrize(("set_by_user", "expected"), [(None, b"1"), ("3", b"3")])
def test_the_embedded_mock_runs_one_blas_thread_unless_told(monkeypatch, set_by_user, expected):
    if set_by_user is None:
        monkeypatch.delenv("OPENBLAS_NUM_THREADS", raising=False)
    else:
        monkeypatch.setenv("OPENBLAS_NUM_THREADS", set_by_user)
    sitl = flight.EmbeddedSitl(ROOT / "missions" / "default.yaml")
    try:
        environ = Path(f"/proc/{sitl.proc.pid}/environ").read_bytes().split(b"\0")
    finally:
        sitl.stop()
    assert b"OPENBLAS_NUM_THREADS=" + expected in environ
