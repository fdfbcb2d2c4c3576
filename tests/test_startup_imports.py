"""What ``fly`` imports on its way to the vehicle: no module it never uses."""

from __future__ import annotations

import subprocess
import sys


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


def test_gcs_ilc_flight_imports_neither_numpy_nor_the_run_folder():
    code = "import sys, gcs_ilc.flight; print(sorted({'numpy', 'gcs_ilc.runs'} & set(sys.modules)))"
    assert _run(code) == "[]"
