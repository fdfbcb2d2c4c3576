"""``gcs-ilc fly`` start-up: the embedded sitl-mock starts before the design is built, never
for bad input, and is stopped on every path out; the modules fly needs first stay light."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from gcs_ilc import flight
from gcs_ilc.cli import main

ROOT = Path(__file__).resolve().parent.parent
SHORT = ROOT / "tests" / "data" / "short.yaml"
BAD_DESIGN = "model.num=[0,0.01,-0.01]"  # a zero at z = 1: no ZPETC inverse, found by the design
DESIGN_ERROR = "ilc: expected a realisable design, got the model has a zero at z = 1"


@pytest.fixture
def started(monkeypatch):
    """Every EmbeddedSitl fly makes (real sitl-mock processes)."""
    made: list[flight.EmbeddedSitl] = []

    class Recorded(flight.EmbeddedSitl):
        def __init__(self, *a, **k):
            super().__init__(*a, **k)
            made.append(self)

    monkeypatch.setattr(flight, "EmbeddedSitl", Recorded)
    return made


def test_flight_and_runs_do_not_import_scipy_signal():
    code = "import sys, gcs_ilc.flight, gcs_ilc.runs; print('scipy' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_a_bad_mission_starts_no_mock(tmp_path, capsys, started):
    bad = tmp_path / "bad.yaml"
    bad.write_text(SHORT.read_text().replace("sample_time_s: 0.1", "sample_time_s: fast"))
    assert main(["fly", str(bad), "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"{bad}:") and "sample_time_s: expected" in err
    assert started == [] and not (tmp_path / "r").exists()


def test_a_bad_run_path_starts_no_mock(tmp_path, capsys, started):
    a_file = tmp_path / "f"
    a_file.write_text("")
    assert main(["fly", str(SHORT), "--out", str(a_file), "--quiet"]) == 2
    assert "expected a folder, got a file" in capsys.readouterr().err
    assert started == []


def test_a_design_error_is_said_before_any_other_and_starts_no_mock(tmp_path, capsys, started):
    a_file = tmp_path / "f"
    a_file.write_text("")
    rc = main(["fly", str(SHORT), "--set", BAD_DESIGN, "--out", str(a_file), "--quiet"])
    assert rc == 2
    err = capsys.readouterr().err
    assert DESIGN_ERROR in err and "expected a folder" not in err
    assert started == []


def test_a_design_error_stops_the_mock_started_for_it(tmp_path, capsys, started):
    out = tmp_path / "r"
    assert main(["fly", str(SHORT), "--set", BAD_DESIGN, "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.strip() == f"{SHORT}: {DESIGN_ERROR}: zero DC gain, no ZPETC inverse"
    assert len(started) == 1 and started[0].proc.poll() is not None
    assert not out.exists()


def test_an_interrupt_while_designing_stops_the_mock(tmp_path, capsys, monkeypatch, started):
    def interrupted(mission):
        if started:  # the mock is up (a design error before it would be reported first)
            raise KeyboardInterrupt

    monkeypatch.setattr(flight, "_validate_design", interrupted)
    assert main(["fly", str(SHORT), "--out", str(tmp_path / "r"), "--quiet"]) == 1
    assert capsys.readouterr().err.strip() == "gcs-ilc: interrupted"
    assert len(started) == 1 and started[0].proc.poll() is not None
    assert not (tmp_path / "r").exists()


def test_a_mock_that_cannot_start_is_a_link_error_and_is_stopped(tmp_path, capsys, monkeypatch):
    made: list[flight.EmbeddedSitl] = []

    class Broken(flight.EmbeddedSitl):  # the mock refuses an argument and exits at once
        def __init__(self, path, extra=(), **k):
            super().__init__(path, [*extra, "--no-such-option"], **k)
            made.append(self)

    monkeypatch.setattr(flight, "EmbeddedSitl", Broken)
    assert main(["fly", str(SHORT), "--out", str(tmp_path / "r"), "--quiet"]) == 1
    err = capsys.readouterr().err
    assert "the embedded sitl-mock did not start" in err and "--no-such-option" in err
    assert made[0].proc.poll() is not None and not (tmp_path / "r").exists()
