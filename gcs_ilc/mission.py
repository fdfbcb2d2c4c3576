"""Mission files: YAML -> a validated, frozen :class:`Mission`, with line-numbered errors.

The format is the one of ``SPEC.md`` ("Mission file"). Every problem found is reported as one
line ``FILE:LINE: dotted.field: expected <what>, got <what>`` and all of them are raised at once
in a single :class:`~gcs_ilc.errors.MissionError`. ``--set dotted.key=value`` overrides are
applied to the parsed document before validation; problems in an override are reported as
``--set:I: ...`` (I = 1-based index of the override).

Only numpy, yaml, the standard library and :mod:`gcs_ilc.errors` are imported here.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from gcs_ilc.errors import MissionError

__all__ = [
    "AutoCompensatorSpec",
    "CompensatorSpec",
    "ExcitationSpec",
    "FilterSpec",
    "FrozenMap",
    "IdentifySpec",
    "IlcSpec",
    "InverseSpec",
    "LowpassSpec",
    "Mission",
    "SafetySpec",
    "SitlSpec",
    "VehicleSpec",
    "load_mission",
    "mission_to_yaml",
    "parse_mission_text",
]

#: Table 1 of the paper: design number -> (k, m, n).
TABLE1_DESIGNS: dict[int, tuple[int, int, int]] = {
    1: (1, 0, 0),  # n = 0: Δ = QL (k, m irrelevant)
    2: (1, 0, 1),
    3: (1, 1, 1),
    4: (1, 1, 2),
}
Q_EDGES = ("auto", "hold", "zero", "odd", "even")
"""A zero-phase Q's edge rules as a mission writes them: ``auto`` is ``hold``, or with
``ilc.noise_robust`` the rule of smallest finite-trial noise gain; a written rule is kept."""
L_METHODS = ("auto", "exact", "zpetc")
CONVERGENCE_RULES = ("paper", "plateau", "averaged")
BACKENDS = ("pymavlink", "mavsdk")
TRANSPORTS = ("upload", "stream")
STARTS = ("airborne", "takeoff")
PLAYERS = ("auto", "lua", "companion", "none")  # who plays an upload (gcs_ilc/link/players.py)
AUTOPILOTS = ("ideal", "px4", "ardupilot")
GRID_TOLERANCE = 1e-9  # |t/Ts - round(t/Ts)| below this counts as on the sample grid
MAX_SAMPLES = 1_000_000
MAX_LOWPASS_ORDER = 10
MAX_KMN = 10
MAX_TRIALS = 10_000  # trials in one campaign (ilc.trials, --trials, resume --trials)

#: The vehicle simulate and sitl-mock stand in with when the model is identified and no
#: sitl.plant is given (the paper's eq. (20); sitl-mock's own default).
DEFAULT_SITL_PLANT = ((0.0, 0.01241), (0.9829, -1.775, 0.8041))


# --------------------------------------------------------------------------------------------
# Value objects
# --------------------------------------------------------------------------------------------


def _signing_key_file_problem(path: Path) -> str | None:
    """What is wrong with a signing key file, in words that never quote the key."""
    try:
        body = path.read_text(encoding="ascii").strip()
    except UnicodeDecodeError:
        return "not ASCII"
    except OSError as exc:
        return exc.strerror or "cannot be read"
    if len(body) != 64 or any(c not in "0123456789abcdefABCDEF" for c in body):
        return f"{len(body)} characters, not 64 hexadecimal digits"
    return None


class FrozenMap(Mapping):
    """A small immutable, hashable, picklable mapping (compares equal to an equal dict)."""

    __slots__ = ("_d",)

    def __init__(self, items: Mapping | Sequence = ()):
        object.__setattr__(self, "_d", dict(items))

    def __getitem__(self, key):
        return self._d[key]

    def __iter__(self) -> Iterator:
        return iter(self._d)

    def __len__(self) -> int:
        return len(self._d)

    def __hash__(self) -> int:
        return hash(frozenset(self._d.items()))

    def __setattr__(self, name, value):
        raise AttributeError("FrozenMap is immutable")

    def __reduce__(self):
        return (FrozenMap, (tuple(self._d.items()),))

    def __repr__(self) -> str:
        return f"FrozenMap({self._d!r})"


@dataclass(frozen=True)
class FilterSpec:
    """Discrete LTI filter ``num(z^-1) / den(z^-1)``, shifted ``lead`` samples ahead."""

    num: tuple[float, ...]
    den: tuple[float, ...]
    lead: int = 0


@dataclass(frozen=True)
class LowpassSpec:
    """Butterworth low-pass Q; ``edge`` says how the zero-phase pass treats the trial's ends."""

    cutoff_hz: float
    order: int
    zero_phase: bool = True
    edge: str = "auto"


@dataclass(frozen=True)
class InverseSpec:
    """L = gain * (approximate) inverse of the nominal model."""

    of: str = "model"
    gain: float = 1.0
    method: str = "auto"


@dataclass(frozen=True)
class CompensatorSpec:
    """Δ of eq. (12) by its integers; ``design`` is Table 1's number when given that way."""

    k: int
    m: int
    n: int
    design: int | None = None


@dataclass(frozen=True)
class AutoCompensatorSpec:
    """``compensator: auto``: (k, m, n) chosen before learning (see gcs_ilc/autodesign.py)."""


@dataclass(frozen=True)
class ExcitationSpec:
    """A trial of pseudo-random steps of ±amplitude_deg about r[0], held hold_s each at least,
    flown after trial 0 for identification only (never learned from)."""

    amplitude_deg: float
    duration_s: float
    hold_s: float = 1.0
    seed: int = 1


@dataclass(frozen=True)
class IdentifySpec:
    """``model: identify``: P̂ is fitted from the reference trial (and the excitation) before
    learning. ``orders`` (na, nb, nk), or None: chosen by the held-out fit."""

    orders: tuple | None = None
    excitation: ExcitationSpec | None = None


@dataclass(frozen=True)
class IlcSpec:
    Q: FilterSpec | LowpassSpec
    L: FilterSpec | InverseSpec
    compensator: CompensatorSpec | AutoCompensatorSpec | None
    sigma: float = 1e-5
    convergence: str = "plateau"
    plateau_tolerance: float = 0.02
    plateau_trials: int = 2
    trials: int = 14
    guard: bool = True
    band_hz: float = 1.0
    noise_robust: bool = False
    average_trials: int = 2


@dataclass(frozen=True)
class VehicleSpec:
    connection: str = "sitl"
    backend: str = "pymavlink"
    transport: str = "upload"
    player: str = "auto"
    signing_key_file: Path | None = None
    signing_key_env: str | None = None
    rest_tolerance_deg: float = 0.05
    rest_samples: int = 200
    rest_timeout_s: float = 120.0
    connect_timeout_s: float = 20.0
    link_timeout_s: float = 30.0
    trial_retries: int = 3
    lockstep: bool | None = None
    # a real autopilot: start from a hover it is already in, or take off (takeoff_altitude_m)
    start: str = "airborne"
    takeoff_altitude_m: float | None = None
    land_at_end: bool = False
    # our MAVLink ids on the link (None: the backend's own, pymavlink 255/190, MAVSDK 245/190)
    gcs_system_id: int | None = None
    gcs_component_id: int | None = None
    # the vehicle's MAVLink system id (None: the one autopilot on the link, refused if several)
    system_id: int | None = None


