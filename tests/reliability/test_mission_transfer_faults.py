"""A mission upload through a link that drops out in the middle of the transfer.

A UDP proxy between gcs-ilc and the ideal sitl-mock lets the first items of an upload through,
then drops everything both ways for longer than the vehicle keeps a transfer it hears nothing
of (the mock: 0.5 s x 6 = 3 s; PX4 5 s, ArduPilot 8 s: docs/autopilots.md, "Mission transfer on
a bad link"). The vehicle drops the transfer; once it is heard again gcs-ilc starts the upload
again from MISSION_COUNT, and the mission the vehicle holds is the one sent, item by item."""

from __future__ import annotations

import os
import time

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

from gcs_ilc.link import open_link  # noqa: E402
from tests.reliability.udp_proxy import UdpProxy  # noqa: E402
from tests.sitl.mockproc import start_mock  # noqa: E402

pytestmark = pytest.mark.sitl

ITEM_INT = mavlink2.MAVLINK_MSG_ID_MISSION_ITEM_INT


class BlackoutProxy(UdpProxy):
    """gcs-ilc <-> proxy <-> sitl-mock; after ``after_items`` MISSION_ITEM_INT went up, nothing
    passes either way for ``blackout_s``."""

    def __init__(self, mock_port: int, after_items: int, blackout_s: float):
        super().__init__(mock_port)
        self.after_items, self.blackout_s = after_items, blackout_s
        self.items = 0
        self.dark_until = None
        self.dropped = 0
        self.start()

    def _dark(self) -> bool:
        return self.dark_until is not None and time.monotonic() < self.dark_until

    def on_up(self, data):
        if self._dark():
            self.dropped += 1
            return None
        for m in self.messages(data, "up"):
            if m.get_msgId() == ITEM_INT:
                self.items += 1
                if self.items == self.after_items and self.dark_until is None:
                    self.dark_until = time.monotonic() + self.blackout_s
        return None if self._dark() else data

    def on_down(self, data):
        if self._dark():
            self.dropped += 1
            return None
        return data


def test_an_outage_mid_upload_starts_the_transfer_again():
    with start_mock("--lockstep", "--autopilot", "ideal", trace=False, ready_timeout_s=60) as mock:
        proxy = BlackoutProxy(mock.port, after_items=20, blackout_s=4.0)
        link = open_link(
            f"udpout:127.0.0.1:{proxy.port}", transport="upload", lockstep=True, system_id=1
        )
        try:
            link.connect(timeout_s=20)
            commands = 10 + 20 * np.sin(np.arange(60) * 2 * np.pi / 40)
            items = link._items(commands)
            stats = link.upload_mission(items)
            held = link.download_mission()
        finally:
            link.close()
            proxy.close()
        vehicle = mock.stop()
    assert proxy.dropped > 0 and proxy.items > 20  # the blackout came mid-transfer
    assert vehicle["mission_upload_timeouts"] == 1  # and the vehicle dropped that transfer
    assert stats["upload_restarts"] >= 1
    assert [link._as_stored(i) for i in held] == [link._as_stored(i) for i in items]
