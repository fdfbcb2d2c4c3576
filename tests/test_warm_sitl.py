"""The warm sitl-mock ``fly`` starts before it loads its mission (``sitl-mock
--args-from-stdin``): used as the embedded mock when the mission is the mock's, ended before it
ever listened otherwise; and the guess of whether it will be needed."""

from __future__ import annotations

import json
import subprocess
import sys
from argparse import Namespace
from pathlib import Path

import pytest

from gcs_ilc import flight
from gcs_ilc.cli import main

ROOT = Path(__file__).resolve().parent.parent
SHORT = ROOT / "tests" / "data" / "short.yaml"
DEFAULT = ROOT / "missions" / "default.yaml"
MOCK = [sys.executable, "-m", "sitl_mock"]


@pytest.fixture
def warmed(monkeypatch):
    """Every warm process fly starts, and the EmbeddedSitl it makes (real processes)."""
    made: dict[str, list] = {"warm": [], "sitl": []}
    start = flight.start_warm_sitl

    def recorded():
        proc = start()
        made["warm"].append(proc)
        return proc

    class Recorded(flight.EmbeddedSitl):
        def __init__(self, *a, **k):
            super().__init__(*a, **k)
            made["sitl"].append(self)

    monkeypatch.setattr(flight, "start_warm_sitl", recorded)
    monkeypatch.setattr(flight, "EmbeddedSitl", Recorded)
    return made


def _args(mission, connect=None, overrides=()):
    return Namespace(mission=mission, connect=connect, overrides=list(overrides))


def test_the_guess_reads_connect_the_overrides_and_the_file(tmp_path):
    real = tmp_path / "real.yaml"
    real.write_text(DEFAULT.read_text().replace("connection: sitl", "connection: udpin::14550"))
    assert flight.may_fly_the_mock(_args(DEFAULT))
    assert flight.may_fly_the_mock(_args(SHORT))  # vehicle: {connection: sitl, ...}
    assert not flight.may_fly_the_mock(_args(real))
    assert not flight.may_fly_the_mock(_args(DEFAULT, connect="udpin:0.0.0.0:14550"))
    assert flight.may_fly_the_mock(_args(real, connect="sitl"))
    assert flight.may_fly_the_mock(_args(real, overrides=["vehicle.connection=sitl"]))
    last = ["vehicle.connection=sitl", "vehicle.connection=udpin:0.0.0.0:14550"]
    assert not flight.may_fly_the_mock(_args(DEFAULT, overrides=last))
    assert not flight.may_fly_the_mock(_args(tmp_path / "missing.yaml"))
    bare = tmp_path / "bare.yaml"  # no connection key: the default, sitl
    bare.write_text("name: x\n# connection: udpin:0.0.0.0:14550\n")
    assert flight.may_fly_the_mock(_args(bare))


def test_the_warm_mock_is_the_one_fly_flies(tmp_path, capsys, warmed):
    out = tmp_path / "r"
    assert main(["fly", str(SHORT), "--trials", "1", "--out", str(out), "--quiet"]) == 0
    assert len(warmed["warm"]) == 1 and len(warmed["sitl"]) == 1
    assert warmed["sitl"][0].proc is warmed["warm"][0]
    assert warmed["warm"][0].poll() is not None  # stopped with the campaign


def test_bad_input_ends_the_warm_mock_before_it_listened(tmp_path, capsys, warmed):
    bad = tmp_path / "bad.yaml"
    bad.write_text(SHORT.read_text().replace("sample_time_s: 0.1", "sample_time_s: fast"))
    assert main(["fly", str(bad), "--out", str(tmp_path / "r")]) == 2
    assert "sample_time_s: expected" in capsys.readouterr().err
    assert warmed["sitl"] == [] and len(warmed["warm"]) == 1
    proc = warmed["warm"][0]
    assert proc.poll() is not None and proc.stdout.closed
    assert not (tmp_path / "r").exists()


def test_a_real_vehicle_mission_starts_no_warm_mock(tmp_path, capsys, warmed):
    rc = main(["fly", str(SHORT), "--connect", "udpin:0.0.0.0:99999", "--out", str(tmp_path)])
    assert rc == 2 and "with a port from 1 to 65535" in capsys.readouterr().err
    assert warmed == {"warm": [], "sitl": []}


def _mock(stdin: str, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [*MOCK, *args], input=stdin, capture_output=True, text=True, cwd=ROOT, timeout=60
    )


def test_args_from_stdin_at_end_of_file_ends_quietly():
    done = _mock("", "--args-from-stdin")
    assert (done.returncode, done.stdout, done.stderr) == (0, "", "")


@pytest.mark.parametrize(
    ("stdin", "args", "said"),
    [
        ("not json\n", ["--args-from-stdin"], "expected a JSON list of strings"),
        ('["--port", 0]\n', ["--args-from-stdin"], "expected a JSON list of strings"),
        ('["--args-from-stdin"]\n', ["--args-from-stdin"], "on the command line only"),
        ("[]\n", ["--args-from-stdin", "--port", "0"], "expected it alone"),
        ('["--port", "-1"]\n', ["--args-from-stdin"], "--port: expected 0..65535"),
    ],
)
def test_args_from_stdin_refuses_bad_arguments(stdin, args, said):
    done = _mock(stdin, *args)
    assert done.returncode == 2 and said in done.stderr and done.stdout == ""


def test_args_from_stdin_starts_the_mock_with_them():
    proc = subprocess.Popen(
        [*MOCK, "--args-from-stdin"],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=ROOT,
    )
    try:
        proc.stdin.write(json.dumps(["--port", "0", "--mission", str(SHORT)]) + "\n")
        proc.stdin.close()
        assert proc.stdout.readline().startswith("sitl-mock: listening on udpin:127.0.0.1:")
    finally:
        proc.terminate()
        proc.wait(30)
        proc.stdout.close()
        proc.stderr.close()
    assert proc.returncode == 0
