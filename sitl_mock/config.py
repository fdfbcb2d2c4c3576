"""The mock's settings: from the command line and (optionally) a mission YAML.

The mock reads only what it needs from a mission: ``sample_time_s``, the first heading of
``reference`` (default initial heading) and the ``sitl:`` section. Everything else in the
file is the ground station's business and is ignored here.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import yaml

from .dynamics import DEFAULT_SAMPLE_TIME_S, Plant, PlantError


class ConfigError(ValueError):
    """Bad input: one line, ``FILE: field: what was expected, what was found``."""


@dataclass(frozen=True)
class MissionSettings:
    sample_time_s: float = DEFAULT_SAMPLE_TIME_S
    first_heading_deg: float = 0.0
    plant: Plant = Plant()
    noise_std_deg: float = 0.0
    noise_frozen: bool = False
    seed: int = 1
    autopilot: str | None = None  # sitl.autopilot: px4 | ardupilot | ideal (None: not set)
    yaw_rate_limit_deg_s: float | None = None  # sitl.yaw_rate_limit_deg_s (None: firmware's)


AUTOPILOTS = ("px4", "ardupilot", "ideal")


@dataclass(frozen=True)
class MockConfig:
    """Everything the vehicle and server need; built by the CLI, or directly by tests."""

    connect: str = "udpin:127.0.0.1:14540"
    sample_time_s: float = DEFAULT_SAMPLE_TIME_S
    plant: Plant = Plant()
    initial_heading_deg: float = 0.0
    noise_std_deg: float = 0.0
    noise_frozen: bool = False
    seed: int = 1
    lockstep: bool = False
    speedup: float = 1.0
    loss: float = 0.0
    latency_ms: float = 0.0
    jitter_ms: float = 0.0  # each outgoing packet delayed by latency + uniform(0, jitter), in order
    reboot_at_s: float | None = None  # vehicle clock s: reboot once (state and time_boot_ms reset)
    reboot_s: float = 2.0  # wall seconds the rebooting vehicle is silent and deaf
    outage: tuple[float, float] | None = None  # (start on the vehicle clock s, duration s)
    # the outage's duration: "wall" s (lockstep: the vehicle clock stands still, as its steps are
    # lost) or "vehicle" s (lockstep: the mock steps the vehicle on without the ground)
    outage_clock: str = "wall"
    takeover_at_s: float | None = None
    offboard_timeout_s: float = 1.0
    signing_key: bytes | None = None
    allow_unsigned_heartbeat: bool = False
    system_id: int = 1
    component_id: int = 1
    mission_timeout_s: float = 0.5  # vehicle-side mission-protocol retry interval
    mission_retries: int = 5
    stats_file: str | None = None
    heading_e7: bool = False  # also NAMED_VALUE_INT "hdg_e7" per step (heading in 1e-7 deg)
    playback_rate_hz: float = 1000.0  # lockstep playback pacing ceiling (steps per wall second)
    autopilot: str = "ideal"  # personality: px4 | ardupilot | ideal (docs/autopilots.md)
    yaw_rate_limit_deg_s: float | None = None  # px4/ardupilot: None = the firmware default, 0 off
    step_ms: float | None = None  # px4/ardupilot lockstep step (None: sample_time_s)
    lua_script: str | None = None  # ardupilot: a Lua script run by sitl_mock.ap_scripting


def _float(value, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ConfigError(f"{where}: expected a finite number, found {value!r}")
    return float(value)


def _coeffs(value, where: str) -> tuple[float, ...]:
    if not isinstance(value, list) or not value:
        raise ConfigError(f"{where}: expected a non-empty list of numbers, found {value!r}")
    return tuple(_float(v, f"{where}[{i}]") for i, v in enumerate(value))


def _first_heading(reference, mission_path: Path) -> float:
    where = f"{mission_path}: reference"
    if not isinstance(reference, dict) or len(reference) != 1:
        raise ConfigError(f"{where}: expected one of waypoints/sine/csv, found {reference!r}")
    kind, body = next(iter(reference.items()))
    if kind == "waypoints":
        if (
            not isinstance(body, list)
            or not body
            or not isinstance(body[0], list | tuple)
            or len(body[0]) != 2
        ):
            raise ConfigError(
                f"{where}.waypoints: expected [[time_s, heading_deg], ...], found {body!r}"
            )
        return _float(body[0][1], f"{where}.waypoints[0][1]")
    if kind == "sine":
        if not isinstance(body, dict):
            raise ConfigError(f"{where}.sine: expected a mapping, found {body!r}")
        offset = _float(body.get("offset_deg", 0.0), f"{where}.sine.offset_deg")
        amplitude = _float(body.get("amplitude_deg", 0.0), f"{where}.sine.amplitude_deg")
        phase = _float(body.get("phase_deg", 0.0), f"{where}.sine.phase_deg")
        return offset + amplitude * math.sin(math.radians(phase))
    if kind == "csv":
        path = mission_path.parent / str(body)
        try:
            with open(path, newline="") as f:
                rows = csv.DictReader(f)
                first = next(rows)
                return _float(float(first["heading_deg"]), f"{path}: heading_deg")
        except (OSError, StopIteration, KeyError, ValueError, TypeError) as exc:
            raise ConfigError(
                f"{path}: expected columns time_s,heading_deg with at least one "
                f"row, found {type(exc).__name__}: {exc}"
            ) from None
    raise ConfigError(f"{where}: expected waypoints, sine or csv, found {kind!r}")


def load_mission(path: str | Path) -> MissionSettings:
    """The parts of a mission file the mock uses."""
    path = Path(path)
    try:
        doc = yaml.safe_load(path.read_text())
    except OSError as exc:
        raise ConfigError(
            f"{path}: expected a readable mission file, found {exc.strerror}"
        ) from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: expected YAML, found {str(exc).splitlines()[0]}") from None
    if not isinstance(doc, dict):
        raise ConfigError(f"{path}: expected a mapping at the top, found {type(doc).__name__}")
    ts = _float(doc.get("sample_time_s", DEFAULT_SAMPLE_TIME_S), f"{path}: sample_time_s")
    if ts <= 0:
        raise ConfigError(f"{path}: sample_time_s: expected > 0, found {ts}")
    first = _first_heading(doc["reference"], path) if "reference" in doc else 0.0
    sitl = doc.get("sitl") or {}
    if not isinstance(sitl, dict):
        raise ConfigError(f"{path}: sitl: expected a mapping, found {sitl!r}")
    plant = Plant()
    # sitl.plant, else (as the mission format says) the nominal model, else the paper's eq. (20)
    p = sitl.get(
        "plant",
        doc.get("model")
        if isinstance(doc.get("model"), dict) and {"num", "den"} <= set(doc["model"])
        else None,
    )
    if p is not None:
        if not isinstance(p, dict) or "num" not in p or "den" not in p:
            raise ConfigError(
                f"{path}: sitl.plant: expected {{num: [...], den: [...]}}, found {p!r}"
            )
        try:
            plant = Plant(
                _coeffs(p["num"], f"{path}: sitl.plant.num"),
                _coeffs(p["den"], f"{path}: sitl.plant.den"),
            )
        except PlantError as exc:
            raise ConfigError(f"{path}: sitl.{exc}") from None
    noise = _float(sitl.get("noise_std_deg", 0.0), f"{path}: sitl.noise_std_deg")
    if noise < 0:
        raise ConfigError(f"{path}: sitl.noise_std_deg: expected >= 0, found {noise}")
    frozen = sitl.get("noise_frozen", False)
    if not isinstance(frozen, bool):
        raise ConfigError(f"{path}: sitl.noise_frozen: expected true or false, found {frozen!r}")
    seed = sitl.get("seed", 1)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ConfigError(f"{path}: sitl.seed: expected an integer >= 0, found {seed!r}")
    h0 = sitl.get("initial_heading_deg")
    if h0 is not None:  # the mission's own choice of h0 (gcs-ilc writes it when set)
        first = _float(h0, f"{path}: sitl.initial_heading_deg")
    autopilot = sitl.get("autopilot")
    if autopilot is not None and autopilot not in AUTOPILOTS:
        raise ConfigError(
            f"{path}: sitl.autopilot: expected one of {', '.join(AUTOPILOTS)}, found {autopilot!r}"
        )
    limit = sitl.get("yaw_rate_limit_deg_s")
    if limit is not None:
        limit = _float(limit, f"{path}: sitl.yaw_rate_limit_deg_s")
        if limit < 0:
            raise ConfigError(f"{path}: sitl.yaw_rate_limit_deg_s: expected >= 0, found {limit}")
    return MissionSettings(ts, first, plant, noise, frozen, seed, autopilot, limit)


def read_signing_key(path: str | Path) -> bytes:
    """A key file: the 32-byte secret as 64 hexadecimal characters on one line."""
    try:
        text = Path(path).read_text().strip()
    except OSError as exc:
        raise ConfigError(f"{path}: expected a readable key file, found {exc.strerror}") from None
    if len(text) != 64:
        raise ConfigError(f"{path}: expected 64 hexadecimal characters, found {len(text)}")
    try:
        return bytes.fromhex(text)
    except ValueError:
        raise ConfigError(
            f"{path}: expected 64 hexadecimal characters, found non-hex text"
        ) from None
