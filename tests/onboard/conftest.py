"""The onboard tests' fixtures: the sitl tests' ``mock_factory``, and one PX4 + companion
campaign in real time that two tests read (tests/onboard/test_upload_players.py: the ground
link's faults; tests/onboard/test_fly_equals_simulate.py: the trials against simulate)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import pytest

from tests.sitl.conftest import mock_factory  # noqa: F401 - the sitl tests' fixture
from tests.sitl.mockproc import start_mock

from .companion_proc import CompanionProcess


@dataclass(frozen=True)
class Flight:
    """What a finished campaign left: read only (every test of it shares it)."""

    mission: Path
    run: Path
    rc: int
    stats: dict
    trace: list
    mock_stderr: str


@pytest.fixture(scope="session")
def px4_companion_lossy_flight(tmp_path_factory) -> Flight:
    """Two trials of tests/data/short.yaml from a takeoff, real time, three processes:
    ``sitl-mock --autopilot px4`` (with its trace), ``gcs-ilc onboard`` between it and the
    ground, and ``gcs-ilc fly``; the ground link (companion <-> gcs-ilc) loses 20 % of the
    frames each way and is cut for 3 s in the middle of trial 0 (``--gcs-outage 2,3``). The
    vehicle's side of the companion (the setpoints it plays, the trace) is not on that link."""
    from .test_upload_players import _fly, _mission

    tmp = tmp_path_factory.mktemp("px4-companion")
    mission = _mission(tmp, 2, ", rest_samples: 30, lockstep: false")
    with start_mock(
        "--autopilot", "px4", "--mission", str(mission), "--rt-priority", "20"
    ) as mock:  # fmt: skip
        comp = CompanionProcess(mock.port, "--gcs-loss", "0.2", "--gcs-outage", "2,3")
        try:
            rc = _fly(mission, f"udpout:127.0.0.1:{comp.port}", tmp / "fly")
        finally:
            comp.cleanup()
        stats = mock.stop() or {}
    return Flight(mission, tmp / "fly", rc, stats, mock.trace(), mock.stderr_text())
