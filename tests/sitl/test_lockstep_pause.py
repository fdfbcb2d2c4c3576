"""Lockstep on a slow ground station: a pause longer than the offboard timeout changes nothing.

In lockstep the vehicle clock moves only on the ground's steps, so the ideal vehicle counts its
OFFBOARD setpoint timeout on that clock (as PX4's COM_OF_LOSS_T and ArduPilot's GUID_TIMEOUT
count the simulator's time in lockstep SITL, docs/autopilots.md "Setpoint timeouts"). A ground
station held up for longer than the timeout (a loaded machine) then flies the same trial.
"""

import math
import time

import numpy as np
import pytest

from gcs_ilc.link import open_link
from tests.link.conftest import expected_heading
from tests.reliability.udp_proxy import UdpProxy

from .client import Client

pytestmark = pytest.mark.sitl

TIMEOUT_S = 0.5  # the vehicle's offboard timeout (--offboard-timeout-s)
HOLD_S = 1.2  # the pause: over the timeout, under the ground's 3 s heartbeat rule
PAUSE_AFTER_MS = 3000  # vehicle time into the trial at which the pause starts
H0 = 0.0


class PauseProxy(UdpProxy):
    """Holds the vehicle's reports for HOLD_S once, PAUSE_AFTER_MS of vehicle time after
    ``arm()``: the ground waits for them, so no setpoint reaches the vehicle meanwhile (a ground
    station that stalls); counts the longest wall gap between two setpoints for new steps."""

    def __init__(self, mock_port: int, pause: bool):
        super().__init__(mock_port)
        self.pause = pause
        self.armed_from_ms = None  # vehicle time when armed (the first report after arm())
        self.armed = False
        self.paused = False
        self.last_step_ms = -1
        self.last_step_wall = None
        self.longest_gap_s = 0.0

    def arm(self) -> None:
        self.armed = True

    def on_up(self, data):
        for m in self.messages(data, "up"):
            if m.get_type() != "SET_POSITION_TARGET_LOCAL_NED":
                continue
            if m.time_boot_ms > self.last_step_ms:  # a setpoint for a new step
                now = time.monotonic()
                if self.armed and self.last_step_wall is not None:
                    self.longest_gap_s = max(self.longest_gap_s, now - self.last_step_wall)
                self.last_step_ms, self.last_step_wall = m.time_boot_ms, now
        return data

    def on_down(self, data):
        if self.armed and self.pause and not self.paused:
            for m in self.messages(data, "down"):
                if m.get_type() != "ATTITUDE":
                    continue
                if self.armed_from_ms is None:
                    self.armed_from_ms = m.time_boot_ms
                elif m.time_boot_ms >= self.armed_from_ms + PAUSE_AFTER_MS:
                    self.paused = True
                    self.hold_down(HOLD_S)
                    break
        return data


def _fly(mock_factory, pause: bool):
    mock = mock_factory(
        "--lockstep", "--initial-heading-deg", H0, "--offboard-timeout-s", TIMEOUT_S
    )
    proxy = PauseProxy(mock.port, pause)
    proxy.start()
    u = H0 + 20.0 * np.sin(np.arange(100) * 2 * np.pi / 40)
    try:
        link = open_link(f"udpout:127.0.0.1:{proxy.port}", transport="stream", lockstep=True)
        try:
            link.connect(timeout_s=5)
            link.rest_at(H0, 1e-6, 5, 5.0)
            proxy.arm()
            rec = link.fly_trial(u, 0.1)
        finally:
            link.close()
    finally:
        proxy.close()
    return rec, proxy, mock.stop(), u


def test_a_ground_paused_past_the_offboard_timeout_flies_the_same_trial(mock_factory):
    """The reports held 1.2 s mid-trial, so no setpoint for a new step reaches the vehicle for
    more than its 0.5 s timeout: the trial stays valid, the vehicle never leaves OFFBOARD, and
    the samples are byte-identical to the same trial flown without the pause. (With the
    timeout on the wall clock the vehicle fell back to AUTO.LOITER in the pause and the trial
    was spoiled.)"""
    ref, ref_proxy, ref_stats, u = _fly(mock_factory, pause=False)
    rec, proxy, stats, _ = _fly(mock_factory, pause=True)
    assert proxy.paused and proxy.longest_gap_s > TIMEOUT_S  # the fault really happened
    assert ref.valid, ref.reason
    assert rec.valid, rec.reason
    assert stats.get("offboard_timeouts", 0) == 0 == ref_stats.get("offboard_timeouts", 0)
    assert np.array_equal(rec.vehicle_time_ms, ref.vehicle_time_ms)
    assert np.array_equal(rec.heading_deg, ref.heading_deg)
    assert np.array_equal(rec.target_echo_deg, ref.target_echo_deg)
    np.testing.assert_allclose(rec.heading_deg, expected_heading(u, H0), rtol=0, atol=1e-5)


LOITER, OFFBOARD = 0x03040000, 0x00060000


def _offboard(c) -> None:
    """Arm, one setpoint (a step in lockstep), OFFBOARD accepted."""
    c.hello()
    assert c.command(400, 1).result == 0
    c.mav.set_position_target_local_ned_send(
        0, 1, 1, 1, 0x9F8, 0, 0, 0, 0, 0, 0, 0, 0, 0, math.radians(10.0), 0
    )
    assert c.command(176, 129, 6, 0).result == 0


def test_in_real_time_the_offboard_timeout_stays_on_the_wall_clock(mock_factory):
    """Real time: setpoints stop, OFFBOARD falls back to AUTO.LOITER after 0.3 wall seconds."""
    mock = mock_factory("--offboard-timeout-s", "0.3")
    with Client(mock.port) as c:
        _offboard(c)
        assert c.recv("HEARTBEAT", timeout=3.0, cond=lambda m: m.custom_mode == LOITER)
    assert mock.stop()["offboard_timeouts"] == 1


def test_an_outage_on_the_vehicle_clock_flies_on_and_times_out_on_it(mock_factory):
    """--outage-clock vehicle in lockstep: the vehicle flies on without the ground for the
    outage's 2 s of vehicle time (20 steps of the mock's own), and 1 s in it (COM_OF_LOSS_T's
    rule on the vehicle clock) falls back to AUTO.LOITER; then the link is back."""
    mock = mock_factory("--lockstep", "--outage", "0.2,2", "--outage-clock", "vehicle")
    with Client(mock.port) as c:
        _offboard(c)
        c.mav.set_position_target_local_ned_send(  # the second step: the outage begins
            0, 1, 1, 1, 0x9F8, 0, 0, 0, 0, 0, 0, 0, 0, 0, math.radians(10.0), 0
        )
        hb = c.recv("HEARTBEAT", timeout=6.0, cond=lambda m: m.custom_mode == LOITER)
        assert hb is not None
        c.drain()
        assert c.command(512, 30).result == 0  # ATTITUDE now: the clock ran on by itself
        assert c.recv("ATTITUDE").time_boot_ms == 2200
    stats = mock.stop()
    assert stats["outage_steps"] == 20 and stats["offboard_timeouts"] == 1
