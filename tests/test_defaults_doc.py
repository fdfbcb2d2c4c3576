"""docs/defaults.md is generated from the mission validator and must be up to date."""

from __future__ import annotations

import dataclasses
import importlib.util
import subprocess
import sys
from pathlib import Path

import pytest

from gcs_ilc.mission import (
    IlcSpec,
    SafetySpec,
    SitlSpec,
    VehicleSpec,
    load_mission,
    parse_mission_text,
)

ROOT = Path(__file__).resolve().parents[1]


def _script():
    path = ROOT / "docs" / "make_defaults.py"
    spec = importlib.util.spec_from_file_location("make_defaults", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_defaults_md_is_up_to_date():
    text = (ROOT / "docs" / "defaults.md").read_text()
    assert text == _script().render(), "run: python docs/make_defaults.py"
    proc = subprocess.run(
        [sys.executable, str(ROOT / "docs" / "make_defaults.py"), "--check"],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 0, proc.stderr


def test_every_key_with_a_default_is_described():
    assert "(not described)" not in _script().render()


@pytest.mark.parametrize(
    "section,cls",
    [("ilc", IlcSpec), ("vehicle", VehicleSpec), ("sitl", SitlSpec), ("safety", SafetySpec)],
)
def test_validator_defaults_equal_the_dataclass_defaults(section, cls):
    """One default per key: what the validator fills in for a missing key is the dataclass's."""
    m = parse_mission_text(_script().MINIMAL)
    resolved = getattr(m, section)
    for f in dataclasses.fields(cls):
        if f.default is not dataclasses.MISSING:
            assert getattr(resolved, f.name) == f.default, f"{section}.{f.name}"


def test_built_in_defaults_are_what_the_default_mission_argues_for():
    """missions/default.yaml sets these to the values its comments argue for; a mission that
    leaves them out gets the same."""
    m = load_mission(ROOT / "missions" / "default.yaml")
    minimal = parse_mission_text(_script().MINIMAL)
    for section, keys in {
        "vehicle": ("rest_samples", "rest_tolerance_deg", "rest_timeout_s", "trial_retries"),
        "ilc": ("convergence", "plateau_tolerance", "plateau_trials", "sigma", "guard"),
    }.items():
        for key in keys:
            assert getattr(getattr(minimal, section), key) == getattr(getattr(m, section), key), (
                f"{section}.{key}"
            )
