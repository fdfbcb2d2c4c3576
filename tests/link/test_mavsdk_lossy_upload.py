"""The mavsdk backend's mission upload and verifying download over a lossy link.

A real sitl-mock process drops each packet with probability ``--loss`` in each direction
(seeded), and the real ``mavsdk`` package carries the link. MAVSDK's own MissionRaw transfer
never sends an item again (it waits for the vehicle to ask again) and gives up once one item
was asked for, or timed out, 5 times in a row (``retries = 5`` in MAVSDK's
mavlink_mission_transfer_client.h); on the ideal vehicle, whose re-request interval (0.5 s)
equals MAVSDK's default timeout, two lost exchanges in a row at one item were enough, and a
600-item upload at 10 % loss gave up (MAVSDK TIMEOUT) every time. The transfer is gcs-ilc's
(``mission_transfer.py``, retries sized from the link) through MavlinkDirect: it completes, and
the vehicle holds the mission sent, item by item."""

import numpy as np
import pytest

from gcs_ilc.link import open_link

pytestmark = pytest.mark.sitl


@pytest.mark.parametrize(("loss", "n_items", "seed"), [(0.1, 600, 1), (0.2, 200, 2)])
def test_a_lossy_upload_completes_and_the_vehicle_holds_the_mission(
    mock_factory, loss, n_items, seed
):
    mock = mock_factory("--lockstep", "--loss", str(loss), "--seed", str(seed))
    link = open_link(mock.url_for_mavsdk, backend="mavsdk", transport="upload", lockstep=True)
    try:
        link.connect(timeout_s=20)
        items = link._items(10 + 20 * np.sin(np.arange(n_items) * 2 * np.pi / 40))
        stats = {}
        link._upload_verified(items, stats)  # raises unless the download equals the upload
    finally:
        link.close()
    vehicle = mock.stop()
    # the mission the verifying download found on the vehicle, as the vehicle stores it
    assert link._verified_items == [link._as_stored(i) for i in items]
    assert stats["verify_s"] > 0 and stats["upload_resent"] > 0  # downloaded; the loss hit it
    assert vehicle["mission_uploads_completed"] == 1
    assert vehicle["mission_items_sent"] >= n_items
