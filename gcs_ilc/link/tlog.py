""".tlog writer: raw MAVLink traffic in both directions, as MAVProxy and QGroundControl write it.

A .tlog is a plain sequence of records with no file header: an 8-byte big-endian uint64 of
microseconds since the Unix epoch, then one raw MAVLink packet (v1 or v2, signature included).
Following MAVProxy, the two low bits of the timestamp carry the direction: 0 for a packet
received from the vehicle, 3 for a packet the ground station sent. ``mavutil.mavlink_connection``
on the file, ``mavlogdump.py`` and MAVExplorer read it back.
"""

from __future__ import annotations

import os
import struct
import threading
import time

_STAMP = struct.Struct(">Q")
DIRECTION_IN = 0
DIRECTION_OUT = 3


class TlogWriter:
    """Append raw packets to a .tlog; safe to call from several threads."""

    def __init__(self, path: str | os.PathLike, clock=time.time):
        self.path = os.fspath(path)
        self._clock = clock
        self._lock = threading.Lock()
        self._file = open(self.path, "wb")  # noqa: SIM115 - closed in close()
        self.records = 0

    def write(self, packet: bytes, outgoing: bool, time_s: float | None = None) -> None:
        """Record one packet; ``time_s`` defaults to now (wall clock)."""
        t = self._clock() if time_s is None else time_s
        usec = (int(t * 1e6) & ~3) | (DIRECTION_OUT if outgoing else DIRECTION_IN)
        with self._lock:
            if self._file is None:
                return
            self._file.write(_STAMP.pack(usec) + bytes(packet))
            self.records += 1

    def flush(self) -> None:
        """Push everything written so far to the file (and the disk)."""
        with self._lock:
            if self._file is None:
                return
            self._file.flush()
            os.fsync(self._file.fileno())

    def close(self) -> None:
        """Flush and close; further writes are ignored."""
        with self._lock:
            f, self._file = self._file, None
        if f is not None:
            f.flush()
            os.fsync(f.fileno())
            f.close()


def read_tlog(path: str | os.PathLike):
    """Yield ``(usec, packet_bytes)`` records of a .tlog by framing each MAVLink packet from its
    header (v1 0xFE, v2 0xFD with the signature flag). For tests and tools; pymavlink reads the
    same files with ``mavutil.mavlink_connection(path)``."""
    with open(os.fspath(path), "rb") as f:
        data = f.read()
    i = 0
    while i + 8 < len(data):
        (usec,) = _STAMP.unpack_from(data, i)
        i += 8
        magic = data[i]
        if magic == 0xFD:
            length = data[i + 1]
            incompat = data[i + 2]
            size = 10 + length + 2 + (13 if incompat & 0x01 else 0)
        elif magic == 0xFE:
            size = 6 + data[i + 1] + 2
        else:
            raise ValueError(f"{path}: expected a MAVLink packet at byte {i}, got 0x{magic:02x}")
        yield usec, data[i:i + size]
        i += size
