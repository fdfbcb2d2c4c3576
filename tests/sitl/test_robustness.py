"""Garbage over UDP: >= 100 000 random or mutated frames, after which the mock still answers."""

import time

import pytest

from tests.core_mock.test_framing import mutated_frames

from .client import Client

pytestmark = pytest.mark.sitl

N_FRAMES = 100_000


def test_fuzz_over_udp_then_still_answers(mock_factory):
    mock = mock_factory("--lockstep")
    with Client(mock.port) as c:
        assert c.hello() is not None
        t0 = time.monotonic()
        batch = []
        for i, frame in enumerate(mutated_frames(N_FRAMES, seed=23)):
            batch.append(frame)
            if len(batch) == 500 or i == N_FRAMES - 1:
                for f in batch:
                    c.send_raw(f)
                batch.clear()
                # flow control: a PING round trip every 500 frames keeps the socket from
                # overflowing, so every frame is really parsed by the mock
                c.mav.ping_send(i, i % 2**32, 0, 0)
                assert c.recv("PING", timeout=5.0, cond=lambda m, i=i: m.time_usec == i), i
        elapsed = time.monotonic() - t0
        c.drain()
        c.mav.ping_send(42, 7, 0, 0)
        assert c.recv("PING", cond=lambda m: m.time_usec == 42) is not None
        ack = c.command(512, 148)
        assert ack is not None and ack.result == 0
        assert c.recv("AUTOPILOT_VERSION") is not None
        hb = c.hello()
        assert hb is not None
    stats = mock.stop()
    assert stats["rx_datagrams"] >= N_FRAMES
    assert stats["rx_bad_crc"] > 1000 and stats["rx_truncated"] > 1000
    assert stats["invalid_values"] > 0 and stats["out_of_range_seq"] > 0
    assert stats.get("rx_handler_errors", 0) == 0
    print(f"fuzz over UDP: {N_FRAMES / elapsed:.0f} frames/s")
