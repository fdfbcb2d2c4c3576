"""What a connection that cannot work says, at connect and before any run folder exists:
signing keys that do not match the vehicle's."""

from __future__ import annotations

from pathlib import Path

import pytest

from gcs_ilc.cli import main

pytestmark = pytest.mark.sitl

ROOT = Path(__file__).resolve().parents[2]
SHORT = ROOT / "tests" / "data" / "short.yaml"


def _refused(capsys, tmp_path, url, *more) -> str:
    out = tmp_path / "run"
    rc = main(
        ["fly", str(SHORT), "--connect", url, "--out", str(out), "--quiet",
         "--set", "vehicle.connect_timeout_s=2", *more]
    )  # fmt: skip
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == 1 and len(lines) == 1 and "Traceback" not in err, err
    assert not out.exists()
    return lines[0]


def _key(tmp_path, name, byte):
    p = tmp_path / name
    p.write_text(bytes([byte] * 32).hex() + "\n")
    p.chmod(0o600)
    return p


def test_signing_mismatches_say_which(mock_factory, tmp_path, capsys):
    vehicle_key = _key(tmp_path, "vehicle.key", 0xAB)
    other_key = _key(tmp_path, "other.key", 0xCD)
    signing = mock_factory("--lockstep", "--signing-key-file", str(vehicle_key))
    url = signing.url_for_pymavlink
    line = _refused(capsys, tmp_path, url)
    assert "the vehicle signs with a key you do not have" in line
    assert "vehicle.signing_key_file" in line
    line = _refused(capsys, tmp_path, url, "--set", f"vehicle.signing_key_file={other_key}")
    assert "the vehicle signs with a different key" in line
    unsigned = mock_factory("--lockstep")
    line = _refused(
        capsys, tmp_path, unsigned.url_for_pymavlink, "--set",
        f"vehicle.signing_key_file={vehicle_key}",
    )  # fmt: skip
    assert "the vehicle does not sign its messages" in line
    line = _refused(
        capsys, tmp_path, signing.url_for_mavsdk, "--backend", "mavsdk",
        "--set", "vehicle.transport=stream",
    )  # fmt: skip
    assert "the vehicle signs with a key you do not have" in line and "pymavlink" in line
