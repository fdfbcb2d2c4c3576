"""A lockstep takeoff (``prepare``: the telemetry rates, the ATTITUDE check, the climb) flown
twice, once with the ground station's reader slowed: the same TIMESYNC steps and the same
vehicle time at the end. In lockstep the vehicle's clock moves only by the ground's steps, so
how many a wait takes must follow the vehicle's reports, never how fast this process reads
them (it did: the takeoff ended at 5200 ms of vehicle time in one campaign and 6000 ms in the
next, a check after each step having read only the reports already queued)."""

from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor

import pytest

from gcs_ilc.link import open_link
from gcs_ilc.link.clock import VehicleClock
from gcs_ilc.link.connection import ConnectionService
from gcs_ilc.link.flight_ops import FlightOps
from tests.sitl.mockproc import start_mock

pytestmark = pytest.mark.sitl

TS = 0.1
READER_LAG_S = 0.01  # the reader thread descheduled just after a TIMESYNC answer, as under load


class _Prepare:
    """Counts the TIMESYNC requests (one vehicle step each, lockstep) sent during ``prepare``;
    with ``lag``, the reader thread pauses READER_LAG_S after handing over each TIMESYNC
    answer, so the step's reports that follow it reach the waiting code later."""

    def __init__(self, monkeypatch):
        self.lag = False
        self.steps = 0
        self.preparing = False
        dispatch = ConnectionService._dispatch
        send_timesync = VehicleClock._send_timesync
        prepare = FlightOps.prepare

        def lagging_dispatch(link, msg, kind):
            dispatch(link, msg, kind)
            if self.lag and self.preparing and kind == "TIMESYNC" and msg.tc1 != 0:
                time.sleep(READER_LAG_S)

        def counted_send_timesync(link, ts1_ns):
            if self.preparing and threading.current_thread() is threading.main_thread():
                self.steps += 1
            send_timesync(link, ts1_ns)

        def flagged(link, *args, **kwargs):
            self.preparing = True
            try:
                return prepare(link, *args, **kwargs)
            finally:
                self.preparing = False

        monkeypatch.setattr(ConnectionService, "_dispatch", lagging_dispatch)
        monkeypatch.setattr(VehicleClock, "_send_timesync", counted_send_timesync)
        monkeypatch.setattr(FlightOps, "prepare", flagged)


def _take_off(mock) -> tuple[float, str, tuple]:
    """The vehicle time after ``prepare`` (ms, from the last TIMESYNC answer), what it said,
    and the hover point."""
    link = open_link(mock.url_for_pymavlink, transport="stream", lockstep=True, sample_time_s=TS)
    link.vehicle_listen_s = 0.0  # our own mock on its own port (tests/reliability/own_vehicle.py)
    try:
        link.connect(10.0)
        said = link.prepare("takeoff", 3.0, TS)
        h = link.hover
        return link._vehicle_next_ms, said, (h.north_m, h.east_m, h.down_m)
    finally:
        link.close()


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_a_lockstep_takeoff_takes_the_same_steps_with_a_slow_reader(monkeypatch, autopilot):
    args = ("--lockstep", "--autopilot", autopilot)
    with ThreadPoolExecutor(2) as pool:  # each boot is a few seconds of imports
        futures = [pool.submit(start_mock, *args, trace=False) for _ in range(2)]
    mocks = [f.result() for f in futures if f.exception() is None]
    try:
        assert len(mocks) == 2, [f.exception() for f in futures]
        watch = _Prepare(monkeypatch)
        with mocks[0]:
            a = _take_off(mocks[0])
        steps_a, watch.steps, watch.lag = watch.steps, 0, True
        with mocks[1]:
            b = _take_off(mocks[1])
    finally:
        for mock in mocks:
            mock.cleanup()
    assert a[1].startswith("took off to 3 m"), a[1]
    assert steps_a > 30  # the climb: seconds of vehicle time
    assert (b[0], watch.steps) == (a[0], steps_a)
    assert b[1:] == a[1:]