@dataclass(frozen=True)
class SitlSpec:
    plant: FilterSpec
    noise_std_deg: float = 0.0
    noise_frozen: bool = False
    seed: int = 1
    initial_heading_deg: float | None = None
    autopilot: str = "ideal"  # the embedded sitl-mock's personality
    yaw_rate_limit_deg_s: float | None = None  # px4/ardupilot: None = the firmware default


@dataclass(frozen=True)
class SafetySpec:
    max_command_deviation_deg: float = 45.0
    max_learning_signal_deg: float = 45.0
    max_learning_rate_deg_s: float = 180.0
    abort_error_growth: float = 10.0
    abort_on_mode_change: bool = True


@dataclass(frozen=True)
class Mission:
    """A validated mission. ``time_s[k] = k * sample_time_s``; ``reference_deg`` on that grid.

    ``reference_spec`` keeps the reference as it was given (``{"waypoints": ...}``,
    ``{"sine": {...}}`` with defaults filled in, or ``{"csv": absolute path}``).
    ``source`` (where it was read from) takes no part in equality.
    """

    name: str
    sample_time_s: float
    time_s: tuple[float, ...]
    reference_deg: tuple[float, ...]
    model: FilterSpec | IdentifySpec
    ilc: IlcSpec
    vehicle: VehicleSpec
    sitl: SitlSpec
    safety: SafetySpec
    source: str = field(compare=False)
    reference_spec: FrozenMap

    @property
    def n_samples(self) -> int:
        return len(self.time_s)

    @property
    def reference(self) -> np.ndarray:
        return np.array(self.reference_deg, dtype=float)

    @property
    def duration_s(self) -> float:
        return self.time_s[-1]

    @property
    def decided_in_flight(self) -> bool:
        """Whether gcs_ilc.identification decides part of the design from flown trials
        (``model: identify``, ``compensator: auto``); else the mission gives it whole."""
        return isinstance(self.model, IdentifySpec) or isinstance(
            self.ilc.compensator, AutoCompensatorSpec
        )


# --------------------------------------------------------------------------------------------
# YAML with node marks
# --------------------------------------------------------------------------------------------

# YAML 1.2 floats such as 1e-5 (PyYAML's 1.1 resolver reads them as strings).
_FLOAT12 = re.compile(r"^[-+]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)[eE][-+]?[0-9]+$")


class _Loader(yaml.SafeLoader):
    pass


_Loader.add_implicit_resolver("tag:yaml.org,2002:float", _FLOAT12, list("-+0123456789."))


class _Dumper(yaml.SafeDumper):
    pass


_Dumper.add_implicit_resolver("tag:yaml.org,2002:float", _FLOAT12, list("-+0123456789."))
_Dumper.add_representer(
    list, lambda d, v: d.represent_sequence("tag:yaml.org,2002:seq", v, flow_style=True)
)

Path_ = tuple  # a dotted path as a tuple of str keys and int indices
Loc = tuple[str, int]  # (file or "--set", line or override index)


class _Doc:
    """Plain Python data of a YAML document plus the location of every node."""

    def __init__(self):
        self.data: Any = None
        self.lines: dict[tuple, Loc] = {}
        self.keylines: dict[tuple, Loc] = {}

    def at(self, path: tuple) -> Loc:
        for i in range(len(path), -1, -1):
            loc = self.lines.get(path[:i])
            if loc is not None:
                return loc
        return ("<mission>", 1)

    def key_at(self, path: tuple) -> Loc:
        return self.keylines.get(path) or self.at(path)

    def purge(self, path: tuple) -> None:
        n = len(path)
        for table in (self.lines, self.keylines):
            for p in [p for p in table if p[:n] == path]:
                del table[p]


def _dotted(path: tuple) -> str:
    if not path:
        return "(top level)"
    out = ""
    for p in path:
        if isinstance(p, int):
            out += f"[{p}]"
        else:
            out += ("." if out else "") + str(p)
    return out


def _describe(v: Any) -> str:
    if v is None:
        return "null"
    if isinstance(v, bool):
        return f"{'true' if v else 'false'} (a boolean)"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        s = v if len(v) <= 40 else v[:37] + "..."
        return repr(s)
    if isinstance(v, list):
        return f"a list of {len(v)} item{'s' if len(v) != 1 else ''}"
    if isinstance(v, dict):
        if not v:
            return "an empty mapping"
        return "a mapping with keys " + ", ".join(str(k) for k in v)
    return f"{type(v).__name__} {v!s}"


class _Problems:
    def __init__(self, main_source: str):
        self.main = main_source
        self.items: list[tuple[int, int, int, str]] = []

    def add(self, loc: Loc, path: tuple | str, expected: str, got: str) -> None:
        src, line = loc
        field_ = path if isinstance(path, str) else _dotted(path)
        rank = 0 if src == self.main else (2 if src == "--set" else 1)
        text = f"{src}:{line}: {field_}: expected {expected}, got {got}"
        self.items.append((rank, line, len(self.items), text))

    def raw(self, text: str, rank: int = 0) -> None:
        self.items.append((rank, 0, len(self.items), text))

    def __bool__(self) -> bool:
        return bool(self.items)

    def lines(self) -> list[str]:
        return [t for *_, t in sorted(self.items)]


def _compose(text: str, source: str, probs: _Problems, fixed: Loc | None = None) -> _Doc | None:
    """Parse ``text`` into a :class:`_Doc`; None (with a problem added) on YAML syntax errors."""
    doc = _Doc()
    try:
        loader = _Loader(text)
    except yaml.reader.ReaderError as exc:  # non-printable characters
        line = text.count("\n", 0, exc.position) + 1
        what = f"character #x{exc.character:04x} ({exc.reason})"
        if fixed is not None:
            probs.add(fixed, source, "a YAML value", f"invalid YAML ({what})")
        else:
            probs.add((source, line), "(yaml)", "valid YAML", f"a {what}")
        return None
    try:
        try:
            root = loader.get_single_node()
        except yaml.MarkedYAMLError as exc:
            mark = exc.problem_mark or exc.context_mark
            line = mark.line + 1 if mark is not None else 1
            what = exc.problem or str(exc)
            cm = exc.context_mark
            if exc.context and cm is not None and cm.line != (mark.line if mark else -1):
                what += f" ({exc.context} at line {cm.line + 1})"
            if fixed is not None:
                probs.add(fixed, source, "a YAML value", f"invalid YAML ({what})")
            else:
                col = f" at column {mark.column + 1}" if mark is not None else ""
                probs.add((source, line), "(yaml)", "valid YAML", f"a syntax error{col}: {what}")
            return None
        except yaml.YAMLError as exc:  # pragma: no cover - defensive
            probs.add(fixed or (source, 1), "(yaml)", "valid YAML", f"{exc}")
            return None
        if root is None:
            doc.lines[()] = fixed or (source, 1)
            return doc

        def loc(node) -> Loc:
            return fixed or (source, node.start_mark.line + 1)

        stack: set[int] = set()

        def build(node, path: tuple):
            doc.lines[path] = loc(node)
            if id(node) in stack:
                probs.add(loc(node), path, "a value, not a recursive alias", "a recursive alias")
                return None
            stack.add(id(node))
            try:
                if isinstance(node, yaml.MappingNode):
                    out: dict = {}
                    first: dict[str, int] = {}
                    for knode, vnode in node.value:
                        try:
                            key = (
                                loader.construct_object(knode, deep=True)
                                if isinstance(knode, yaml.ScalarNode)
                                else None
                            )
                        except yaml.YAMLError:
                            key = None
                        if knode.tag == "tag:yaml.org,2002:merge":
                            key = "<<"
                        if not isinstance(key, str):
                            probs.add(loc(knode), path, "text keys", f"the key {_describe(key)}")
                            continue
                        kpath = path + (key,)
                        if key in first:
                            probs.add(
                                loc(knode),
                                kpath,
                                "each key once",
                                f"'{key}' again (first at line {first[key]})",
                            )
                            continue
                        first[key] = loc(knode)[1]
                        doc.keylines[kpath] = loc(knode)
                        out[key] = build(vnode, kpath)
                    return out
                if isinstance(node, yaml.SequenceNode):
                    return [build(child, path + (i,)) for i, child in enumerate(node.value)]
                try:
                    return loader.construct_object(node, deep=True)
                except yaml.YAMLError as exc:
                    what = getattr(exc, "problem", None) or str(exc)
                    probs.add(loc(node), path, "a plain YAML value", f"{node.tag} ({what})")
                    return None
            finally:
                stack.discard(id(node))

        doc.data = build(root, ())
        return doc
    finally:
        loader.dispose()


