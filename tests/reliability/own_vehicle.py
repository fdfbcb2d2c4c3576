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
``id_clash_listen_s`` is 0 unless flight.py sets it)."""

from __future__ import annotations

from contextlib import contextmanager

import pytest

from gcs_ilc import flight
from gcs_ilc.link import pymavlink_link


@contextmanager
def no_listen_window():
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(flight, "ID_CLASH_LISTEN_S", 0.0)
        mp.setattr(pymavlink_link, "VEHICLE_LISTEN_S", 0.0)
        yield
