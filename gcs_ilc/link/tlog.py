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
        fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)  # like the run
        self._file = os.fdopen(fd, "wb")
        self.records = 0

    @property
    def clock(self):
        """The wall clock records are stamped by (``time.time`` unless given)."""
        return self._clock

    def write(self, packet: bytes, outgoing: bool, time_s: float | None = None) -> None:
        """Record one packet; ``time_s`` defaults to now (wall clock)."""
        t = self._clock() if time_s is None else time_s
        usec = (int(t * 1e6) & ~3) | (DIRECTION_OUT if outgoing else DIRECTION_IN)
        with self._lock:
            f = self._file
            if f is None:
                return
            f.write(_STAMP.pack(usec))
            f.write(packet)
            self.records += 1

    def write_received(self, records) -> None:
        """Record packets received, ``records`` of ``(time_s, packet)`` in order: the records
        :meth:`write` makes of each with ``outgoing=False``, written in one call (the reader
        thread's datagram of several frames)."""
        pack = _STAMP.pack
        parts = []
        for t, packet in records:
            parts.append(pack(int(t * 1e6) & ~3 | DIRECTION_IN))
            parts.append(packet)
        data = b"".join(parts)
        with self._lock:
            if self._file is None:
                return
            self._file.write(data)
            self.records += len(parts) // 2

    def flush(self) -> None:
        """Push everything written so far to the file: a reader of the path (or a process
        killed after this) sees it whole, up to the last record. Not to the disk: that is
        :meth:`close`'s, which every trial reaches before it is committed (the campaign's
        ``set_tlog(None)``, before the rename of ``NNNN.tlog.partial``), and which also covers
        what the reader thread records after this call; an fsync here as well was a second
        one per trial over the same bytes."""
        with self._lock:
            if self._file is None:
                return
            self._file.flush()

    def close(self) -> None:
        """Flush, fsync and close (the records durable on disk before the trial that owns
        them is committed); further writes are ignored."""
        with self._lock:
            f, self._file = self._file, None
        if f is not None:
            try:
                f.flush()
                os.fsync(f.fileno())
            finally:  # a failed fsync (a full disk) still closes it; the error blocks the commit
                f.close()


def packet_size(data, i: int = 0) -> int:
    """Length of the MAVLink packet starting at ``data[i]`` (v1 0xFE, v2 0xFD with the signature
    flag), from its header; ValueError if no packet starts there."""
    magic = data[i]
    if magic == 0xFD:
        return 12 + data[i + 1] + (13 if data[i + 2] & 0x01 else 0)
    if magic == 0xFE:
        return 8 + data[i + 1]
    raise ValueError(f"expected a MAVLink packet at byte {i}, got 0x{magic:02x}")


def split_packets(data: bytes) -> list[bytes]:
    """The MAVLink packets of one datagram (several may share it); a truncated or foreign tail
    is returned whole as the last element, so nothing is dropped."""
    out, i = [], 0
    while i < len(data):
        try:
            size = packet_size(data, i)
        except (ValueError, IndexError):
            size = len(data) - i
        out.append(bytes(data[i : i + size]))
        i += size
    return out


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
        try:
            size = packet_size(data, i)
        except ValueError as exc:
            raise ValueError(f"{path}: {exc}") from None
        yield usec, data[i : i + size]
        i += size