# --------------------------------------------------------------------------------------------
# Overrides (--set dotted.key=value)
# --------------------------------------------------------------------------------------------

# One-of mappings: setting a key of one form drops the keys of the other forms.
_ALTERNATIVES: dict[tuple, tuple[frozenset, ...]] = {
    ("reference",): (frozenset({"waypoints"}), frozenset({"sine"}), frozenset({"csv"})),
    ("ilc", "Q"): (frozenset({"lowpass"}), frozenset({"num", "den", "lead"})),
    ("ilc", "L"): (frozenset({"inverse_of", "gain", "method"}), frozenset({"num", "den", "lead"})),
    ("ilc", "compensator"): (frozenset({"design"}), frozenset({"k", "m", "n"})),
}
_KEY_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


def _make_room(container: dict, path: tuple, key: str) -> None:
    """Before ``container[key]`` is set by an override, drop keys of competing forms."""
    alts = _ALTERNATIVES.get(path)
    if not alts:
        return
    mine = next((a for a in alts if key in a), None)
    if mine is None:
        return
    if path == ("ilc", "compensator") and key in ("k", "m", "n"):
        design = container.get("design")
        if type(design) is int and design in TABLE1_DESIGNS:
            for name, v in zip(("k", "m", "n"), TABLE1_DESIGNS[design], strict=True):
                container.setdefault(name, v)
    for other in alts:
        if other is not mine:
            for k in other:
                container.pop(k, None)


def _apply_overrides(doc: _Doc, overrides: Sequence[str], probs: _Problems) -> None:
    for i, text in enumerate(overrides, start=1):
        loc: Loc = ("--set", i)
        if not isinstance(text, str) or "=" not in text:
            probs.add(loc, "(override)", "dotted.key=value", _describe(text))
            continue
        key, _, raw = text.partition("=")
        key = key.strip()
        segments = key.split(".")
        if not key or not all(_KEY_RE.match(s) for s in segments):
            probs.add(
                loc,
                "(override)",
                "dotted.key=value with keys like ilc.compensator.design",
                _describe(text),
            )
            continue
        path = tuple(segments)
        vdoc = _compose(raw, key, probs, fixed=loc)
        if vdoc is None or not isinstance(doc.data, dict):
            continue
        cur = doc.data
        for depth in range(len(path) - 1):
            seg, here = path[depth], path[:depth]
            _make_room(cur, here, seg)
            nxt = cur.get(seg)
            if not isinstance(nxt, dict):
                nxt = {}
                cur[seg] = nxt
                doc.purge(path[: depth + 1])
                doc.lines[path[: depth + 1]] = loc
                doc.keylines[path[: depth + 1]] = loc
            cur = nxt
        _make_room(cur, path[:-1], path[-1])
        cur[path[-1]] = vdoc.data
        doc.purge(path)
        for p, _ in vdoc.lines.items():
            doc.lines[path + p] = loc
        for p, _ in vdoc.keylines.items():
            doc.keylines[path + p] = loc
        doc.lines[path] = loc
        doc.keylines[path] = loc


# --------------------------------------------------------------------------------------------
# Validation
# --------------------------------------------------------------------------------------------

_MISSING = object()


def _is_number(v) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _fmt(x: float) -> str:
    return f"{x:g}"


