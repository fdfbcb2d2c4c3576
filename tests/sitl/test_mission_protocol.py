"""The mission protocol from a pymavlink (mavutil) client, on a clean link and under --loss 0.2
in both directions: upload and download with retries on both sides, and the edge cases."""

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from .client import Client, download_mission, upload_mission

pytestmark = pytest.mark.sitl


def items_for(n):
    return [
        (
            k,
            2,
            115,
            int(k == 0),
            1,
            float(k % 360),
            0.0,
            0.0,
            0.0,
            int(round(((k * 7.3) % 360 - 180) * 1e7)),
            0,
            0.0,
        )
        for k in range(n)
    ]


@pytest.fixture
def conn_factory():
    conns = []

    def make(url):
        c = mavutil.mavlink_connection(
            url, source_system=255, source_component=190, dialect="common"
        )
        conns.append(c)
        return c

    yield make
    for c in conns:
        c.close()


def handshake(conn):
    for _ in range(40):
        conn.mav.heartbeat_send(6, 8, 0, 0, 0)
        if conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.25) is not None:
            return
    raise AssertionError("no heartbeat from the mock")


@pytest.mark.parametrize("loss", ["0", "0.2"])
def test_upload_download_with_mavutil(mock_factory, conn_factory, loss):
    mock = mock_factory("--loss", loss, "--seed", "5")
    conn = conn_factory(mock.url_for_pymavlink)
    handshake(conn)
    items = items_for(50)
    assert upload_mission(conn, items, timeout_s=0.03) == mavlink.MAV_MISSION_ACCEPTED
    back = download_mission(conn, timeout_s=0.03)
    assert [(m.seq, m.frame, m.command, m.x, m.autocontinue) for m in back] == [
        (it[0], it[1], it[2], it[9], it[4]) for it in items
    ]
    mock.stop()
    assert mock.stats["mission_items"] == 50
    if loss != "0":
        assert mock.stats["rx_dropped_loss"] > 10 and mock.stats["tx_dropped_loss"] > 10


def test_protocol_edge_cases(mock_factory):
    mock = mock_factory("--lockstep", "--mission-timeout-s", "0.1", "--mission-retries", "3")
    with Client(mock.port) as c:
        assert c.hello() is not None
        c.mav.mission_request_list_send(1, 1, 0)
        assert c.recv("MISSION_COUNT").count == 0
        # plain (float) MISSION_REQUEST and MISSION_ITEM are refused: int items only
        c.mav.mission_request_send(1, 1, 0, 0)
        assert c.recv("MISSION_ACK").type == mavlink.MAV_MISSION_UNSUPPORTED
        # fence / rally not supported
        c.mav.mission_count_send(1, 1, 3, mavlink.MAV_MISSION_TYPE_FENCE)
        assert c.recv("MISSION_ACK").type == mavlink.MAV_MISSION_UNSUPPORTED
        # a wrong command in an item aborts the upload
        c.mav.mission_count_send(1, 1, 2, 0)
        assert c.recv("MISSION_REQUEST_INT").seq == 0
        c.mav.mission_item_int_send(1, 1, 0, 2, 16, 0, 1, 0, 0, 0, 0, 0, 0, 0, 0)
        assert c.recv("MISSION_ACK").type == mavlink.MAV_MISSION_UNSUPPORTED
        # out-of-range seq is ignored; the vehicle keeps asking for the one it needs
        c.mav.mission_count_send(1, 1, 2, 0)
        assert c.recv("MISSION_REQUEST_INT").seq == 0
        c.mav.mission_item_int_send(1, 1, 7, 2, 115, 0, 1, 0, 0, 0, 0, 0, 0, 0, 0)
        assert c.recv("MISSION_REQUEST_INT", timeout=2.0).seq == 0  # vehicle-side retry
        for seq in (0, 1):
            c.mav.mission_item_int_send(1, 1, seq, 2, 115, 0, 1, 0, 0, 0, 0, 10**7 * seq, 0, 0, 0)
            c.recv(("MISSION_REQUEST_INT", "MISSION_ACK"))
        # the final ACK lost: a re-sent last item gets the ACK again
        c.mav.mission_item_int_send(1, 1, 1, 2, 115, 0, 1, 0, 0, 0, 0, 10**7, 0, 0, 0)
        assert c.recv("MISSION_ACK").type == mavlink.MAV_MISSION_ACCEPTED
        c.mav.mission_request_int_send(1, 1, 99, 0)  # out of range: ignored
        c.mav.mission_set_current_send(1, 1, 1)
        assert c.recv("MISSION_CURRENT").seq == 1
        c.mav.mission_clear_all_send(1, 1, 0)
        assert c.recv("MISSION_ACK").type == mavlink.MAV_MISSION_ACCEPTED
        assert c.command(300).result == mavlink.MAV_RESULT_DENIED  # nothing to start
        # a client that goes silent mid-upload: the vehicle retries, then cancels
        c.mav.mission_count_send(1, 1, 5, 0)
        reqs = [c.recv("MISSION_REQUEST_INT", timeout=1.0) for _ in range(4)]  # 1 + 3 retries
        assert all(r is not None and r.seq == 0 for r in reqs)
        assert c.recv("MISSION_ACK", timeout=1.0).type == mavlink.MAV_MISSION_OPERATION_CANCELLED
    mock.stop()
    assert mock.stats["out_of_range_seq"] >= 2 and mock.stats["mission_upload_timeouts"] == 1


@pytest.mark.parametrize("autopilot", ["px4", "ideal"])
def test_a_mission_count_in_the_middle_of_an_upload(mock_factory, autopilot):
    """PX4 (MavlinkMissionManager::handle_mission_count, docs/autopilots.md): a MISSION_COUNT
    while its upload runs asks again for item 0 if none came yet, and is refused ("Busy", ERROR)
    once one did; the upload goes on. The ideal vehicle starts the upload over."""
    mock = mock_factory("--autopilot", autopilot, "--lockstep")
    with Client(mock.port) as c:
        assert c.hello() is not None
        c.mav.mission_count_send(1, 1, 3, 0)
        assert c.recv("MISSION_REQUEST_INT").seq == 0
        c.mav.mission_count_send(1, 1, 3, 0)  # before item 0: asked for again in both
        assert c.recv("MISSION_REQUEST_INT").seq == 0
        if autopilot == "px4":  # a waypoint: PX4 takes no CONDITION_YAW in MAV_FRAME_MISSION
            c.mav.mission_item_int_send(1, 1, 0, 6, 16, 1, 1, 0, 0, 0, 0, 0, 0, 5.0, 0)
        else:  # the ideal vehicle's player takes CONDITION_YAW items only
            c.mav.mission_item_int_send(1, 1, 0, 2, 115, 1, 1, 0, 0, 0, 0, 0, 0, 0, 0)
        assert c.recv("MISSION_REQUEST_INT").seq == 1
        c.mav.mission_count_send(1, 1, 3, 0)
        answer = c.recv(("MISSION_ACK", "MISSION_REQUEST_INT"))
        if autopilot == "px4":
            assert answer.get_type() == "MISSION_ACK"
            assert answer.type == mavlink.MAV_MISSION_ERROR
        else:
            assert answer.get_type() == "MISSION_REQUEST_INT" and answer.seq == 0
    mock.stop()
    assert mock.stats.get("mission_counts_busy", 0) == (autopilot == "px4")
