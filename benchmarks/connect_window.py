"""What the wait for other vehicles costs at connect: one sitl-mock (lockstep, ideal vehicle),
both backends, connect() timed five times each way (median, min, max).

With no ``vehicle.system_id`` the link listens for 1.5 heartbeat periods after the vehicle's
first heartbeat (VEHICLE_LISTEN_S) for autopilots of other systems; ``gcs-ilc fly`` on an
external link also listens 1.5 s after opening for a ground station with its ids
(ID_CLASH_LISTEN_S), and the two waits overlap. Run: ``python benchmarks/connect_window.py``.
"""

from __future__ import annotations

import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from gcs_ilc.flight import ID_CLASH_LISTEN_S  # noqa: E402
from gcs_ilc.link import open_link  # noqa: E402
from tests.sitl.mockproc import start_mock  # noqa: E402

CASES = (
    ("open_link, no system_id (the window)", None, None, 0.0),
    ("open_link, window off", None, 0.0, 0.0),
    ("open_link, system_id 1", 1, None, 0.0),
    ("as fly on an external link, no system_id", None, None, ID_CLASH_LISTEN_S),
    ("as fly on an external link, window off", None, 0.0, ID_CLASH_LISTEN_S),
)


def connect_s(mock, backend, system_id, listen_s, clash_s) -> float:
    url = mock.url_for_pymavlink if backend == "pymavlink" else mock.url_for_mavsdk
    link = open_link(url, backend=backend, transport="upload", lockstep=True, system_id=system_id)
    link.id_clash_listen_s = clash_s
    if listen_s is not None:
        link.vehicle_listen_s = listen_s
    try:
        t = time.monotonic()
        link.connect(20)
        return time.monotonic() - t
    finally:
        link.close()


def main(repeat: int = 5) -> None:
    print("| backend | connect | median | min | max |")
    print("|---|---|---|---|---|")
    with start_mock("--lockstep", trace=False) as mock:
        for backend in ("pymavlink", "mavsdk"):
            for label, sysid, listen_s, clash_s in CASES:
                ts = [connect_s(mock, backend, sysid, listen_s, clash_s) for _ in range(repeat)]
                print(
                    f"| {backend} | {label} | {statistics.median(ts):.3f} s | {min(ts):.3f} s "
                    f"| {max(ts):.3f} s |"
                )
    print(f"\n{repeat} connects each, one sitl-mock --lockstep on 127.0.0.1.")


if __name__ == "__main__":
    main()