class _Checker:
    def __init__(self, doc: _Doc, probs: _Problems, base_dir: Path):
        self.doc = doc
        self.probs = probs
        self.base_dir = base_dir

    # -- reporting --
    def bad(self, path: tuple, expected: str, got: str, loc: Loc | None = None) -> None:
        self.probs.add(loc or self.doc.at(path), path, expected, got)

    def missing(self, path: tuple, expected: str) -> None:
        self.probs.add(self.doc.at(path[:-1]), path, expected, "nothing (the key is missing)")

    def checked(self, path: tuple, v, ok: bool, expected: str):
        """``v`` when ``ok``; else None, and ``v`` reported as not the ``expected``."""
        if not ok:
            self.bad(path, expected, _describe(v))
            return None
        return v

    # -- shapes --
    def mapping(
        self, path: tuple, value, allowed: Sequence[str], required: Mapping[str, str] | None = None
    ) -> dict | None:
        if not isinstance(value, dict):
            self.bad(path, f"a mapping with keys {', '.join(allowed)}", _describe(value))
            return None
        for k in value:
            if k not in allowed:
                self.bad(
                    path + (k,),
                    f"one of the keys {', '.join(allowed)}",
                    f"unknown key '{k}'",
                    loc=self.doc.key_at(path + (k,)),
                )
        for k, what in (required or {}).items():
            if k not in value:
                self.missing(path + (k,), what)
        return value

    def section(self, parent: dict, key: str) -> dict:
        """An optional section: absent or null means all defaults."""
        v = parent.get(key)
        return {} if v is None else v

    def number(
        self, path: tuple, v, *, gt=None, ge=None, lt=None, le=None, what: str | None = None
    ) -> float | None:
        bounds = []
        if gt is not None:
            bounds.append(f"> {_fmt(gt)}")
        if ge is not None:
            bounds.append(f">= {_fmt(ge)}")
        if lt is not None:
            bounds.append(f"< {_fmt(lt)}")
        if le is not None:
            bounds.append(f"<= {_fmt(le)}")
        expected = what or ("a number" + (" " + " and ".join(bounds) if bounds else ""))
        if not _is_number(v):
            self.bad(path, expected, _describe(v))
            return None
        x = float(v)
        if not math.isfinite(x):
            self.bad(path, "a finite number" if what is None else expected, _describe(x))
            return None
        if (
            (gt is not None and not x > gt)
            or (ge is not None and not x >= ge)
            or (lt is not None and not x < lt)
            or (le is not None and not x <= le)
        ):
            self.bad(path, expected, _describe(v))
            return None
        return x

    def integer(self, path: tuple, v, *, ge=None, le=None) -> int | None:
        if ge is not None and le is not None:
            expected = f"an integer from {ge} to {le}"
        elif ge is not None:
            expected = f"an integer >= {ge}"
        else:
            expected = "an integer"
        ok = type(v) is int and not (ge is not None and v < ge) and not (le is not None and v > le)
        return self.checked(path, v, ok, expected)

    def always_true(self, path: tuple, v) -> bool | None:
        """safety.abort_on_mode_change: gcs-ilc never takes control back from a pilot."""
        what = "true (gcs-ilc never takes control back from a pilot)"
        return self.checked(path, v, v is True, what)

    def boolean(self, path: tuple, v) -> bool | None:
        return self.checked(path, v, isinstance(v, bool), "true or false")

    def choice(self, path: tuple, v, options: Sequence[str]) -> str | None:
        ok = isinstance(v, str) and v in options
        return self.checked(path, v, ok, "one of " + ", ".join(options))

    def text(self, path: tuple, v, what: str = "a non-empty string") -> str | None:
        return self.checked(path, v, isinstance(v, str) and bool(v.strip()), what)

    def run_name(self, path: tuple, v) -> str | None:
        """The mission's name also names its run folder: one printable line, no separators."""
        what = "a non-empty printable name without / or \\"
        ok = (
            isinstance(v, str)
            and bool(v.strip())
            and v.isprintable()
            and "/" not in v
            and "\\" not in v
        )
        return self.checked(path, v, ok, what)

    def get(self, m: dict, path: tuple, key: str, default, fn, *args, **kw):
        v = m.get(key, _MISSING)
        if v is _MISSING:
            return default
        return fn(path + (key,), v, *args, **kw)

    def one_of(
        self, path: tuple, m: dict, forms: Mapping[str, Sequence[str]], expected: str
    ) -> str | None:
        present = [name for name, keys in forms.items() if any(k in m for k in keys)]
        if not present:
            if not m:
                self.bad(path, expected, _describe(m))
            return None  # unknown keys were reported by mapping()
        if len(present) > 1:
            self.bad(
                path,
                expected + ", not several forms at once",
                "keys of " + " and ".join("/".join(k for k in forms[p] if k in m) for p in present),
            )
            return None
        return present[0]

    def in_one_form(
        self, path: tuple, v, forms: Mapping[str, Sequence[str]], expected: str
    ) -> tuple[dict | None, str | None]:
        """A mapping whose keys are those of ``forms`` (name -> its keys) and which of them it
        is written in: (the mapping, the form's name); the form None, reported, when it is no
        mapping, has unknown keys only or mixes forms."""
        m = self.mapping(path, v, tuple(k for keys in forms.values() for k in keys))
        if m is None:
            return None, None
        return m, self.one_of(path, m, forms, expected)

    # -- filters --
    def coeffs(self, path: tuple, v) -> tuple[float, ...] | None:
        if not isinstance(v, list) or not v:
            self.bad(path, "a non-empty list of coefficients (powers of z^-1)", _describe(v))
            return None
        out = []
        for i, c in enumerate(v):
            x = self.number(path + (i,), c, what="a finite number")
            if x is None:
                return None
            out.append(x)
        return tuple(out)

    def filter(self, path: tuple, v, *, allow_lead: bool) -> FilterSpec | None:
        keys = ("num", "den", "lead") if allow_lead else ("num", "den")
        m = self.mapping(
            path,
            v,
            keys,
            required={
                "num": "a list of numerator coefficients (powers of z^-1)",
                "den": "a list of denominator coefficients (powers of z^-1)",
            },
        )
        if m is None:
            return None
        return self._filter_body(path, m, allow_lead)

    def explicit(self, path: tuple, m: dict) -> FilterSpec | None:
        """The {num, den, lead} form of a one-of mapping whose keys were already checked."""
        for key in ("num", "den"):
            if key not in m:
                self.missing(path + (key,), f"a list of {key} coefficients (powers of z^-1)")
        return self._filter_body(path, m, allow_lead=True)

    def _filter_body(self, path: tuple, m: dict, allow_lead: bool) -> FilterSpec | None:
        ok = True
        num = self.coeffs(path + ("num",), m["num"]) if "num" in m else None
        den = self.coeffs(path + ("den",), m["den"]) if "den" in m else None
        lead = 0
        if allow_lead and "lead" in m:
            lead = self.integer(path + ("lead",), m["lead"], ge=0)
            ok = ok and lead is not None
        if num is not None and not any(num):
            self.bad(
                path + ("num",), "a numerator with at least one nonzero coefficient", "all zeros"
            )
            ok = False
        if den is not None:
            if den[0] == 0:
                self.bad(
                    path + ("den",),
                    "a proper, causal filter with den[0] != 0",
                    "den[0] = 0 (improper/non-causal)",
                )
                ok = False
            elif len(den) > 1:
                r = float(np.max(np.abs(np.roots(den))))
                if not r < 1:
                    self.bad(
                        path + ("den",),
                        "a stable filter (every pole |z| < 1)",
                        f"a pole at |z| = {r:.4g}",
                    )
                    ok = False
        if not ok or num is None or den is None:
            return None
        return FilterSpec(num=num, den=den, lead=lead)

    # -- sections --
    def run(self) -> Mission | None:
        d = self.doc.data
        top = ("name", "sample_time_s", "reference", "model", "ilc", "vehicle", "sitl", "safety")
        if not isinstance(d, dict):
            got = "an empty file" if d is None else _describe(d)
            self.bad((), "a mapping of mission keys (" + ", ".join(top) + ")", got)
            return None
        self.mapping(
            (),
            d,
            top,
            required={
                "name": "a non-empty string",
                "sample_time_s": "a number > 0",
                "reference": "a mapping with one of waypoints, sine, csv",
                "model": "a filter {num, den} (the nominal model P-hat)",
                "ilc": "a mapping with keys Q, L, compensator, ...",
            },
        )
        name = self.get(d, (), "name", None, self.run_name)
        ts = self.get(d, (), "sample_time_s", None, self.number, gt=0)
        ref = self.reference(d["reference"], ts) if "reference" in d else None
        model = self.model(d["model"], ts) if "model" in d else None
        ilc = self.ilc(d["ilc"], ts, model) if "ilc" in d else None
        vehicle = self.vehicle(self.section(d, "vehicle"))
        sitl = self.sitl(self.section(d, "sitl"), model)
        safety = self.safety(self.section(d, "safety"))
        if isinstance(model, IdentifySpec) and model.excitation and safety is not None:
            bound = min(safety.max_command_deviation_deg, safety.max_learning_signal_deg)
            if model.excitation.amplitude_deg > bound:
                self.bad(
                    ("model", "identify", "excitation", "amplitude_deg"),
                    f"an amplitude within safety: (<= {_fmt(bound)} deg)",
                    _describe(model.excitation.amplitude_deg),
                )
        if self.probs or None in (name, ts, ref, model, ilc, vehicle, sitl, safety):
            return None
        time_s, ref_deg, spec = ref
        return Mission(
            name=name,
            sample_time_s=ts,
            time_s=time_s,
            reference_deg=ref_deg,
            model=model,
            ilc=ilc,
            vehicle=vehicle,
            sitl=sitl,
            safety=safety,
            source=self.probs.main,
            reference_spec=spec,
        )

    def model(self, v, ts: float | None):
        """``model: {num, den}``, ``model: identify`` or ``model: {identify: {...}}``."""
        if v == "identify":
            return IdentifySpec()
        if isinstance(v, str):
            self.bad(("model",), "a filter {num, den} or identify", _describe(v))
            return None
        if not (isinstance(v, dict) and "identify" in v):
            return self.filter(("model",), v, allow_lead=False)
        if not self.mapping(("model",), v, ("identify",)) or len(v) != 1:
            return None
        path = ("model", "identify")
        m = self.mapping(path, self.section(v, "identify"), ("orders", "excitation"))
        if m is None:
            return None
        orders = None
        if m.get("orders", "auto") != "auto":
            o = m["orders"]
            ok = isinstance(o, list) and len(o) == 3 and all(type(x) is int for x in o)
            if not ok or o[0] < 0 or o[1] < 1 or o[2] < 0 or max(o) > MAX_KMN:
                self.bad(
                    path + ("orders",),
                    f"auto or [na, nb, nk] (integers, na >= 0, nb >= 1, nk >= 0, <= {MAX_KMN})",
                    _describe(o),
                )
                return None
            orders = tuple(o)
        exc = None
        if m.get("excitation") is not None:
            ep = path + ("excitation",)
            e = self.mapping(
                ep,
                m["excitation"],
                ("amplitude_deg", "duration_s", "hold_s", "seed"),
                required={"amplitude_deg": "a step amplitude in degrees"},
            )
            if e is None:
                return None
            amp = self.get(e, ep, "amplitude_deg", None, self.number, gt=0)
            dur = self.get(e, ep, "duration_s", 10.0, self.number, gt=0)
            hold = self.get(e, ep, "hold_s", 1.0, self.number, gt=0)
            seed = self.get(e, ep, "seed", 1, self.integer, ge=0)
            if None in (amp, dur, hold, seed):
                return None
            if ts is not None and dur / ts > MAX_SAMPLES:
                self.bad(ep + ("duration_s",), f"at most {MAX_SAMPLES} samples", _describe(dur))
                return None
            exc = ExcitationSpec(amp, dur, hold, seed)
        return IdentifySpec(orders=orders, excitation=exc)

    # reference
    def reference(self, v, ts: float | None):
        path = ("reference",)
        forms = {"waypoints": ("waypoints",), "sine": ("sine",), "csv": ("csv",)}
        m, form = self.in_one_form(path, v, forms, "exactly one of waypoints, sine, csv")
        if form is None:
            return None
        sub = path + (form,)
        if form == "waypoints":
            return self.waypoints(sub, m[form], ts)
        if form == "sine":
            return self.sine(sub, m[form], ts)
        return self.csv(sub, m[form], ts)

    def on_grid(self, path: tuple, t: float, ts: float) -> int | None:
        k = t / ts
        if abs(k - round(k)) >= GRID_TOLERANCE:
            self.bad(
                path,
                f"a time on the {_fmt(ts)} s sample grid (a multiple of sample_time_s)",
                _describe(t),
            )
            return None
        return round(k)

    def enough_samples(self, path: tuple, n: int, ts: float) -> bool:
        if n < 3:
            self.bad(
                path,
                f"at least 3 samples (a final time >= {_fmt(2 * ts)} s)",
                f"{n} sample{'s' if n != 1 else ''}",
            )
            return False
        if n > MAX_SAMPLES:
            self.bad(path, f"at most {MAX_SAMPLES} samples", f"{n} samples")
            return False
        return True

    def waypoints(self, path: tuple, v, ts: float | None):
        if not isinstance(v, list) or len(v) < 2:
            self.bad(path, "a list of at least 2 [time_s, heading_deg] pairs", _describe(v))
            return None
        pts: list[tuple[float, float]] = []
        ok = True
        for i, item in enumerate(v):
            p = path + (i,)
            if not isinstance(item, list) or len(item) != 2:
                self.bad(p, "a [time_s, heading_deg] pair", _describe(item))
                ok = False
                continue
            t = self.number(p + (0,), item[0], what="a finite time in seconds")
            h = self.number(p + (1,), item[1], what="a finite heading in degrees")
            if t is None or h is None:
                ok = False
                continue
            pts.append((t, h))
        if not ok:
            return None
        ks: list[int] = []
        for i, (t, _) in enumerate(pts):
            p = path + (i, 0)
            if i == 0 and t != 0:
                self.bad(p, "0 (the first waypoint starts the trial)", _describe(v[0][0]))
                ok = False
            elif i > 0 and not t > pts[i - 1][0]:
                self.bad(
                    p,
                    f"a time > {_fmt(pts[i - 1][0])} (times strictly increase)",
                    _describe(v[i][0]),
                )
                ok = False
            elif ts is not None:
                k = self.on_grid(p, t, ts)
                ok = ok and k is not None
                ks.append(k if k is not None else -1)
        if not ok or ts is None:
            return None
        n = ks[-1] + 1
        if not self.enough_samples(path[:-1], n, ts):
            return None
        heading = np.interp(
            np.arange(n, dtype=float), np.array(ks, dtype=float), np.array([h for _, h in pts])
        )
        heading[ks] = [h for _, h in pts]
        spec = FrozenMap({"waypoints": tuple(pts)})
        return self.grid(n, ts), tuple(float(x) for x in heading), spec

    @staticmethod
    def grid(n: int, ts: float) -> tuple[float, ...]:
        return tuple(k * ts for k in range(n))

    def sine(self, path: tuple, v, ts: float | None):
        keys = ("amplitude_deg", "frequency_hz", "duration_s", "offset_deg", "phase_deg")
        m = self.mapping(
            path,
            v,
            keys,
            required={
                "amplitude_deg": "a number (degrees)",
                "frequency_hz": "a number > 0 (Hz)",
                "duration_s": "a number > 0 on the sample grid",
            },
        )
        if m is None:
            return None
        amp = self.get(m, path, "amplitude_deg", None, self.number)
        nyq = 0.5 / ts if ts is not None else None
        freq = self.get(
            m,
            path,
            "frequency_hz",
            None,
            self.number,
            gt=0,
            lt=nyq,
            what=None
            if nyq is None
            else f"a frequency 0 < frequency_hz < {_fmt(nyq)} Hz (Nyquist)",
        )
        dur = self.get(m, path, "duration_s", None, self.number, gt=0)
        off = self.get(m, path, "offset_deg", 0.0, self.number)
        phase = self.get(m, path, "phase_deg", 0.0, self.number)
        if None in (amp, freq, dur, off, phase) or ts is None:
            return None
        k = self.on_grid(path + ("duration_s",), dur, ts)
        if k is None or not self.enough_samples(path[:-1], k + 1, ts):
            return None
        t = np.arange(k + 1) * ts
        y = off + amp * np.sin(2 * np.pi * freq * t + np.deg2rad(phase))
        spec = FrozenMap(
            {
                "sine": FrozenMap(
                    {
                        "amplitude_deg": amp,
                        "frequency_hz": freq,
                        "duration_s": dur,
                        "offset_deg": off,
                        "phase_deg": phase,
                    }
                )
            }
        )
        return self.grid(k + 1, ts), tuple(float(x) for x in y), spec

    def csv(self, path: tuple, v, ts: float | None):
        name = self.text(path, v, "a CSV file path (relative to the mission file)")
        if name is None:
            return None
        file = Path(name).expanduser()
        if not file.is_absolute():
            file = self.base_dir / file
        file = Path(str(file.resolve()))
        try:
            text = file.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as exc:
            why = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
            self.bad(path, "a readable CSV file", f"{file}: cannot read: {why}")
            return None
        src = str(file)
        rows = text.splitlines()
        header = [c.strip() for c in rows[0].split(",")] if rows else []
        if header != ["time_s", "heading_deg"]:
            self.probs.add(
                (src, 1), path, "the header time_s,heading_deg", _describe(rows[0] if rows else "")
            )
            return None
        bad = 0
        times, heads = [], []
        for lineno, row in enumerate(rows[1:], start=2):
            if not row.strip():
                continue
            cells = [c.strip() for c in row.split(",")]
            try:
                t, h = (float(c) for c in cells) if len(cells) == 2 else (None, None)
            except ValueError:
                t = h = None
            if t is None or not (math.isfinite(t) and math.isfinite(h)):
                self.probs.add(
                    (src, lineno), path, "two finite numbers time_s,heading_deg", _describe(row)
                )
                bad += 1
            elif ts is not None:
                k = len(times)
                if abs(t / ts - k) >= GRID_TOLERANCE:
                    self.probs.add(
                        (src, lineno),
                        path,
                        f"time {_fmt(k * ts)} (row {k} of the {_fmt(ts)} s grid from 0)",
                        _describe(t),
                    )
                    bad += 1
            times.append(t)
            heads.append(h)
            if bad >= 5:
                self.probs.add(
                    (src, lineno),
                    path,
                    "a CSV on the sample grid",
                    "more problems (stopped after 5)",
                )
                return None
        if bad or ts is None:
            return None
        if not self.enough_samples(path, len(heads), ts):
            return None
        return self.grid(len(heads), ts), tuple(heads), FrozenMap({"csv": src})

    # ilc
    def ilc(self, v, ts: float | None, model: FilterSpec | None) -> IlcSpec | None:
        path = ("ilc",)
        keys = (
            "Q",
            "L",
            "compensator",
            "sigma",
            "convergence",
            "plateau_tolerance",
            "plateau_trials",
            "trials",
            "guard",
            "band_hz",
            "noise_robust",
            "average_trials",
        )
        m = self.mapping(
            path,
            v,
            keys,
            required={
                "Q": "{lowpass: {cutoff_hz, order}} or a filter {num, den, lead}",
                "L": "{inverse_of: model} or a filter {num, den, lead}",
                "compensator": "{design: 1..4}, {k, m, n} or none",
            },
        )
        if m is None:
            return None
        nyq = 0.5 / ts if ts is not None else None
        q = self.q(m["Q"], nyq) if "Q" in m else None
        L = self.l_filter(m["L"], model) if "L" in m else None
        comp = self.compensator(m["compensator"]) if "compensator" in m else _MISSING
        sigma = self.get(m, path, "sigma", 1e-5, self.number, gt=0)
        conv = self.get(m, path, "convergence", "plateau", self.choice, CONVERGENCE_RULES)
        ptol = self.get(m, path, "plateau_tolerance", 0.02, self.number, gt=0, lt=1)
        ptrials = self.get(m, path, "plateau_trials", 2, self.integer, ge=1)
        trials = self.get(m, path, "trials", 14, self.integer, ge=1, le=MAX_TRIALS)
        guard = self.get(m, path, "guard", True, self.boolean)
        band = self.get(m, path, "band_hz", 1.0, self.number, gt=0, le=nyq)
        robust = self.get(m, path, "noise_robust", False, self.boolean)
        avg = self.get(m, path, "average_trials", 2, self.integer, ge=1, le=20)
        values = (q, L, sigma, conv, ptol, ptrials, trials, guard, band, robust, avg)
        if None in values or comp is _MISSING:
            return None
        return IlcSpec(
            Q=q,
            L=L,
            compensator=comp,
            sigma=sigma,
            convergence=conv,
            plateau_tolerance=ptol,
            plateau_trials=ptrials,
            trials=trials,
            guard=guard,
            band_hz=band,
            noise_robust=robust,
            average_trials=avg,
        )

    def q(self, v, nyq: float | None):
        path = ("ilc", "Q")
        forms = {"lowpass": ("lowpass",), "filter": ("num", "den", "lead")}
        m, form = self.in_one_form(path, v, forms, "either lowpass or num/den/lead")
        if form is None:
            return None
        if form == "filter":
            return self.explicit(path, m)
        lp = path + ("lowpass",)
        s = self.mapping(
            lp,
            m["lowpass"],
            ("cutoff_hz", "order", "zero_phase", "edge"),
            required={"cutoff_hz": "a cutoff frequency in Hz", "order": "a Butterworth order"},
        )
        if s is None:
            return None
        if nyq is not None:
            cut = self.get(
                s,
                lp,
                "cutoff_hz",
                None,
                self.number,
                gt=0,
                lt=nyq,
                what=f"a cutoff 0 < cutoff_hz < {_fmt(nyq)} Hz (Nyquist)",
            )
        else:
            cut = self.get(s, lp, "cutoff_hz", None, self.number, gt=0)
        order = self.get(s, lp, "order", None, self.integer, ge=1, le=MAX_LOWPASS_ORDER)
        zp = self.get(s, lp, "zero_phase", True, self.boolean)
        edge = self.get(s, lp, "edge", "auto", self.choice, Q_EDGES)
        if None in (cut, order, zp, edge):
            return None
        return LowpassSpec(cutoff_hz=cut, order=order, zero_phase=zp, edge=edge)

    def l_filter(self, v, model: FilterSpec | None):
        path = ("ilc", "L")
        forms = {"inverse": ("inverse_of", "gain", "method"), "filter": ("num", "den", "lead")}
        m, form = self.in_one_form(path, v, forms, "either inverse_of/gain/method or num/den/lead")
        if form is None:
            return None
        if form == "filter":
            return self.explicit(path, m)
        of = self.get(m, path, "inverse_of", "model", self.choice, ("model",))
        gain = self.get(m, path, "gain", 1.0, self.number, gt=0)
        method = self.get(m, path, "method", "auto", self.choice, L_METHODS)
        if method == "exact" and isinstance(model, FilterSpec):
            zeros = np.roots(model.num) if len(model.num) > 1 else np.array([])
            if zeros.size and float(np.max(np.abs(zeros))) >= 1:
                self.bad(
                    path + ("method",),
                    "auto or zpetc for a model with zeros outside the unit circle "
                    "(its exact inverse is unstable)",
                    "'exact'",
                )
                method = None
        if None in (of, gain, method):
            return None
        return InverseSpec(of=of, gain=gain, method=method)

    def compensator(self, v):
        path = ("ilc", "compensator")
        if v is None or (isinstance(v, str) and v.strip().lower() == "none"):
            return None
        if isinstance(v, str) and v.strip().lower() == "auto":
            return AutoCompensatorSpec()
        if not isinstance(v, dict):
            self.bad(path, "{design: 1..4}, {k, m, n}, auto or none", _describe(v))
            return _MISSING
        forms = {"design": ("design",), "kmn": ("k", "m", "n")}
        m, form = self.in_one_form(path, v, forms, "either design or k/m/n")
        if form is None:
            return _MISSING
        if form == "design":
            d = self.integer(path + ("design",), m["design"], ge=1, le=4)
            if d is None:
                return _MISSING
            k, mm, n = TABLE1_DESIGNS[d]
            return CompensatorSpec(k=k, m=mm, n=n, design=d)
        for key in ("k", "m", "n"):
            if key not in m:
                self.missing(path + (key,), f"an integer ({key} of eq. (12))")
        k = self.get(m, path, "k", None, self.integer, ge=1, le=MAX_KMN)
        mm = self.get(m, path, "m", None, self.integer, ge=0, le=MAX_KMN)
        n = self.get(m, path, "n", None, self.integer, ge=0, le=MAX_KMN)
        if None in (k, mm, n):
            return _MISSING
        return CompensatorSpec(k=k, m=mm, n=n)

    # vehicle / sitl / safety
    def vehicle(self, v) -> VehicleSpec | None:
        path = ("vehicle",)
        keys = (
            "connection",
            "backend",
            "transport",
            "player",
            "signing_key_file",
            "signing_key_env",
            "rest_tolerance_deg",
            "rest_samples",
            "rest_timeout_s",
            "connect_timeout_s",
            "link_timeout_s",
            "trial_retries",
            "lockstep",
            "start",
            "takeoff_altitude_m",
            "land_at_end",
            "gcs_system_id",
            "gcs_component_id",
            "system_id",
        )
        m = self.mapping(path, v, keys)
        if m is None:
            return None
        g = self.get
        conn = g(
            m,
            path,
            "connection",
            "sitl",
            self.text,
            "sitl or a connection URL (e.g. udpin:0.0.0.0:14550)",
        )
        backend = g(m, path, "backend", "pymavlink", self.choice, BACKENDS)
        transport = g(m, path, "transport", "upload", self.choice, TRANSPORTS)
        player = g(m, path, "player", "auto", self.choice, PLAYERS)
        key_file = None
        if m.get("signing_key_file") is not None:
            key_file = _MISSING
            s = self.text(
                path + ("signing_key_file",), m["signing_key_file"], "a path to a signing key file"
            )
            if s is not None:
                p = Path(s).expanduser()
                key_file = p if p.is_absolute() else Path(str((self.base_dir / p).resolve()))
                problem = _signing_key_file_problem(key_file)
                if problem:
                    self.bad(
                        path + ("signing_key_file",),
                        "a readable file of 64 hexadecimal characters on one line",
                        f"{s!r} ({problem})",
                    )
        key_env = m.get("signing_key_env")
        if key_env is not None and (not isinstance(key_env, str) or not _KEY_RE.match(key_env)):
            self.bad(
                path + ("signing_key_env",), "an environment variable name", _describe(key_env)
            )
            key_env = _MISSING
        if m.get("signing_key_file") is not None and m.get("signing_key_env") is not None:
            self.bad(
                path + ("signing_key_env",),
                "at most one of signing_key_file, signing_key_env",
                "both",
            )
            key_env = _MISSING
        tol = g(m, path, "rest_tolerance_deg", 0.05, self.number, gt=0)
        samples = g(m, path, "rest_samples", 200, self.integer, ge=1)
        rest_to = g(m, path, "rest_timeout_s", 120.0, self.number, gt=0)
        conn_to = g(m, path, "connect_timeout_s", 20.0, self.number, gt=0)
        link_to = g(m, path, "link_timeout_s", 30.0, self.number, gt=0)
        retries = g(m, path, "trial_retries", 3, self.integer, ge=0)
        lockstep = m.get("lockstep")
        if lockstep is not None:
            lockstep = self.boolean(path + ("lockstep",), lockstep)
            if lockstep is None:
                lockstep = _MISSING
        start = g(m, path, "start", "airborne", self.choice, STARTS)
        takeoff_alt = m.get("takeoff_altitude_m")
        if takeoff_alt is not None:
            takeoff_alt = self.number(path + ("takeoff_altitude_m",), takeoff_alt, gt=0)
            if takeoff_alt is None:
                takeoff_alt = _MISSING
        elif start == "takeoff":
            self.missing(
                path + ("takeoff_altitude_m",),
                "a number > 0 (metres above the ground) when vehicle.start is takeoff",
            )
            takeoff_alt = _MISSING
        land = g(m, path, "land_at_end", False, self.boolean)
        ids = []
        for key in ("gcs_system_id", "gcs_component_id", "system_id"):
            ident = m.get(key)
            if ident is not None:
                ident = self.integer(path + (key,), ident, ge=1, le=255)
                if ident is None:
                    ident = _MISSING
            ids.append(ident)
        vals = (conn, backend, transport, player, tol, samples, rest_to, conn_to, link_to, retries)
        optional = (key_file, key_env, lockstep, takeoff_alt, *ids)
        if None in vals + (start, land) or _MISSING in optional:
            return None
        return VehicleSpec(
            connection=conn,
            backend=backend,
            transport=transport,
            player=player,
            signing_key_file=key_file,
            signing_key_env=key_env,
            rest_tolerance_deg=tol,
            rest_samples=samples,
            rest_timeout_s=rest_to,
            connect_timeout_s=conn_to,
            link_timeout_s=link_to,
            trial_retries=retries,
            lockstep=lockstep,
            start=start,
            takeoff_altitude_m=takeoff_alt,
            land_at_end=land,
            gcs_system_id=ids[0],
            gcs_component_id=ids[1],
            system_id=ids[2],
        )

    def sitl(self, v, model: FilterSpec | None) -> SitlSpec | None:
        path = ("sitl",)
        keys = (
            "plant",
            "noise_std_deg",
            "noise_frozen",
            "seed",
            "initial_heading_deg",
            "autopilot",
            "yaw_rate_limit_deg_s",
        )
        m = self.mapping(path, v, keys)
        if m is None:
            return None
        plant = (
            self.filter(path + ("plant",), m["plant"], allow_lead=False) if "plant" in m else model
        )
        if isinstance(plant, IdentifySpec):
            plant = FilterSpec(*DEFAULT_SITL_PLANT)
        noise = self.get(m, path, "noise_std_deg", 0.0, self.number, ge=0)
        frozen = self.get(m, path, "noise_frozen", False, self.boolean)
        seed = self.get(m, path, "seed", 1, self.integer, ge=0)
        h0 = m.get("initial_heading_deg")
        if h0 is not None:
            h0 = self.number(path + ("initial_heading_deg",), h0)
            if h0 is None:
                h0 = _MISSING
        autopilot = self.get(m, path, "autopilot", "ideal", self.choice, AUTOPILOTS)
        limit = m.get("yaw_rate_limit_deg_s")
        if limit is not None:
            limit = self.number(path + ("yaw_rate_limit_deg_s",), limit, ge=0)
            if limit is None:
                limit = _MISSING
        if None in (plant, noise, frozen, seed, autopilot) or _MISSING in (h0, limit):
            return None
        return SitlSpec(
            plant=plant,
            noise_std_deg=noise,
            noise_frozen=frozen,
            seed=seed,
            initial_heading_deg=h0,
            autopilot=autopilot,
            yaw_rate_limit_deg_s=limit,
        )

    def safety(self, v) -> SafetySpec | None:
        path = ("safety",)
        keys = (
            "max_command_deviation_deg",
            "max_learning_signal_deg",
            "max_learning_rate_deg_s",
            "abort_error_growth",
            "abort_on_mode_change",
        )
        m = self.mapping(path, v, keys)
        if m is None:
            return None
        g = self.get
        dev = g(m, path, "max_command_deviation_deg", 45.0, self.number, gt=0)
        sig = g(m, path, "max_learning_signal_deg", 45.0, self.number, gt=0)
        rate = g(m, path, "max_learning_rate_deg_s", 180.0, self.number, gt=0)
        growth = g(m, path, "abort_error_growth", 10.0, self.number, gt=1)
        mode = g(m, path, "abort_on_mode_change", True, self.always_true)
        if None in (dev, sig, rate, growth, mode):
            return None
        return SafetySpec(
            max_command_deviation_deg=dev,
            max_learning_signal_deg=sig,
            max_learning_rate_deg_s=rate,
            abort_error_growth=growth,
            abort_on_mode_change=mode,
        )


