"""Which HEARTBEAT is a vehicle's autopilot, and the receive buffer (no vehicle needed)."""

from __future__ import annotations

import socket
from types import SimpleNamespace

from gcs_ilc.link.connection import RCVBUF_BYTES, enlarge_receive_buffer, is_autopilot_heartbeat
from gcs_ilc.link.mav import mavlink


def _hb(mav_type, autopilot):
    return SimpleNamespace(type=mav_type, autopilot=autopilot)


def test_autopilots_are_vehicles_and_ground_stations_companions_and_peripherals_are_not():
    px4, apm, generic = (
        mavlink.MAV_AUTOPILOT_PX4,
        mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
        mavlink.MAV_AUTOPILOT_GENERIC,
    )
    assert is_autopilot_heartbeat(_hb(mavlink.MAV_TYPE_QUADROTOR, px4))
    assert is_autopilot_heartbeat(_hb(mavlink.MAV_TYPE_HEXAROTOR, apm))
    assert is_autopilot_heartbeat(_hb(mavlink.MAV_TYPE_GENERIC, generic))  # refused later
    assert not is_autopilot_heartbeat(
        _hb(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_INVALID)
    )
    for peripheral in ("GCS", "ONBOARD_CONTROLLER", "CAMERA", "GIMBAL", "ADSB"):
        assert not is_autopilot_heartbeat(_hb(getattr(mavlink, f"MAV_TYPE_{peripheral}"), generic))


def test_the_udp_receive_buffer_is_enlarged_and_other_sockets_are_left_alone():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as udp:
        before = udp.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
        granted = enlarge_receive_buffer(udp)
        assert granted == udp.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
        assert granted >= min(before, RCVBUF_BYTES)  # never smaller; the kernel caps it
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as tcp:
        assert enlarge_receive_buffer(tcp) == 0
    assert enlarge_receive_buffer(None) == 0
