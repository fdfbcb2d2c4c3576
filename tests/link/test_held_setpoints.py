"""The lockstep window's setpoints held to go out together (``ConnectionService._holding_sends``):
several SET_POSITION_TARGET_LOCAL_NED frames in one datagram, on unsigned and signed links, and
the vehicle flies the same trial as with one setpoint per datagram."""

from __future__ import annotations

import contextlib

import numpy as np
import pytest

from gcs_ilc.link import open_link
from gcs_ilc.link.connection import ConnectionService
from tests.link.conftest import KEY_HEX
from tests.reliability.udp_proxy import UdpProxy
from tests.sitl.mockproc import start_mock

pytestmark = pytest.mark.sitl

WINDOW = 8


class SetpointsPerDatagram(UdpProxy):
    """Passes everything; counts the setpoints in each datagram gcs-ilc sent."""

    def __init__(self, mock_port: int):
        super().__init__(mock_port)
        self.counts: list[int] = []
        self.start()

    def on_up(self, data):
        n = sum(m.get_type() == "SET_POSITION_TARGET_LOCAL_NED" for m in self.messages(data, "up"))
        if n:
            self.counts.append(n)
        return data


def _fly(args, key):
    """A px4 lockstep stream trial of 40 samples with a window of WINDOW setpoints, through
    the counting proxy: (record, setpoints in each datagram that carried any)."""
    with start_mock("--lockstep", "--autopilot", "px4", *args, trace=False) as mock:
        proxy = SetpointsPerDatagram(mock.port)
        try:
            link = open_link(
                f"udpout:127.0.0.1:{proxy.port}",
                transport="stream",
                lockstep=True,
                sample_time_s=0.1,
                signing_key=key,
            )
            link.lockstep_window = WINDOW
            try:
                link.connect(10.0)
                link.prepare("takeoff", 3.0, 0.1)
                link.rest_at(0.0, 0.05, 10, 30.0)
                before = len(proxy.counts)
                rec = link.fly_trial(10.0 * np.sin(np.arange(40) / 6.0), 0.1)
            finally:
                link.close()
        finally:
            proxy.close()
    return rec, proxy.counts[before:]


@pytest.mark.parametrize("signed", [False, True], ids=["unsigned", "signed"])
def test_a_window_refill_goes_in_one_datagram_and_flies_the_same(monkeypatch, tmp_path, signed):
    args, key = [], None
    if signed:
        path = tmp_path / "signing.key"
        path.write_text(KEY_HEX + "\n")
        args, key = ["--signing-key-file", str(path)], bytes.fromhex(KEY_HEX)
    held, counts = _fly(args, key)
    assert held.valid, held.reason
    assert held.stats["lockstep_window"] == WINDOW
    assert counts[0] == WINDOW  # the trial's first refill: WINDOW setpoints, one datagram
    assert sum(counts) == 40 + held.stats.get("setpoints_resent", 0)
    if signed:
        return  # the comparison below once, unsigned
    with monkeypatch.context() as m:
        m.setattr(ConnectionService, "_holding_sends", lambda self: contextlib.nullcontext())
        alone, counts_alone = _fly(args, key)
    assert alone.valid, alone.reason
    assert set(counts_alone) == {1}  # one setpoint a datagram, as before
    np.testing.assert_array_equal(held.heading_deg, alone.heading_deg)
    np.testing.assert_array_equal(held.target_echo_deg, alone.target_echo_deg)
