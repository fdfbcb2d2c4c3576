"""sitl-mock's command line: bad input is one line and exit status 2; options reach the config;
and the package stays independent of gcs_ilc."""

import subprocess
import sys

import pytest

from sitl_mock.__main__ import build_parser, config_from_args, main


@pytest.mark.parametrize(
    "argv,needle",
    [
        (["--loss", "1.5"], "--loss"),
        (["--plant", "1,2"], "--plant"),
        (["--outage", "3"], "--outage"),
        (["--port", "1", "--connect", "udpin:127.0.0.1:5"], "--connect and --port"),
        (["--mission", "/nonexistent.yaml"], "/nonexistent.yaml"),
        (["--speedup", "0"], "--speedup"),
        (["--connect", "udpin:127.0.0.1:x"], "--connect"),
    ],
)
def test_bad_input_is_one_line_and_status_2(argv, needle, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0] and "Traceback" not in err[0]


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


def test_sitl_mock_never_imports_gcs_ilc():
    code = (
        "import sys, sitl_mock.__main__, sitl_mock.server, sitl_mock.vehicle; "
        "bad = [m for m in sys.modules if m.split('.')[0] == 'gcs_ilc']; "
        "assert not bad, bad"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
