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


@pytest.fixture
def shared_link(tmp_path):
    """A UDP port gcs-ilc listens on (udpin), with a sitl-mock sending to it, and
    ``impostor(sysid, compid)`` to start a second ground station (pymavlink) that sends its
    heartbeats there too, as another station on a shared radio or router would."""
    import socket
    import subprocess
    import sys
    import threading

    from pymavlink import mavutil

    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    vehicle = subprocess.Popen(
        [sys.executable, "-m", "sitl_mock", "--connect", f"udpout:127.0.0.1:{port}",
         "--lockstep", "--mission", str(SHORT)],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    stop = threading.Event()
    threads = []

    def impostor(sysid, compid):
        conn = mavutil.mavlink_connection(
            f"udpout:127.0.0.1:{port}", source_system=sysid, source_component=compid
        )

        def beat():
            while not stop.is_set():
                conn.mav.heartbeat_send(
                    mavutil.mavlink.MAV_TYPE_GCS, mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 4
                )
                stop.wait(1.0)
            conn.close()

        t = threading.Thread(target=beat, daemon=True)
        t.start()
        threads.append(t)

    yield f"udpin:127.0.0.1:{port}", impostor
    stop.set()
    for t in threads:
        t.join(2)
    vehicle.terminate()
    vehicle.wait(10)


@pytest.mark.parametrize(("backend", "ids"), [("pymavlink", (255, 190)), ("mavsdk", (245, 190))])
def test_another_ground_station_with_our_ids_is_refused(
    backend, ids, shared_link, tmp_path, capsys
):
    """Each backend's default ids (pymavlink's are QGC's and MAVProxy's too)."""
    url, impostor = shared_link
    impostor(*ids)
    if backend == "mavsdk":
        url = url.replace("udpin:", "udpin://")
    line = _refused(
        capsys, tmp_path, url, "--backend", backend, "--set", "vehicle.transport=stream",
        "--set", "vehicle.connect_timeout_s=10",
    )  # fmt: skip
    assert "another ground station (HEARTBEAT type GCS) is on the link" in line
    assert f"{ids[0]}/{ids[1]}" in line and "vehicle.gcs_system_id" in line


def test_our_ids_are_configurable(mock_factory, tmp_path, capsys):
    """vehicle.gcs_system_id / gcs_component_id are the ids every packet we send carries."""
    from gcs_ilc.link.tlog import read_tlog

    mock = mock_factory("--lockstep", "--mission", str(SHORT))
    out = tmp_path / "run"
    rc = main(
        ["fly", str(SHORT), "--connect", mock.url_for_pymavlink, "--out", str(out), "--quiet",
         "--trials", "1", "--set", "vehicle.rest_samples=5", "--set", "vehicle.gcs_system_id=200",
         "--set", "vehicle.gcs_component_id=191", "--set", "vehicle.lockstep=true"]
    )  # fmt: skip
    assert rc == 0, capsys.readouterr().err
    senders = {(p[5], p[6]) for _, p in read_tlog(out / "trials" / "0000.tlog") if p[0] == 0xFD}
    assert (200, 191) in senders and (255, 190) not in senders
