"""MAVLink 2 signing on the wire (--signing-key-file): the mock signs what it sends and
refuses, and counts, unsigned, forged and replayed packets; a forged packet with a future
timestamp on the real sender's stream does not lock that sender out."""

import time

import pytest

from .client import Client

pytestmark = pytest.mark.sitl

NOW_TS = int((time.time() - 1420070400) * 100_000)


# An answer is waited for up to a hang guard (a loaded machine can take seconds); a refusal is
# a PING left unanswered for REFUSED_S, with the mock's refusal counters as the proof.
ANSWER_S, REFUSED_S = 30.0, 0.5


def pinged(c, usec, timeout=ANSWER_S):
    c.mav.ping_send(usec, 1, 0, 0)
    return c.recv("PING", timeout=timeout, cond=lambda m: m.time_usec == usec) is not None


def test_signed_link_and_refusals(mock_factory, signing_key_file):
    key, path = signing_key_file
    mock = mock_factory("--lockstep", "--signing-key-file", path)
    with (
        Client(mock.port, key=key) as good,
        Client(mock.port) as plain,
        Client(mock.port, key=bytes(32), verify=False) as evil,
    ):
        assert pinged(good, 1)  # the client verifies the mock's signatures (pymavlink check)
        assert good.received_raw and all(d[2] & 1 for d in good.received_raw)  # signed
        assert not pinged(plain, 2, REFUSED_S)
        assert not pinged(evil, 3, REFUSED_S)
        # replay: the exact bytes of an authentic packet, sent again
        assert pinged(good, 4)
        good.send_raw(good.sent[-1])
        assert good.recv("PING", timeout=REFUSED_S, cond=lambda m: m.time_usec == 4) is None
        assert pinged(good, 5)
    stats = mock.stop()
    assert stats["unsigned_refused"] >= 1 and stats["forged_refused"] >= 1
    assert stats["replay_refused"] >= 1


def test_forged_future_timestamp_does_not_lock_out_real_sender(mock_factory, signing_key_file):
    key, path = signing_key_file
    mock = mock_factory("--lockstep", "--signing-key-file", path)
    with (
        Client(mock.port, key=key, link_id=3) as real,
        Client(
            mock.port, key=bytes(32), link_id=3, verify=False, timestamp=NOW_TS + 10**11
        ) as forger,
    ):  # same sys/comp/link, ~31 years ahead
        assert pinged(real, 10)
        forger.mav.ping_send(11, 1, 0, 0)
        forger.mav.command_long_send(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
        time.sleep(0.1)
        assert pinged(real, 12)
        ack = real.command(400, 1)  # the real sender still commands the vehicle
        assert ack is not None and ack.result == 0
    stats = mock.stop()
    assert stats["forged_refused"] == 2 and stats.get("replay_refused", 0) == 0
    assert stats["arms"] == 1


def test_unsigned_heartbeat_only_when_allowed(mock_factory, signing_key_file):
    key, path = signing_key_file
    mock = mock_factory("--lockstep", "--signing-key-file", path, "--allow-unsigned-heartbeat")
    with Client(mock.port) as plain:
        for _ in range(3):
            plain.mav.heartbeat_send(6, 8, 0, 0, 0)
        assert plain.recv("HEARTBEAT", timeout=ANSWER_S) is not None  # signed, read without a key
        assert not pinged(plain, 20, REFUSED_S)
    stats = mock.stop()
    assert stats["unsigned_refused"] == 1 and stats["rx_messages"] >= 3
