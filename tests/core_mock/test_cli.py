"""sitl-mock's command line: bad input is one line and exit status 2; options reach the config;
and the package stays independent of gcs_ilc."""

import subprocess
import sys
from pathlib import Path

import pytest

from sitl_mock.__main__ import build_parser, config_from_args, main


@pytest.mark.parametrize(
    "argv,needle",
    [
        (["--loss", "1.5"], "--loss"),
        (["--plant", "1,2"], "--plant"),
        (["--outage", "3"], "--outage"),
        (["--outage-clock", "vehicle"], "--outage-clock: expected with --outage"),
        (["--port", "1", "--connect", "udpin:127.0.0.1:5"], "--connect and --port"),
        (["--mission", "/nonexistent.yaml"], "/nonexistent.yaml"),
        (["--speedup", "0"], "--speedup"),
        (["--connect", "udpin:127.0.0.1:x"], "--connect"),
        (["--connect", "udpin:127.0.0.1:70000"], "from 0 to 65535"),
        # an unstable P(z), which gcs-ilc's mission check refuses too
        (["--plant", "0,1;1,-2.5"], "--plant: plant den: expected a stable filter"),
        (["--connect", "tcp:127.0.0.1:1"], "Connection refused"),
    ],
)
def test_bad_input_is_one_line_and_status_2(argv, needle, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0] and "Traceback" not in err[0]


def test_a_port_in_use_is_one_line_and_status_2(capsys):
    import socket

    busy = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    busy.bind(("127.0.0.1", 0))
    try:
        assert main(["--port", str(busy.getsockname()[1])]) == 2
    finally:
        busy.close()
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "cannot listen there (Address already in use)" in err[0]


def test_an_unstable_mission_plant_is_refused(tmp_path, capsys):
    m = tmp_path / "m.yaml"
    m.write_text("sample_time_s: 0.1\nsitl: {plant: {num: [0, 1], den: [1, -1.2]}}\n")
    assert main(["--mission", str(m)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "sitl.plant den: expected a stable filter" in err[0]


def test_version(capsys):
    with pytest.raises(SystemExit) as stop:
        main(["--version"])
    assert stop.value.code == 0
    assert capsys.readouterr().out.startswith("sitl-mock ")


def test_bad_key_file(tmp_path, capsys):
    key = tmp_path / "k"
    key.write_text("abc\n")
    assert main(["--signing-key-file", str(key)]) == 2
    assert "64 hexadecimal" in capsys.readouterr().err


def test_options_reach_the_config(tmp_path):
    m = tmp_path / "m.yaml"
    m.write_text(
        "sample_time_s: 0.2\nreference: {waypoints: [[0, 33], [1, 40]]}\n"
        "sitl: {noise_std_deg: 0.3, seed: 9}\n"
    )
    args = build_parser().parse_args(
        [
            "--mission",
            str(m),
            "--port",
            "0",
            "--lockstep",
            "--seed",
            "4",
            "--outage",
            "1.5,2",
            "--loss",
            "0.1",
            "--plant",
            "0 1;1 -0.5",
        ]
    )
    cfg = config_from_args(args)
    assert cfg.connect == "udpin:127.0.0.1:0" and cfg.lockstep and cfg.sample_time_s == 0.2
    assert cfg.initial_heading_deg == 33.0 and cfg.noise_std_deg == 0.3 and cfg.seed == 4
    assert cfg.outage == (1.5, 2.0) and cfg.loss == 0.1 and cfg.plant.den == (1.0, -0.5)
    assert cfg.outage_clock == "wall"
    args = build_parser().parse_args(["--outage", "1.5,2", "--outage-clock", "vehicle"])
    assert config_from_args(args).outage_clock == "vehicle"


def test_sitl_mock_never_imports_gcs_ilc():
    code = (
        "import sys, sitl_mock.__main__, sitl_mock.server, sitl_mock.vehicle; "
        "bad = [m for m in sys.modules if m.split('.')[0] == 'gcs_ilc']; "
        "assert not bad, bad"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


HEAVY = ("numpy", "scipy", "yaml", "pymavlink", "mavsdk", "matplotlib")


def _imported_after(code: str) -> set[str]:
    """The top-level packages and the modules a fresh interpreter holds after ``code``."""
    done = subprocess.run(
        [sys.executable, "-c", code + "\nimport sys; print(' '.join(sorted(sys.modules)))"],
        check=True,
        capture_output=True,
        text=True,
    )
    return set(done.stdout.split())


def test_gcs_ilc_help_imports_nothing_heavy():
    mods = _imported_after(
        "import contextlib, io, gcs_ilc.cli as c\n"
        "with contextlib.redirect_stdout(io.StringIO()):\n"
        "    try:\n"
        "        c.main(['--help'])\n"
        "    except SystemExit:\n"
        "        pass"
    )
    assert "gcs_ilc.cli" in mods
    assert not [m for m in mods if m.split(".")[0] in HEAVY]


def test_filters_and_the_butterworth_q_import_no_scipy():
    """The design of a fly (one Butterworth section, its steady state, an inverse L) and a
    trial's filtering run without scipy (1-2 s of CPU to import scipy.signal); the results are
    scipy's (tests/core/test_small_signal.py)."""
    mods = _imported_after(
        "import numpy as np\n"
        "from gcs_ilc.core.design import butterworth_q, inverse_l\n"
        "from gcs_ilc.core.filters import TransferFunction\n"
        "p = TransferFunction([0.0, 0.01241], [0.9829, -1.775, 0.8041])\n"
        "q = butterworth_q(0.5, 2, 0.1)\n"
        "e = np.linspace(0.0, 1.0, 251)\n"
        "u = q.apply(e + inverse_l(p).apply(e - p.apply(e)))\n"
    )
    assert "gcs_ilc.core.design" in mods
    assert not [m for m in mods if m.split(".")[0] == "scipy"]


def test_fly_checks_a_given_design_without_the_identification():
    """``fly`` of a mission with its model and compensator given builds the design alone:
    the identification (and its scipy.optimize, scipy.stats) is not imported for it."""
    mission = Path(__file__).resolve().parents[2] / "missions" / "default.yaml"
    mods = _imported_after(
        "from gcs_ilc.mission import load_mission\n"
        "from gcs_ilc import flight\n"
        f"flight._validate_design(load_mission({str(mission)!r}, []))\n"
    )
    assert "gcs_ilc.laws" in mods
    assert "gcs_ilc.identification" not in mods and "gcs_ilc.core.identify" not in mods


def test_a_real_time_flight_imports_what_trials_would_import_late_before_streaming():
    """Imported between trials (1-3 s), scipy.signal would stop a real-time pymavlink setpoint
    stream past PX4's 1 s offboard-loss timeout: it is imported before the stream starts when
    the vehicle is in real time, and not in lockstep."""
    code = (
        "import types, sys\n"
        "from gcs_ilc import flight\n"
        "flight._import_before_streaming(types.SimpleNamespace(lockstep={}))\n"
    )
    real_time = _imported_after(code.format(False))
    assert "scipy.signal" in real_time
    lockstep = _imported_after(code.format(True))
    assert not [m for m in lockstep if m.split(".")[0] == "scipy"]
