"""Vehicle links: one interface (:mod:`gcs_ilc.link.base`), two MAVLink backends.

``open_link`` is the one way the campaign gets a link; backends are imported lazily so that
``gcs-ilc simulate`` needs neither pymavlink nor mavsdk at import time.
"""

from __future__ import annotations

import re

from gcs_ilc.errors import MissionError
from gcs_ilc.link.base import ProgressCallback, TrialRecord, VehicleInfo, VehicleLink

BACKENDS = ("pymavlink", "mavsdk")
TRANSPORTS = ("upload", "stream")

__all__ = [
    "BACKENDS",
    "TRANSPORTS",
    "ProgressCallback",
    "TrialRecord",
    "VehicleInfo",
    "VehicleLink",
    "open_link",
]


_PYMAVLINK_URL = re.compile(
    # network: kind:host:port (a host never starts with "/": "udpout://..." is MAVSDK's form)
    r"^(udpin|udpout|udp|udpbcast|tcp|tcpin):(?!/)[^:\s]*:(?P<port>\d{1,5})$"
    r"|^(/|COM\d)[^,\s]*(,\d+)?$"  # serial device, optional baud
)
_MAVSDK_URL = re.compile(
    r"^(udpin|udpout|udp|tcpin|tcpout|tcp)://[^:\s/]*:(?P<port>\d{1,5})$|^serial://\S+$"
)


def require_backend(backend: str) -> None:
    """The mavsdk backend is an extra: say how to get it rather than fail deep inside."""
    if backend == "mavsdk":
        import importlib.util

        if importlib.util.find_spec("mavsdk") is None:
            raise MissionError(
                [
                    "--backend: expected the mavsdk package for the mavsdk backend (install it"
                    " with: pip install 'gcs-ilc[mavsdk]'), got it not installed"
                ]
            )


def check_url(url: str, backend: str = "pymavlink") -> str | None:
    """None when ``url`` has the form ``backend`` takes, else what was expected (no I/O)."""
    if backend == "mavsdk":
        ok = _MAVSDK_URL.match(url)
        expected = "a MAVSDK URL such as udpin://0.0.0.0:14540 or serial:///dev/ttyACM0:57600"
    else:
        ok = _PYMAVLINK_URL.match(url)
        expected = "a mavutil URL such as udpin:0.0.0.0:14550, tcp:host:5760 or /dev/ttyACM0,57600"
        if "://" in url:
            expected += " (udpout://... is the mavsdk backend's form: --backend mavsdk)"
    if ok and ok.group("port") is not None and not 0 < int(ok.group("port")) <= 65535:
        return expected + " with a port from 1 to 65535"
    return None if ok else expected


def link_class(backend: str):
    """The link class of ``backend`` ("pymavlink" or "mavsdk"), its module imported on first
    call (pymavlink's: 0.2-0.3 s of CPU)."""
    if backend == "pymavlink":
        from gcs_ilc.link.pymavlink_link import PymavlinkLink

        return PymavlinkLink
    from gcs_ilc.link.mavsdk_link import MavsdkLink

    return MavsdkLink


def open_link(
    url: str,
    backend: str = "pymavlink",
    transport: str = "upload",
    signing_key: bytes | None = None,
    lockstep: bool | None = False,
    sample_time_s: float = 0.1,
    link_timeout_s: float = 30.0,
    gcs_ids: tuple[int | None, int | None] = (None, None),
    player: str = "auto",
    system_id: int | None = None,
) -> VehicleLink:
    """A :class:`VehicleLink` for ``url`` (not yet connected: call ``connect()``).

    ``url`` is a mavutil string for the pymavlink backend (``udpout:127.0.0.1:14540``,
    ``udpin:0.0.0.0:14550``, ``tcp:host:port``, ``/dev/ttyACM0,57600``) and a MAVSDK URL for
    the mavsdk backend (``udpout://127.0.0.1:14540``, ``udpin://0.0.0.0:14550``); ``lockstep``
    says the vehicle's clock advances only when stepped (sitl-mock ``--lockstep``); None
    measures the vehicle's clock at connect (:mod:`gcs_ilc.link.clock_rate`): lockstep or real
    time from it, and a stream refused against a clock running faster or slower than ours;
    ``link_timeout_s`` is how long the vehicle may be silent before the link gives up on it
    (shorter outages are ridden through: commands are retried meanwhile). The mavsdk
    backend refuses a signing key (LinkError): MAVSDK has no MAVLink 2 signing. ``gcs_ids``
    are our MAVLink (system, component) ids (None: the backend's own, 255/190 for pymavlink,
    245/190 for MAVSDK). ``system_id`` names the vehicle's MAVLink system: only its messages
    are taken; None takes the one autopilot on the link and refuses (LinkError) when
    autopilots of several systems are heard at connect.
    """
    ids = {}
    if gcs_ids[0] is not None:
        ids["source_system"] = int(gcs_ids[0])
    if gcs_ids[1] is not None:
        ids["source_component"] = int(gcs_ids[1])
    if backend not in BACKENDS:
        raise ValueError(f"backend: expected one of {', '.join(BACKENDS)}, got {backend!r}")
    if transport not in TRANSPORTS:
        raise ValueError(f"transport: expected one of {', '.join(TRANSPORTS)}, got {transport!r}")
    # the onboard player is the pymavlink backend's only (MavsdkLink takes no player)
    player_arg = {"player": player} if backend == "pymavlink" else {}
    return link_class(backend)(
        url,
        transport=transport,
        signing_key=signing_key,
        lockstep=lockstep,
        sample_time_s=sample_time_s,
        link_timeout_s=link_timeout_s,
        **ids,
        **player_arg,
        system_id=system_id,
    )
