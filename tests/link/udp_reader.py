"""A PymavlinkLink's UDP reader thread fed datagrams from a plain socket, no vehicle: for the
reader's tests (tests/link/test_pymavlink_sitl.py, tests/reliability/test_soak_short.py) and
``benchmarks/mavsdk_memory.py --reader``. Light on purpose (no pytest): the benchmark measures
the process's heap."""

import socket
import threading
from contextlib import contextmanager

from pymavlink import mavutil


@contextmanager
def udp_reader(*kinds: str):
    """A PymavlinkLink's reader thread on a ``udpin`` connection: a function that sends it one
    datagram, the queue of the messages of ``kinds`` it dispatched, and the thread."""
    from gcs_ilc.link.pymavlink_link import PymavlinkLink

    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()
    link = PymavlinkLink(f"udpin:127.0.0.1:{port}")
    link._open()
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    thread = threading.Thread(target=link._reader, daemon=True)
    try:
        with link._subscribe(*kinds) as q:
            thread.start()
            yield (lambda data: tx.sendto(data, ("127.0.0.1", port))), q, thread
    finally:
        link._stop.set()
        thread.join(2.0)
        tx.close()
        link._conn.close()


def step_frames(k: int) -> list[bytes]:
    """The frames of a lockstep step's reports from vehicle 1/1 (k: the step)."""
    enc = mavutil.mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    enc.seq = k % 256
    t_ms = 100 * k
    msgs = [
        mavutil.mavlink.MAVLink_attitude_message(t_ms, 0.0, 0.0, k / 100, 0.0, 0.0, 0.1),
        mavutil.mavlink.MAVLink_position_target_local_ned_message(
            t_ms, 1, 0b100111111111, 0, 0, 0, 0, 0, 0, 0, 0, 0, k / 50, 0
        ),
        mavutil.mavlink.MAVLink_global_position_int_message(t_ms, 0, 0, 0, 0, 0, 0, 0, k),
    ]
    return [bytes(m.pack(enc)) for m in msgs]


READER_KINDS = ("ATTITUDE", "POSITION_TARGET_LOCAL_NED", "GLOBAL_POSITION_INT")