# --------------------------------------------------------------------------------------------
# Public API
# --------------------------------------------------------------------------------------------


def parse_mission_text(
    text: str,
    source: str = "<mission>",
    base_dir: Path | None = None,
    overrides: Sequence[str] = (),
) -> Mission:
    """Validate mission YAML ``text``; ``source`` names it in messages, ``base_dir`` anchors
    relative paths (CSV reference, signing key file; default: the current directory).

    Raises :class:`MissionError` listing every problem found, one line each.
    """
    if isinstance(overrides, str):
        overrides = (overrides,)
    probs = _Problems(source)
    doc = _compose(text, source, probs)
    if doc is None:
        _apply_overrides(_Doc(), overrides, probs)  # still report malformed overrides
        raise MissionError(probs.lines())
    _apply_overrides(doc, overrides, probs)
    base = Path(base_dir) if base_dir is not None else Path.cwd()
    mission = _Checker(doc, probs, base).run()
    if probs or mission is None:
        raise MissionError(
            probs.lines()
            or [f"{source}:1: (top level): expected a valid mission, got an incomplete one"]
        )
    return mission


def load_mission(path: str | Path, overrides: Sequence[str] = ()) -> Mission:
    """Read and validate the mission file at ``path`` (with ``--set`` ``overrides``)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        why = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
        raise MissionError([f"{path}: cannot read: {why}"]) from None
    return parse_mission_text(text, source=str(path), base_dir=path.parent, overrides=overrides)


def _filter_dict(f: FilterSpec, with_lead: bool) -> dict:
    out: dict = {"num": list(f.num), "den": list(f.den)}
    if with_lead and f.lead:
        out["lead"] = f.lead
    return out


def _model_dict(model):
    if isinstance(model, FilterSpec):
        return _filter_dict(model, False)
    body: dict = {"orders": "auto" if model.orders is None else list(model.orders)}
    e = model.excitation
    if e is not None:
        body["excitation"] = {
            "amplitude_deg": e.amplitude_deg,
            "duration_s": e.duration_s,
            "hold_s": e.hold_s,
            "seed": e.seed,
        }
    return {"identify": body}


def _plain(v):
    if isinstance(v, Mapping):
        return {k: _plain(x) for k, x in v.items()}
    if isinstance(v, tuple | list):
        return [_plain(x) for x in v]
    return v


def mission_to_yaml(mission: Mission) -> str:
    """The resolved mission as YAML; :func:`parse_mission_text` reads it back equal.

    A CSV reference is written with its absolute path.
    """
    ilc = mission.ilc
    if isinstance(ilc.Q, LowpassSpec):
        q: dict = {
            "lowpass": {
                "cutoff_hz": ilc.Q.cutoff_hz,
                "order": ilc.Q.order,
                "zero_phase": ilc.Q.zero_phase,
                "edge": ilc.Q.edge,
            }
        }
    else:
        q = _filter_dict(ilc.Q, True)
    if isinstance(ilc.L, InverseSpec):
        L: dict = {"inverse_of": ilc.L.of, "gain": ilc.L.gain, "method": ilc.L.method}
    else:
        L = _filter_dict(ilc.L, True)
    c = ilc.compensator
    comp: Any = (
        "none"
        if c is None
        else "auto"
        if isinstance(c, AutoCompensatorSpec)
        else {"design": c.design}
        if c.design is not None
        else {"k": c.k, "m": c.m, "n": c.n}
    )
    v = mission.vehicle
    s = mission.sitl
    doc = {
        "name": mission.name,
        "sample_time_s": mission.sample_time_s,
        "reference": _plain(mission.reference_spec),
        "model": _model_dict(mission.model),
        "ilc": {
            "Q": q,
            "L": L,
            "compensator": comp,
            "sigma": ilc.sigma,
            "convergence": ilc.convergence,
            "plateau_tolerance": ilc.plateau_tolerance,
            "plateau_trials": ilc.plateau_trials,
            "trials": ilc.trials,
            "guard": ilc.guard,
            "band_hz": ilc.band_hz,
            "noise_robust": ilc.noise_robust,
            "average_trials": ilc.average_trials,
        },
        "vehicle": {
            "connection": v.connection,
            "backend": v.backend,
            "transport": v.transport,
            "player": v.player,
            "signing_key_file": None if v.signing_key_file is None else str(v.signing_key_file),
            "signing_key_env": v.signing_key_env,
            "rest_tolerance_deg": v.rest_tolerance_deg,
            "rest_samples": v.rest_samples,
            "rest_timeout_s": v.rest_timeout_s,
            "connect_timeout_s": v.connect_timeout_s,
            "link_timeout_s": v.link_timeout_s,
            "trial_retries": v.trial_retries,
            "lockstep": v.lockstep,
            "start": v.start,
            "takeoff_altitude_m": v.takeoff_altitude_m,
            "land_at_end": v.land_at_end,
            "gcs_system_id": v.gcs_system_id,
            "gcs_component_id": v.gcs_component_id,
            "system_id": v.system_id,
        },
        "sitl": {
            "plant": _filter_dict(s.plant, False),
            "noise_std_deg": s.noise_std_deg,
            "noise_frozen": s.noise_frozen,
            "seed": s.seed,
            "initial_heading_deg": s.initial_heading_deg,
            "autopilot": s.autopilot,
            "yaw_rate_limit_deg_s": s.yaw_rate_limit_deg_s,
        },
        "safety": {
            f: getattr(mission.safety, f)
            for f in (
                "max_command_deviation_deg",
                "max_learning_signal_deg",
                "max_learning_rate_deg_s",
                "abort_error_growth",
                "abort_on_mode_change",
            )
        },
    }
    return "# gcs-ilc mission, resolved (overrides applied)\n" + dump_yaml(doc)


def dump_yaml(data: Any) -> str:
    """``data`` as YAML that gcs-ilc's loader reads back equal: a string that the loader would
    take for a number (YAML 1.2 floats such as ``0E0`` or ``1e5``, which PyYAML's own dumper
    leaves unquoted) is quoted."""
    return yaml.dump(
        data,
        Dumper=_Dumper,
        sort_keys=False,
        default_flow_style=False,
        allow_unicode=True,
        width=100,
    )
