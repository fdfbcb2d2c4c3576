"""The mock's closed-loop heading model: P(z) on continuous (unwrapped) degrees, plus noise.

Pure code: no sockets, no clocks, no files. The vehicle layer calls :meth:`HeadingDynamics.step`
once per plant sample.

Deviations about the initial heading h0 (``docs/vehicle-protocol.md``, "Resting between
trials")::

    heading[k] - h0 = P{target - h0}[k]

so a vehicle at rest under target h0 sits exactly at h0, and a trial's ``y - r[0]`` is the
zero-state response of P(z) to ``u - r[0]`` when it starts from rest at h0 = r[0].
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

# The paper's eq. (20): closed-loop heading of the test vehicle at 10 Hz, powers of z^-1.
DEFAULT_NUM = (0.0, 0.01241)
DEFAULT_DEN = (0.9829, -1.775, 0.8041)
DEFAULT_SAMPLE_TIME_S = 0.1


class PlantError(ValueError):
    """A plant description that cannot be used (what was expected, what was found)."""


def wrap_deg(angle_deg: float) -> float:
    """Wrap to (-180, 180]."""
    w = math.fmod(angle_deg, 360.0)
    if w <= -180.0:
        w += 360.0
    elif w > 180.0:
        w -= 360.0
    return w


def wrap_rad(angle_rad: float) -> float:
    """Wrap to (-pi, pi]."""
    w = math.fmod(angle_rad, 2.0 * math.pi)
    if w <= -math.pi:
        w += 2.0 * math.pi
    elif w > math.pi:
        w -= 2.0 * math.pi
    return w


def unwrap_near(angle_deg: float, near_deg: float) -> float:
    """The continuous angle equal to ``angle_deg`` modulo 360 that lies closest to ``near_deg``."""
    return near_deg + wrap_deg(angle_deg - near_deg)


@dataclass(frozen=True)
class Plant:
    """A discrete transfer function ``num(z^-1) / den(z^-1)`` (coefficients of powers of z^-1)."""

    num: tuple[float, ...] = DEFAULT_NUM
    den: tuple[float, ...] = DEFAULT_DEN

    def __post_init__(self):
        num = tuple(float(c) for c in self.num)
        den = tuple(float(c) for c in self.den)
        if not num:
            raise PlantError("plant num: expected at least one coefficient, got none")
        if not den or den[0] == 0.0:
            raise PlantError(f"plant den: expected a non-zero leading coefficient, got {den!r}")
        if not all(math.isfinite(c) for c in num + den):
            raise PlantError(f"plant: expected finite coefficients, got num={num} den={den}")
        if len(den) > 1:
            # as gcs-ilc's mission check: an unstable closed loop is no vehicle to fly
            radius = float(np.max(np.abs(np.roots(den))))
            if not radius < 1:
                raise PlantError(
                    f"plant den: expected a stable filter (every pole |z| < 1), got a pole at "
                    f"|z| = {radius:.4g}"
                )
        object.__setattr__(self, "num", num)
        object.__setattr__(self, "den", den)

    @classmethod
    def parse(cls, text: str) -> Plant:
        """``"0,0.01241;0.9829,-1.775,0.8041"`` -> Plant (num;den, commas or spaces inside)."""
        parts = text.split(";")
        if len(parts) != 2:
            raise PlantError(f"--plant: expected 'num;den' like '0,0.01241;1,-0.9', got {text!r}")
        try:
            num, den = ([float(c) for c in p.replace(",", " ").split()] for p in parts)
        except ValueError:
            raise PlantError(f"--plant: expected numbers in 'num;den', got {text!r}") from None
        return cls(tuple(num), tuple(den))

    def dc_gain(self) -> float:
        return sum(self.num) / sum(self.den)


class HeadingDynamics:
    """P(z) on continuous heading in degrees, stepped one sample at a time.

    Direct form II transposed, the same recursion as ``scipy.signal.lfilter`` (coefficients
    normalised by ``den[0]``), on the deviations ``target - h0``; starts at rest (zero state).

    >>> d = HeadingDynamics(Plant((0.0, 0.5), (1.0, -0.5)), initial_heading_deg=10.0)
    >>> [round(d.step(12.0), 6) for _ in range(3)]
    [10.0, 11.0, 11.5]
    """

    def __init__(self, plant: Plant = Plant(), initial_heading_deg: float = 0.0):
        if not math.isfinite(initial_heading_deg):
            raise PlantError(
                f"initial heading: expected a finite number, got {initial_heading_deg}"
            )
        self.plant = plant
        n = max(len(plant.num), len(plant.den))
        a0 = plant.den[0]
        self._b = [c / a0 for c in plant.num] + [0.0] * (n - len(plant.num))
        self._a = [c / a0 for c in plant.den] + [0.0] * (n - len(plant.den))
        self._z = [0.0] * (n - 1)
        self.h0_deg = float(initial_heading_deg)
        self.heading_deg = self.h0_deg
        self.target_deg = self.h0_deg
        self.steps = 0

    def step(self, target_deg: float) -> float:
        """Advance one sample with continuous target ``target_deg``; return the new heading."""
        if not math.isfinite(target_deg):
            raise ValueError(f"target: expected a finite heading in degrees, got {target_deg}")
        x = target_deg - self.h0_deg
        b, a, z = self._b, self._a, self._z
        n = len(z)
        y = b[0] * x + (z[0] if n else 0.0)
        for i in range(n - 1):
            z[i] = b[i + 1] * x + z[i + 1] - a[i + 1] * y
        if n:
            z[n - 1] = b[n] * x + 0.0 - a[n] * y  # + 0.0 as the state past the last is 0
        self.target_deg = float(target_deg)
        self.heading_deg = self.h0_deg + y
        self.steps += 1
        return self.heading_deg

    def unwrap_target(self, wrapped_deg: float) -> float:
        """A wrapped heading command made continuous against the previous target."""
        return unwrap_near(wrapped_deg, self.target_deg)


def simulate(plant: Plant, targets_deg: Iterable[float], initial_heading_deg: float) -> np.ndarray:
    """The heading after each step for a sequence of continuous targets, from rest."""
    d = HeadingDynamics(plant, initial_heading_deg)
    return np.array([d.step(float(t)) for t in targets_deg])


class MeasurementNoise:
    """Gaussian noise on the reported heading, seeded and reproducible.

    ``frozen=False`` (fresh): each draw is new, one stream from ``seed``.
    ``frozen=True``: the draw for playback sample k depends only on (seed, k), so every mission
    playback sees the same realisation; draws outside a playback stay fresh.
    """

    def __init__(self, std_deg: float = 0.0, seed: int = 1, frozen: bool = False):
        if not (math.isfinite(std_deg) and std_deg >= 0.0):
            raise PlantError(f"noise std: expected a finite number >= 0, got {std_deg}")
        self.std_deg = float(std_deg)
        self.seed = int(seed)
        self.frozen = bool(frozen)
        self._rng = np.random.default_rng([self.seed, 0x5EED])
        self._frozen_cache: dict[int, float] = {}

    def sample(self, playback_index: int | None = None) -> float:
        if self.std_deg == 0.0:
            return 0.0
        if self.frozen and playback_index is not None:
            v = self._frozen_cache.get(playback_index)
            if v is None:
                rng = np.random.default_rng([self.seed, 0xF0, playback_index])
                v = self._frozen_cache[playback_index] = float(rng.standard_normal())
            return self.std_deg * v
        return self.std_deg * float(self._rng.standard_normal())


def as_tuple(values: Sequence[float]) -> tuple[float, ...]:
    return tuple(float(v) for v in values)
