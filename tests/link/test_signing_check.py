"""The receive-side signature check verifies the HMAC before it stores the stream timestamp."""

import os
import types

os.environ.setdefault("MAVLINK20", "1")

from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

from gcs_ilc.link.pymavlink_link import _verify_first_check_signature  # noqa: E402

KEY = bytes(range(32))


class _Sink:
    def __init__(self):
        self.packets = []

    def write(self, buf):
        self.packets.append(bytes(buf))


def _signer(key, timestamp):
    sink = _Sink()
    mav = mavlink2.MAVLink(sink, srcSystem=1, srcComponent=1)
    mav.signing.secret_key = key
    mav.signing.sign_outgoing = True
    mav.signing.link_id = 0
    mav.signing.timestamp = timestamp
    return mav, sink


def _receiver(verify_first: bool):
    mav = mavlink2.MAVLink(_Sink(), srcSystem=255, srcComponent=190)
    mav.signing.secret_key = KEY
    mav.signing.sign_outgoing = True
    mav.signing.timestamp = 1000
    mav.robust_parsing = True
    if verify_first:
        mav.check_signature = types.MethodType(_verify_first_check_signature, mav)
    return mav


def _heartbeats_accepted(rx, packets):
    got = []
    for p in packets:
        m = rx.parse_char(p)
        got.append(m is not None and m.get_type() == "HEARTBEAT")
    return got


def test_forged_future_timestamp_does_not_lock_out_the_real_sender():
    """A forged packet (wrong key) with a far-future timestamp on the vehicle's stream is
    refused, and the vehicle's next genuine packet is still accepted."""
    forger, forged = _signer(bytes(32), 10**12)
    forger.heartbeat_send(2, 12, 0, 0, 4)
    real, genuine = _signer(KEY, 2000)
    real.heartbeat_send(2, 12, 0, 0, 4)
    real.heartbeat_send(2, 12, 0, 0, 4)
    rx = _receiver(verify_first=True)
    assert _heartbeats_accepted(rx, [genuine.packets[0]]) == [True]
    assert _heartbeats_accepted(rx, forged.packets) == [False]
    assert _heartbeats_accepted(rx, [genuine.packets[1]]) == [True]
    # a replay of an accepted packet is refused
    assert _heartbeats_accepted(rx, [genuine.packets[1]]) == [False]


def test_unsigned_is_refused():
    sink = _Sink()
    mavlink2.MAVLink(sink, srcSystem=1, srcComponent=1).heartbeat_send(2, 12, 0, 0, 4)
    assert _heartbeats_accepted(_receiver(verify_first=True), sink.packets) == [False]
