"""Missions the tests fly, derived from the shipped ones.

``IDEAL_DEFAULT`` is missions/default.yaml flown on sitl-mock's ``ideal`` vehicle with the
upload transport: what the tests of the ideal vehicle's own behaviour (per-step echoes, the
built-in player, lost-step recovery) were written against. The default mission itself flies
the px4 personality with the stream transport."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DEFAULT = ROOT / "missions" / "default.yaml"

_SWAPS = (
    ("  transport: stream\n  start: takeoff\n  takeoff_altitude_m: 5.0\n", "  transport: upload\n"),
    ("  autopilot: px4\n", "  autopilot: ideal\n"),
)


def ideal_text(text: str) -> str:
    for old, new in _SWAPS:
        assert text.count(old) == 1, f"missions/default.yaml no longer has {old!r}"
        text = text.replace(old, new)
    return text


def _write() -> Path:
    folder = Path(tempfile.gettempdir()) / f"gcs-ilc-tests-{os.getpid()}"
    folder.mkdir(exist_ok=True)
    path = folder / "default.yaml"  # same file name: the run folders are named after it
    path.write_text(ideal_text(DEFAULT.read_text()))
    return path


IDEAL_DEFAULT = _write()
