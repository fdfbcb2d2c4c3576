"""Two vehicles behind one ground-station port (two sitl-mock processes, systems 1 and 2, both
sending to the port gcs-ilc listens on, as on a shared radio or a MAVLink router): with
``vehicle.system_id`` the named one is flown and the other is never addressed; with none named,
gcs-ilc refuses to choose (one line, exit 1, no run folder), on both backends."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from gcs_ilc.cli import main
from gcs_ilc.errors import LinkError
from gcs_ilc.link import open_link
from gcs_ilc.link.tlog import read_tlog
from tests.link.conftest import expected_heading

pytestmark = pytest.mark.sitl

ROOT = Path(__file__).resolve().parents[2]
SHORT = ROOT / "tests" / "data" / "short.yaml"


def _wait_heartbeats(sock, sysids, timeout_s=60.0):
    """Until HEARTBEATs of every system in ``sysids`` arrived on ``sock``."""
    from pymavlink.dialects.v20 import common as mavlink2

    rx = mavlink2.MAVLink(None)
    rx.robust_parsing = True
    sock.settimeout(timeout_s)
    heard = set()
    while heard < set(sysids):
        data, _ = sock.recvfrom(65536)
        heard |= {m.get_srcSystem() for m in rx.parse_buffer(data) or [] if m.id == 0}


@pytest.fixture
def two_vehicles(tmp_path, monkeypatch):
    """``udpin:127.0.0.1:PORT`` with sitl-mock systems 1 and 2 (lockstep) sending to it, both
    heard before the test starts, and ``stats()``: each mock's counters (after it stopped), by
    system id. The link listens for other vehicles up to 5 s (VEHICLE_LISTEN_S, 1.5 s: on a
    loaded machine a heartbeat can come late; with both heard the wait ends at once)."""
    from gcs_ilc.link import pymavlink_link

    monkeypatch.setattr(pymavlink_link, "VEHICLE_LISTEN_S", 5.0)
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    procs = {}
    for sysid in (1, 2):
        procs[sysid] = subprocess.Popen(
            [sys.executable, "-m", "sitl_mock", "--connect", f"udpout:127.0.0.1:{port}",
             "--lockstep", "--system-id", str(sysid), "--initial-heading-deg", "10",
             "--stats-file", str(tmp_path / f"stats{sysid}.json")],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )  # fmt: skip
    try:
        _wait_heartbeats(s, procs)
    finally:
        s.close()

    def stats():
        for p in procs.values():
            p.terminate()
            p.wait(10)
        return {i: json.loads((tmp_path / f"stats{i}.json").read_text()) for i in procs}

    yield f"udpin:127.0.0.1:{port}", stats
    for p in procs.values():
        if p.poll() is None:
            p.kill()
            p.wait()


def _targets(tlog) -> set[int]:
    """target_system of every message gcs-ilc sent (a .tlog's outgoing packets; 0: all)."""
    from pymavlink.dialects.v20 import common as mavlink2

    rx = mavlink2.MAVLink(None, srcSystem=250, srcComponent=1)
    rx.robust_parsing = True
    out = set()
    for _, packet in read_tlog(tlog):
        for m in rx.parse_buffer(bytes(packet)) or []:
            if hasattr(m, "target_system") and m.get_srcSystem() == 255:
                out.add(m.target_system)
    return out


def test_the_named_system_is_flown_and_the_other_never_addressed(two_vehicles, tmp_path):
    url, stats = two_vehicles
    h0 = 10.0
    u = h0 + 5 * np.sin(np.arange(30) * 2 * np.pi / 30)
    link = open_link(url, transport="upload", lockstep=True, system_id=2)
    try:
        info = link.connect(timeout_s=30)
        link.set_tlog(tmp_path / "connected.tlog")
        link.rest_at(h0, 1e-6, 5, 20.0)
        rec = link.fly_trial(u, 0.1)
        link.set_tlog(None)
    finally:
        link.close()
    counters = stats()
    assert info.system_id == 2
    assert rec.valid, rec.reason
    np.testing.assert_allclose(rec.heading_deg, expected_heading(u, h0), rtol=0, atol=1e-5)
    sent_to = _targets(tmp_path / "connected.tlog")
    assert 2 in sent_to and sent_to <= {0, 2}, f"gcs-ilc addressed {sent_to}"
    assert counters[2].get("playbacks_completed") == 1, counters[2]
    assert not counters[1].get("playbacks_started") and not counters[1].get("steps"), counters[1]


@pytest.mark.parametrize("backend", ["pymavlink", "mavsdk"])
def test_two_systems_and_none_named_is_refused(two_vehicles, backend):
    url, _ = two_vehicles
    if backend == "mavsdk":
        url = url.replace("udpin:", "udpin://")
    link = open_link(url, backend=backend, transport="stream", lockstep=True)
    try:
        with pytest.raises(LinkError) as refused:
            link.connect(timeout_s=30)
    finally:
        link.close()
    msg = str(refused.value)
    assert "system ids 1 and 2" in msg and "set vehicle.system_id" in msg, msg


def test_mavsdk_takes_the_named_system(two_vehicles):
    url, _ = two_vehicles
    link = open_link(
        url.replace("udpin:", "udpin://"),
        backend="mavsdk",
        transport="stream",
        lockstep=True,
        system_id=2,
    )
    try:
        info = link.connect(timeout_s=30)
    finally:
        link.close()
    assert info.system_id == 2


def test_the_cli_refuses_in_one_line_and_makes_no_run_folder(two_vehicles, tmp_path, capsys):
    url, _ = two_vehicles
    out = tmp_path / "run"
    rc = main(
        ["fly", str(SHORT), "--connect", url, "--out", str(out), "--quiet",
         "--set", "vehicle.connect_timeout_s=30", "--set", "vehicle.lockstep=true"]
    )  # fmt: skip
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == 1 and len(lines) == 1 and "Traceback" not in err, err
    assert "system ids 1 and 2" in lines[0] and "vehicle.system_id" in lines[0]
    assert not out.exists()
