"""A UDP proxy for the reliability tests: gcs-ilc <-> proxy (a free port on 127.0.0.1) <->
sitl-mock. A subclass says what passes each way in ``_up`` (from gcs-ilc) and ``_down`` (from
the vehicle); each runs in its own thread from :meth:`start` until :meth:`close`."""

from __future__ import annotations

import socket
import threading


class UdpProxy:
    def __init__(self, mock_port: int):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # gcs-ilc's side
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.01)
        self.port = self.sock.getsockname()[1]
        self.up = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # the vehicle's side
        self.up.settimeout(0.01)
        self.mock = ("127.0.0.1", mock_port)
        self.gcs = None  # gcs-ilc's address, once it sent something
        self.stop = threading.Event()
        self.threads = [threading.Thread(target=f, daemon=True) for f in (self._down, self._up)]

    def start(self) -> None:
        for t in self.threads:
            t.start()

    def _up(self) -> None:
        raise NotImplementedError

    def _down(self) -> None:
        raise NotImplementedError

    def close(self) -> None:
        self.stop.set()
        for t in self.threads:
            t.join(2)
        self.sock.close()
        self.up.close()
