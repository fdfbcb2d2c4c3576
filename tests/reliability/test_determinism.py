"""The same mission flown twice in lockstep, with the other core kept busy: byte-identical
samples and identical decisions (lockstep makes the vehicle's clock ours, so wall-clock load
must change nothing but wall time)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from gcs_ilc.cli import main
from gcs_ilc.runs import DECISIONS

pytestmark = pytest.mark.sitl

ROOT = Path(__file__).resolve().parents[2]
SHORT = ROOT / "tests" / "data" / "short.yaml"


def _fly(out: Path, *extra: str) -> None:
    assert main(["fly", str(SHORT), "--out", str(out), "--quiet", "--trials", "3", *extra]) == 0


@pytest.mark.parametrize("transport", ["stream"])  # the setpoint-per-step transport
def test_two_lockstep_flights_under_load_are_byte_identical(tmp_path, transport):
    busy = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        runs = [tmp_path / "a", tmp_path / "b"]
        for out in runs:
            _fly(out, "--set", f"vehicle.transport={transport}")
    finally:
        busy.kill()
        busy.wait()
    a, b = runs
    names = sorted(p.name for p in (a / "trials").glob("*.npz"))
    assert names == sorted(p.name for p in (b / "trials").glob("*.npz")) and names
    for name in names:
        with np.load(a / "trials" / name) as za, np.load(b / "trials" / name) as zb:
            assert za.files == zb.files
            for k in za.files:
                assert za[k].tobytes() == zb[k].tobytes(), f"{name}: {k} differs"
        ja = json.loads((a / "trials" / name).with_suffix(".json").read_text())
        jb = json.loads((b / "trials" / name).with_suffix(".json").read_text())
        assert {k: ja.get(k) for k in DECISIONS} == {k: jb.get(k) for k in DECISIONS}
    with np.load(a / "state.npz") as sa, np.load(b / "state.npz") as sb:
        for k in sa.files:
            assert sa[k].tobytes() == sb[k].tobytes(), f"state.npz: {k} differs"
