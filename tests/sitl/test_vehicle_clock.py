"""The link finds out the vehicle's clock at connect: an external ``sitl-mock --lockstep``
is flown in lockstep without being told, and a clock running ``--speedup`` times the wall
clock is refused for the stream transport with what it needs, before anything is made."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import pytest

from gcs_ilc.cli import main
from gcs_ilc.link.clock_rate import ClockRate, rate_from
from tests.sitl.mockproc import start_mock

ROOT = Path(__file__).resolve().parents[2]
SHORT = ROOT / "tests" / "data" / "short.yaml"
QUICK = ["--set", "vehicle.transport=stream", "--set", "vehicle.rest_samples=5"]


def _fly(capsys, url, out, *more, backend="pymavlink"):
    """``gcs-ilc fly`` in this process (no interpreter start-up): (exit code, stdout, stderr)."""
    capsys.readouterr()
    rc = main(
        ["fly", str(SHORT), "--connect", url, "--backend", backend, "--out", str(out),
         "--trials", "1", *QUICK, *more]
    )  # fmt: skip
    captured = capsys.readouterr()
    return SimpleNamespace(returncode=rc, stdout=captured.out, stderr=captured.err)


def test_rates_are_classified():
    wall = [0.1 * k for k in range(9)]
    assert rate_from([(w, 5000.0) for w in wall]).kind == "lockstep"
    assert rate_from([(w, 1000.0 * w + 7) for w in wall]).kind == "realtime"
    fast = rate_from([(w, 10_000.0 * w) for w in wall])
    assert fast.kind == "fast" and fast.rate == pytest.approx(10.0)
    assert "10.0 times faster" in fast.stream_refusal(ideal=False)
    assert "upload" in fast.stream_refusal(ideal=True)
    assert "upload" not in fast.stream_refusal(ideal=False)
    assert rate_from([(0.0, 1.0)]).kind == "unknown"
    assert rate_from([(0.0, 1.0), (0.05, 2.0)]).kind == "unknown"  # too short a span
    assert ClockRate(1.0, 9, 0.8).stream_refusal(ideal=True) is None


@pytest.mark.sitl
def test_an_external_lockstep_vehicle_is_flown_in_lockstep_untold(tmp_path, capsys):
    with start_mock("--lockstep", "--mission", str(SHORT)) as mock:
        proc = _fly(capsys, mock.url_for_pymavlink, tmp_path / "run")
    assert proc.returncode == 0, proc.stderr
    assert "via pymavlink stream, lockstep" in proc.stdout
    assert " valid " in proc.stdout and "INVALID" not in proc.stdout


@pytest.mark.sitl
@pytest.mark.parametrize("backend", ["pymavlink", "mavsdk"])
def test_a_fast_clock_is_refused_for_the_stream_with_what_it_needs(backend, tmp_path, capsys):
    with start_mock("--speedup", "10", "--mission", str(SHORT)) as mock:
        url = mock.url_for_mavsdk if backend == "mavsdk" else mock.url_for_pymavlink
        proc = _fly(capsys, url, tmp_path / "run", backend=backend)
    assert proc.returncode == 1, proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if not ln.startswith("status:")]
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert "times faster than the wall clock" in lines[0]
    assert "in lockstep (sitl-mock --lockstep)" in lines[0]
    assert not (tmp_path / "run").exists()
