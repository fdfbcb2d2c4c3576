"""A test's own sitl-mock on a port of its own: no other vehicle and no other ground station
can be on that link, so the ground station need not listen for them before it flies.

``gcs-ilc fly --connect URL`` listens 1.5 s of wall time after opening the link for another
ground station using its ids (``gcs_ilc.flight.ID_CLASH_LISTEN_S``) and, with no
``vehicle.system_id``, 1.5 s after the vehicle's first heartbeat for autopilots of other
systems (``pymavlink_link.VEHICLE_LISTEN_S``); the two overlap, so every flight's connect took
at least 1.5 s. ``gcs-ilc fly`` on its own sitl-mock (``connection: sitl``) listens for neither
(gcs_ilc/flight.py), for the same reason as here. The listening itself is
test_two_vehicles.py's to test, and it sets its own window.

``no_listen_window()`` takes both windows to 0 for the links opened inside it (a CLI flight,
``open_link``); a link opened directly can instead be given ``vehicle_listen_s = 0.0`` (its
``id_clash_listen_s`` is 0 unless flight.py sets it).

``start_mocks(args_a, args_b, ...)`` starts the mocks a test flies one after the other side
by side: each boot is a process start and seconds of imports on a loaded machine, and a
lockstep vehicle waits unmoved, its clock at 0, until the ground station steps it (no ground
station has sent it anything, so it sends nothing and its ``--loss`` draws nothing)."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager

import pytest

from gcs_ilc import flight
from gcs_ilc.link import pymavlink_link
from tests.sitl.mockproc import MockProcess, start_mock


@contextmanager
def no_listen_window():
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(flight, "ID_CLASH_LISTEN_S", 0.0)
        mp.setattr(pymavlink_link, "VEHICLE_LISTEN_S", 0.0)
        yield


def start_mocks(*arg_lists: tuple, **kwargs) -> list[MockProcess]:
    """One ``start_mock(*args, **kwargs)`` per tuple of ``arg_lists``, started side by side; if
    one fails to start, the others are cleaned up and its error raised."""
    with ThreadPoolExecutor(len(arg_lists)) as pool:
        futures = [pool.submit(start_mock, *args, **kwargs) for args in arg_lists]
    started = [f.result() for f in futures if f.exception() is None]
    if len(started) < len(arg_lists):
        for mock in started:
            mock.cleanup()
        raise next(f.exception() for f in futures if f.exception() is not None)
    return started
