"""A fault proxy for the reliability tests: gcs-ilc <-> proxy <-> sitl-mock over UDP on 127.0.0.1.

gcs-ilc connects to ``udpout:127.0.0.1:{proxy.port}``; the proxy forwards to the mock's port.
Two threads, one a direction, pass each datagram through a hook a subclass overrides:

- ``on_up(data)``: a datagram gcs-ilc sent; returns what goes on to the vehicle (``None``:
  dropped). The default passes it unchanged.
- ``on_down(data)``: a datagram of the vehicle's; returns what goes on to gcs-ilc (``None``:
  dropped). Not called before gcs-ilc sent anything (there is nowhere to send it yet).
- ``on_idle()``: on the uplink thread after each datagram and at least every ``POLL_S``
  when none comes (to inject traffic at a steady pace).

and helpers a hook can call: ``hold_down(seconds)`` (keep the downlink, in order, from this
datagram on and send it all at once after ``seconds``), ``to_gcs(data)`` and
``to_vehicle(data)`` (inject a datagram; what gcs-ilc or the vehicle sees as coming from the
other end), and ``messages(data, direction)`` (the MAVLink messages in a datagram, each
direction with its own parser, so a message split across datagrams is not lost). ``Frames``
collects what a ``pymavlink`` MAVLink object "sends", to forge or inject messages.

Use: ``proxy = MyProxy(mock.port); proxy.start()``, then ``proxy.close()`` (joins the threads
and closes both sockets).
"""

from __future__ import annotations

import socket
import threading
import time
from collections import deque
from contextlib import contextmanager

from pymavlink.dialects.v20 import common as mavlink2

POLL_S = 0.01  # each thread's receive timeout: how often holds are released and idle runs


class Frames:
    """A file for ``mavlink2.MAVLink``: keeps each frame it is given in ``buf``."""

    def __init__(self):
        self.buf: list[bytes] = []

    def write(self, b) -> None:
        self.buf.append(bytes(b))

    def take(self) -> list[bytes]:
        """The frames written since the last take, in order."""
        out, self.buf = self.buf, []
        return out


def mavlink_parser() -> mavlink2.MAVLink:
    """A parser that tolerates garbage (skips it) and sends nothing."""
    p = mavlink2.MAVLink(Frames(), srcSystem=250, srcComponent=1)
    p.robust_parsing = True
    return p


class UdpProxy:
    """See the module docstring."""

    def __init__(self, mock_port: int):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # gcs-ilc's side
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(POLL_S)
        self.port = self.sock.getsockname()[1]
        self.up = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # the vehicle's side
        self.up.settimeout(POLL_S)
        self.mock = ("127.0.0.1", mock_port)
        self.gcs = None  # gcs-ilc's address, once it sent something
        self.stop = threading.Event()
        self._parsers = {"up": mavlink_parser(), "down": mavlink_parser()}
        self._held: deque[bytes] = deque()
        self._hold_until = 0.0
        self.threads = [
            threading.Thread(target=f, daemon=True) for f in (self._down_loop, self._up_loop)
        ]

    # hooks
    def on_up(self, data: bytes) -> bytes | None:
        return data

    def on_down(self, data: bytes) -> bytes | None:
        return data

    def on_idle(self) -> None:
        pass

    # helpers for the hooks
    def messages(self, data: bytes, direction: str) -> list:
        """The MAVLink messages in ``data``; ``direction`` "up" (from gcs-ilc) or "down"."""
        return self._parsers[direction].parse_buffer(data) or []

    def hold_down(self, seconds: float) -> None:
        """Keep the downlink from this datagram on for ``seconds``; then send it all, in order."""
        self._hold_until = time.monotonic() + seconds

    def to_gcs(self, data: bytes) -> None:
        if self.gcs is not None:
            self.sock.sendto(data, self.gcs)

    def to_vehicle(self, data: bytes) -> None:
        self.up.sendto(data, self.mock)

    # the loops
    def start(self) -> None:
        for t in self.threads:
            t.start()

    def _up_loop(self) -> None:
        while not self.stop.is_set():
            try:
                data, addr = self.sock.recvfrom(65536)
            except TimeoutError:
                self.on_idle()
                continue
            self.gcs = addr
            out = self.on_up(data)
            if out is not None:
                self.up.sendto(out, self.mock)
            self.on_idle()

    def _down_loop(self) -> None:
        while not self.stop.is_set():
            try:
                data, _ = self.up.recvfrom(65536)
            except TimeoutError:
                data = None
            if data is not None and self.gcs is not None:
                out = self.on_down(data)
                if out is not None:
                    self._held.append(out)
            if time.monotonic() >= self._hold_until:
                while self._held:
                    self.sock.sendto(self._held.popleft(), self.gcs)

    def close(self) -> None:
        self.stop.set()
        for t in self.threads:
            t.join(2)
        self.sock.close()
        self.up.close()


def rested_mock_args(autopilot: str) -> tuple[str, ...]:
    """The sitl-mock options of ``rested_link_through`` (for a mock started beforehand)."""
    return ("--lockstep", "--autopilot", autopilot)


@contextmanager
def rested_link_through(make_proxy, autopilot: str, sample_time_s: float, mock=None):
    """A lockstep sitl-mock of ``autopilot`` behind ``make_proxy(mock_port)`` (a started
    proxy), and a lockstep stream link through it, connected, taken off to 3 m (px4, ardupilot;
    the ideal vehicle hovers from the start) and rested at 0 deg (10 samples within 0.05 deg);
    yields (link, proxy), both closed on exit, and the mock stopped. ``mock``: one started
    with ``rested_mock_args(autopilot)`` (own_vehicle.start_mocks), else one is started here."""
    from gcs_ilc.link import open_link
    from tests.sitl.mockproc import start_mock

    if mock is None:
        mock = start_mock(*rested_mock_args(autopilot), trace=False)
    with mock:
        proxy = make_proxy(mock.port)
        try:
            link = open_link(
                f"udpout:127.0.0.1:{proxy.port}",
                transport="stream",
                lockstep=True,
                sample_time_s=sample_time_s,
            )
            link.vehicle_listen_s = 0.0  # our own mock behind our own proxy (own_vehicle.py)
            try:
                link.connect(10.0)
                if autopilot != "ideal":
                    link.prepare("takeoff", 3.0, sample_time_s)
                link.rest_at(0.0, 0.05, 10, 30.0)
                yield link, proxy
            finally:
                link.close()
        finally:
            proxy.close()
