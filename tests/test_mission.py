"""Mission loader: shipped missions, round trip, --set overrides, broken missions, properties."""

from __future__ import annotations

import pickle
import tempfile
from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from gcs_ilc.errors import MissionError
from gcs_ilc.mission import (
    CompensatorSpec,
    FilterSpec,
    InverseSpec,
    LowpassSpec,
    Mission,
    dump_yaml,
    load_mission,
    mission_to_yaml,
    parse_mission_text,
)

MISSIONS = Path(__file__).resolve().parents[1] / "missions"
EQ20 = FilterSpec(num=(0.0, 0.01241), den=(0.9829, -1.775, 0.8041))
EQ21 = FilterSpec(num=(0.0, 0.01241), den=(0.7175, -1.292, 0.587))

BASE = """\
name: t
sample_time_s: 0.1
reference:
  waypoints: [[0, 0], [1, 10], [2, 0]]
model:
  num: [0, 0.01241]
  den: [0.9829, -1.775, 0.8041]
ilc:
  Q: {lowpass: {cutoff_hz: 0.6, order: 2}}
  L: {inverse_of: model}
  compensator: {design: 2}
  trials: 5
"""


_KEYS = Path(tempfile.mkdtemp(prefix="gcs-ilc-keys-"))
KEY_FILE = _KEYS / "good.hex"
KEY_FILE.write_text("0f" * 32 + "\n")
SHORT_KEY_FILE = _KEYS / "short.hex"
SHORT_KEY_FILE.write_text("abcdef\n")


def parse(text: str = BASE, overrides=(), **kw) -> Mission:
    return parse_mission_text(text, "m.yaml", overrides=overrides, **kw)


def problems(text: str = BASE, overrides=(), **kw) -> list[str]:
    with pytest.raises(MissionError) as info:
        parse(text, overrides, **kw)
    return info.value.problems


def sub(old: str, new: str, text: str = BASE) -> str:
    assert old in text, old
    return text.replace(old, new, 1)


# ----------------------------------------------------------------------------- shipped missions


@pytest.mark.parametrize(
    "name", ["default", "paper_scenario1", "paper_scenario2", "paper_scenario3"]
)
def test_shipped_mission_loads_and_round_trips(name):
    m = load_mission(MISSIONS / f"{name}.yaml")
    assert m == parse_mission_text(mission_to_yaml(m))
    assert m.sitl.plant == EQ20
    rule = (
        "plateau" if name == "default" else "paper"
    )  # default flies over MAVLink: see its comment
    assert m.ilc.sigma == 1e-5 and m.ilc.convergence == rule and m.ilc.trials == 14
    assert m.ilc.Q == LowpassSpec(cutoff_hz=0.6, order=2, zero_phase=True, edge="auto")
    assert m.ilc.L == InverseSpec()
    assert m.vehicle.connection == "sitl"
    if name == "default":  # the px4 personality from the ground, the setpoint stream
        assert m.sitl.autopilot == "px4" and m.vehicle.transport == "stream"
        assert m.vehicle.start == "takeoff" and m.vehicle.takeoff_altitude_m == 5.0
    else:  # the paper's scenarios: the ideal vehicle and its player
        assert m.sitl.autopilot == "ideal" and m.vehicle.transport == "upload"


def test_default_mission_is_the_spec_example():
    m = load_mission(MISSIONS / "default.yaml")
    assert m.name == "default" and m.sample_time_s == 0.1
    assert m.model == EQ20 and m.sitl.noise_std_deg == 0.0
    assert m.ilc.compensator == CompensatorSpec(k=1, m=0, n=1, design=2)
    assert m.n_samples == 251 and m.duration_s == pytest.approx(25.0)
    r = m.reference
    assert [r[0], r[50], r[100], r[150], r[250]] == [0, 30, 30, -20, 0]
    assert r[25] == pytest.approx(15.0)


def test_paper_scenarios():
    s1 = load_mission(MISSIONS / "paper_scenario1.yaml")
    s2 = load_mission(MISSIONS / "paper_scenario2.yaml")
    s3 = load_mission(MISSIONS / "paper_scenario3.yaml")
    assert s1.name == "paper-scenario-1" and s1.model == EQ20
    assert s1.ilc.compensator == CompensatorSpec(1, 0, 0, design=1)
    for s in (s2, s3):
        assert s.model == EQ21 and s.sitl.plant == EQ20
        assert s.sitl.noise_std_deg == 0.02 and s.sitl.noise_frozen and s.sitl.seed == 1
    assert s2.reference_deg == s1.reference_deg
    assert s3.n_samples == 401
    t = np.asarray(s3.time_s)
    np.testing.assert_allclose(s3.reference, 20 * np.sin(2 * np.pi * 0.1 * t), atol=1e-12)
    assert dict(s3.reference_spec)["sine"]["amplitude_deg"] == 20


# ----------------------------------------------------------------------------- basics


def test_defaults_and_grid():
    m = parse()
    assert m.time_s == tuple(k * 0.1 for k in range(21))
    assert m.reference_deg[10] == 10 and m.reference_deg[5] == pytest.approx(5)
    assert m.sitl.plant == m.model  # sitl.plant defaults to model
    assert m.vehicle.backend == "pymavlink" and m.vehicle.lockstep is None
    assert m.safety.max_command_deviation_deg == 45.0
    assert m.ilc.guard and m.ilc.band_hz == 1.0
    # the defaults missions/default.yaml argues for (its comments say why)
    assert m.ilc.convergence == "plateau" and m.ilc.plateau_tolerance == 0.02
    assert m.ilc.plateau_trials == 2
    assert m.vehicle.rest_samples == 200 and m.vehicle.rest_tolerance_deg == 0.05
    assert m.source == "m.yaml"
    assert isinstance(m.reference, np.ndarray)
    m.reference[0] = 99  # a copy
    assert m.reference_deg[0] == 0


def test_mission_is_frozen_hashable_and_picklable():
    m = parse()
    with pytest.raises(AttributeError):
        m.name = "x"  # type: ignore[misc]
    assert hash(m) == hash(parse())
    assert pickle.loads(pickle.dumps(m)) == m


def test_yaml12_float_and_null_sections():
    m = parse(BASE + "  sigma: 1e-4\nsitl:\nsafety:\n")
    assert m.ilc.sigma == 1e-4


def test_compensator_forms():
    assert parse(sub("{design: 2}", "none")).ilc.compensator is None
    assert parse(sub("{design: 2}", "null")).ilc.compensator is None
    assert parse(sub("{design: 2}", "{k: 2, m: 1, n: 3}")).ilc.compensator == CompensatorSpec(
        2, 1, 3
    )
    for d, kmn in {1: (1, 0, 0), 2: (1, 0, 1), 3: (1, 1, 1), 4: (1, 1, 2)}.items():
        c = parse(sub("{design: 2}", f"{{design: {d}}}")).ilc.compensator
        assert (c.k, c.m, c.n, c.design) == (*kmn, d)


def test_explicit_filters():
    m = parse(sub("Q: {lowpass: {cutoff_hz: 0.6, order: 2}}", "Q: {num: [0.5, 0.5], den: [1]}"))
    assert m.ilc.Q == FilterSpec((0.5, 0.5), (1.0,), 0)
    m = parse(sub("L: {inverse_of: model}", "L: {num: [80.6, -143], den: [1], lead: 1}"))
    assert m.ilc.L == FilterSpec((80.6, -143.0), (1.0,), 1)


def test_sine_and_csv_references(tmp_path):
    sine = (
        "  sine: {amplitude_deg: 5, frequency_hz: 0.5, duration_s: 2, offset_deg: 10, "
        "phase_deg: 90}\n"
    )
    m = parse(sub("  waypoints: [[0, 0], [1, 10], [2, 0]]\n", sine))
    np.testing.assert_allclose(
        m.reference, 10 + 5 * np.cos(np.pi * np.arange(21) * 0.1), atol=1e-12
    )
    rows = "\n".join(f"{k / 10},{k * k}" for k in range(4))
    (tmp_path / "ref.csv").write_text("time_s,heading_deg\n" + rows + "\n")
    (tmp_path / "m.yaml").write_text(
        sub("  waypoints: [[0, 0], [1, 10], [2, 0]]\n", "  csv: ref.csv\n")
    )
    m = load_mission(tmp_path / "m.yaml")
    assert m.reference_deg == (0, 1, 4, 9) and m.n_samples == 4
    assert m == parse_mission_text(mission_to_yaml(m))  # csv written with its absolute path


def test_signing_key_file_is_relative_to_mission(tmp_path):
    (tmp_path / "m.yaml").write_text(BASE + "vehicle: {signing_key_file: key.hex}\n")
    (tmp_path / "key.hex").write_text("ab" * 32)
    m = load_mission(tmp_path / "m.yaml")
    assert m.vehicle.signing_key_file == (tmp_path / "key.hex").resolve()
    assert m == parse_mission_text(mission_to_yaml(m))


# ----------------------------------------------------------------------------- overrides


def test_overrides():
    m = parse(
        overrides=[
            "ilc.compensator.design=3",
            "sitl.noise_std_deg=0.1",
            "vehicle.transport=stream",
            "ilc.Q.lowpass.cutoff_hz=0.8",
        ]
    )
    assert m.ilc.compensator == CompensatorSpec(1, 1, 1, design=3)
    assert m.sitl.noise_std_deg == 0.1 and m.vehicle.transport == "stream"
    assert m.ilc.Q.cutoff_hz == 0.8
    assert parse(overrides=["ilc.compensator=none"]).ilc.compensator is None
    m = parse(
        overrides=["reference={sine: {amplitude_deg: 20, frequency_hz: 0.1, duration_s: 40}}"]
    )
    assert m.n_samples == 401 and set(m.reference_spec) == {"sine"}


def test_override_replaces_competing_forms():
    kmn = sub("{design: 2}", "{k: 2, m: 1, n: 3}")
    assert parse(kmn, ["ilc.compensator.design=3"]).ilc.compensator.design == 3
    # k/m/n on a design: the design is expanded first, then the key set
    assert parse(overrides=["ilc.compensator.n=2"]).ilc.compensator == CompensatorSpec(1, 0, 2)
    none = sub("{design: 2}", "none")
    assert parse(none, ["ilc.compensator.design=4"]).ilc.compensator.design == 4
    explicit_q = sub("Q: {lowpass: {cutoff_hz: 0.6, order: 2}}", "Q: {num: [1], den: [1]}")
    q = parse(explicit_q, ["ilc.Q.lowpass={cutoff_hz: 0.5, order: 3}"]).ilc.Q
    assert q == LowpassSpec(0.5, 3)
    assert parse(overrides=["ilc.L.num=[1]", "ilc.L.den=[1]"]).ilc.L == FilterSpec((1.0,), (1.0,))
    assert (
        parse(
            overrides=["reference.sine={amplitude_deg: 1, frequency_hz: 0.2, duration_s: 1}"]
        ).n_samples
        == 11
    )


def test_override_creates_keys_and_sections():
    m = parse(
        overrides=[
            "safety.max_command_deviation_deg=45",
            "sitl.plant.num=[0, 0.02]",
            "sitl.plant.den=[1, -0.5]",
            "name=sweep",
        ]
    )
    assert m.safety.max_command_deviation_deg == 45
    assert m.sitl.plant == FilterSpec((0.0, 0.02), (1.0, -0.5))
    assert m.name == "sweep"


def test_load_mission_with_overrides_round_trips(tmp_path):
    m = load_mission(MISSIONS / "paper_scenario2.yaml", ["ilc.compensator.design=4"])
    (tmp_path / "resolved.yaml").write_text(mission_to_yaml(m))
    assert load_mission(tmp_path / "resolved.yaml") == m


# ----------------------------------------------------------------------------- broken missions

KEYS_ILC = (
    "Q, L, compensator, sigma, convergence, plateau_tolerance, plateau_trials, trials, "
    "guard, band_hz, noise_robust, average_trials"
)
KEYS_TOP = "name, sample_time_s, reference, model, ilc, vehicle, sitl, safety"
WP = "  waypoints: [[0, 0], [1, 10], [2, 0]]\n"

BROKEN = [
    (
        "take_control_back",
        sub("name: t", "name: t\nsafety: {abort_on_mode_change: false}"),
        "m.yaml:2: safety.abort_on_mode_change: expected true (gcs-ilc never takes control back "
        "from a pilot), got false (a boolean)",
    ),
    (
        "name_with_slash",
        sub("name: t", "name: runs/../t"),
        "m.yaml:1: name: expected a non-empty printable name without / or \\, got 'runs/../t'",
    ),
    (
        "ts_bool",
        sub("sample_time_s: 0.1", "sample_time_s: true"),
        "m.yaml:2: sample_time_s: expected a number > 0, got true (a boolean)",
    ),
    (
        "ts_zero",
        sub("sample_time_s: 0.1", "sample_time_s: 0"),
        "m.yaml:2: sample_time_s: expected a number > 0, got 0",
    ),
    (
        "ts_string",
        sub("sample_time_s: 0.1", "sample_time_s: 0.1s"),
        "m.yaml:2: sample_time_s: expected a number > 0, got '0.1s'",
    ),
    (
        "ts_nan",
        sub("sample_time_s: 0.1", "sample_time_s: .nan"),
        "m.yaml:2: sample_time_s: expected a finite number, got nan",
    ),
    (
        "unknown_top",
        BASE + "colour: red\n",
        f"m.yaml:13: colour: expected one of the keys {KEYS_TOP}, got unknown key 'colour'",
    ),
    (
        "unknown_ilc",
        BASE + "  foo: 1\n",
        f"m.yaml:13: ilc.foo: expected one of the keys {KEYS_ILC}, got unknown key 'foo'",
    ),
    (
        "model_lead",
        sub("  den: [0.9829, -1.775, 0.8041]\n", "  den: [0.9829, -1.775, 0.8041]\n  lead: 1\n"),
        "m.yaml:8: model.lead: expected one of the keys num, den, got unknown key 'lead'",
    ),
    (
        "improper",
        sub("den: [0.9829", "den: [0"),
        "m.yaml:7: model.den: expected a proper, causal filter with den[0] != 0, "
        "got den[0] = 0 (improper/non-causal)",
    ),
    (
        "unstable_model",
        sub("den: [0.9829, -1.775, 0.8041]", "den: [1, -1.5]"),
        "m.yaml:7: model.den: expected a stable filter (every pole |z| < 1), "
        "got a pole at |z| = 1.5",
    ),
    (
        "unstable_plant",
        BASE + "sitl:\n  plant: {num: [1], den: [1, -1]}\n",
        "m.yaml:14: sitl.plant.den: expected a stable filter (every pole |z| < 1), "
        "got a pole at |z| = 1",
    ),
    (
        "unstable_L",
        sub("L: {inverse_of: model}", "L: {num: [1], den: [0.5, 1]}"),
        "m.yaml:10: ilc.L.den: expected a stable filter (every pole |z| < 1), "
        "got a pole at |z| = 2",
    ),
    (
        "zero_num",
        sub("num: [0, 0.01241]", "num: [0, 0]"),
        "m.yaml:6: model.num: expected a numerator with at least one nonzero coefficient, "
        "got all zeros",
    ),
    (
        "num_string",
        sub("num: [0, 0.01241]", "num: [0, x]"),
        "m.yaml:6: model.num[1]: expected a finite number, got 'x'",
    ),
    (
        "lead_negative",
        sub("L: {inverse_of: model}", "L: {num: [1], den: [1], lead: -1}"),
        "m.yaml:10: ilc.L.lead: expected an integer >= 0, got -1",
    ),
    (
        "lead_float",
        sub("L: {inverse_of: model}", "L: {num: [1], den: [1], lead: 1.5}"),
        "m.yaml:10: ilc.L.lead: expected an integer >= 0, got 1.5",
    ),
    (
        "k_zero",
        sub("{design: 2}", "{k: 0, m: 0, n: 1}"),
        "m.yaml:11: ilc.compensator.k: expected an integer from 1 to 10, got 0",
    ),
    (
        "m_negative",
        sub("{design: 2}", "{k: 1, m: -1, n: 1}"),
        "m.yaml:11: ilc.compensator.m: expected an integer from 0 to 10, got -1",
    ),
    (
        "n_negative",
        sub("{design: 2}", "{k: 1, m: 0, n: -2}"),
        "m.yaml:11: ilc.compensator.n: expected an integer from 0 to 10, got -2",
    ),
    (
        "k_bool",
        sub("{design: 2}", "{k: true, m: 0, n: 1}"),
        "m.yaml:11: ilc.compensator.k: expected an integer from 1 to 10, got true (a boolean)",
    ),
    (
        "n_missing",
        sub("{design: 2}", "{k: 1, m: 0}"),
        "m.yaml:11: ilc.compensator.n: expected an integer (n of eq. (12)), "
        "got nothing (the key is missing)",
    ),
    (
        "design_5",
        sub("{design: 2}", "{design: 5}"),
        "m.yaml:11: ilc.compensator.design: expected an integer from 1 to 4, got 5",
    ),
    (
        "design_and_k",
        sub("{design: 2}", "{design: 2, k: 1}"),
        "m.yaml:11: ilc.compensator: expected either design or k/m/n, not several forms at once, "
        "got keys of design and k",
    ),
    (
        "compensator_word",
        sub("{design: 2}", "traditional"),
        "m.yaml:11: ilc.compensator: expected {design: 1..4}, {k, m, n}, auto or none, "
        "got 'traditional'",
    ),
    (
        "cutoff_nyquist",
        sub("cutoff_hz: 0.6", "cutoff_hz: 5"),
        "m.yaml:9: ilc.Q.lowpass.cutoff_hz: expected a cutoff 0 < cutoff_hz < 5 Hz (Nyquist), "
        "got 5",
    ),
    (
        "q_both_forms",
        sub(
            "Q: {lowpass: {cutoff_hz: 0.6, order: 2}}",
            "Q: {lowpass: {cutoff_hz: 0.6, order: 2}, num: [1], den: [1]}",
        ),
        "m.yaml:9: ilc.Q: expected either lowpass or num/den/lead, not several forms at once, "
        "got keys of lowpass and num/den",
    ),
    (
        "edge",
        sub("order: 2}", "order: 2, edge: wrap}"),
        "m.yaml:9: ilc.Q.lowpass.edge: expected one of auto, hold, zero, odd, even, got 'wrap'",
    ),
    (
        "method",
        sub("{inverse_of: model}", "{inverse_of: model, method: lstsq}"),
        "m.yaml:10: ilc.L.method: expected one of auto, exact, zpetc, got 'lstsq'",
    ),
    (
        "exact_nonminphase",
        sub("num: [0, 0.01241]", "num: [0, 1, 2]").replace(
            "{inverse_of: model}", "{inverse_of: model, method: exact}"
        ),
        "m.yaml:10: ilc.L.method: expected auto or zpetc for a model with zeros outside the unit "
        "circle (its exact inverse is unstable), got 'exact'",
    ),
    (
        "off_grid",
        sub("[1, 10]", "[1.05, 10]"),
        "m.yaml:4: reference.waypoints[1][0]: expected a time on the 0.1 s sample grid "
        "(a multiple of sample_time_s), got 1.05",
    ),
    (
        "not_increasing",
        sub("[2, 0]", "[1, 0]"),
        "m.yaml:4: reference.waypoints[2][0]: expected a time > 1 (times strictly increase), got 1",
    ),
    (
        "first_not_zero",
        sub("[[0, 0]", "[[0.5, 0]"),
        "m.yaml:4: reference.waypoints[0][0]: expected 0 (the first waypoint starts the trial), "
        "got 0.5",
    ),
    (
        "too_few_samples",
        sub("[[0, 0], [1, 10], [2, 0]]", "[[0, 0], [0.1, 1]]"),
        "m.yaml:4: reference: expected at least 3 samples (a final time >= 0.2 s), got 2 samples",
    ),
    (
        "reference_empty",
        sub(WP, "  {}\n"),
        "m.yaml:4: reference: expected exactly one of waypoints, sine, csv, got an empty mapping",
    ),
    (
        "sine_above_nyquist",
        sub(WP, "  sine: {amplitude_deg: 20, frequency_hz: 6, duration_s: 4}\n"),
        "m.yaml:4: reference.sine.frequency_hz: expected a frequency 0 < frequency_hz < 5 Hz "
        "(Nyquist), got 6",
    ),
    (
        "sine_duration_off_grid",
        sub(WP, "  sine: {amplitude_deg: 20, frequency_hz: 0.1,\n         duration_s: 4.05}\n"),
        "m.yaml:5: reference.sine.duration_s: expected a time on the 0.1 s sample grid "
        "(a multiple of sample_time_s), got 4.05",
    ),
    (
        "missing_model",
        sub("model:\n  num: [0, 0.01241]\n  den: [0.9829, -1.775, 0.8041]\n", ""),
        "m.yaml:1: model: expected a filter {num, den} (the nominal model P-hat), "
        "got nothing (the key is missing)",
    ),
    (
        "trials_zero",
        sub("trials: 5", "trials: 0"),
        "m.yaml:12: ilc.trials: expected an integer from 1 to 10000, got 0",
    ),
    (
        "trials_huge",
        sub("trials: 5", "trials: 99999999999999999999"),
        "m.yaml:12: ilc.trials: expected an integer from 1 to 10000, got 99999999999999999999",
    ),
    (
        "sigma_negative",
        BASE + "  sigma: -1.0e-5\n",
        "m.yaml:13: ilc.sigma: expected a number > 0, got -1e-05",
    ),
    (
        "convergence",
        BASE + "  convergence: fast\n",
        "m.yaml:13: ilc.convergence: expected one of paper, plateau, averaged, got 'fast'",
    ),
    (
        "transport",
        BASE + "vehicle: {transport: udp}\n",
        "m.yaml:13: vehicle.transport: expected one of upload, stream, got 'udp'",
    ),
    (
        "noise_negative",
        BASE + "sitl: {noise_std_deg: -0.1}\n",
        "m.yaml:13: sitl.noise_std_deg: expected a number >= 0, got -0.1",
    ),
    (
        "safety_growth",
        BASE + "safety: {abort_error_growth: 0.5}\n",
        "m.yaml:13: safety.abort_error_growth: expected a number > 1, got 0.5",
    ),
    (
        "signing_both",
        BASE + "vehicle: {signing_key_file: " + str(KEY_FILE) + ", signing_key_env: KEY}\n",
        "m.yaml:13: vehicle.signing_key_env: expected at most one of signing_key_file, "
        "signing_key_env, got both",
    ),
    (
        "signing_key_short",
        BASE + "vehicle: {signing_key_file: " + str(SHORT_KEY_FILE) + "}\n",
        "m.yaml:13: vehicle.signing_key_file: expected a readable file of 64 hexadecimal "
        f"characters on one line, got '{SHORT_KEY_FILE}' (6 characters, not 64 hexadecimal "
        "digits)",
    ),
    (
        "duplicate_key",
        BASE + "  trials: 6\n",
        "m.yaml:13: ilc.trials: expected each key once, got 'trials' again (first at line 12)",
    ),
    (
        "yaml_syntax",
        sub("trials: 5", "trials: [5"),
        "m.yaml:13: (yaml): expected valid YAML, got a syntax error at column 1: expected ',' or "
        "']', but got '<stream end>' (while parsing a flow sequence at line 12)",
    ),
    (
        "empty_file",
        "# nothing here\n",
        f"m.yaml:1: (top level): expected a mapping of mission keys ({KEYS_TOP}), "
        "got an empty file",
    ),
    (
        "top_is_list",
        "- a\n- b\n",
        f"m.yaml:1: (top level): expected a mapping of mission keys ({KEYS_TOP}), "
        "got a list of 2 items",
    ),
]


@pytest.mark.parametrize(
    ("text", "expected"), [(t, e) for _, t, e in BROKEN], ids=[i for i, _, _ in BROKEN]
)
def test_broken_mission(text, expected):
    assert problems(text) == [expected]


def test_enough_broken_missions():
    assert len(BROKEN) >= 25


def test_all_problems_are_reported_in_file_order():
    text = sub("sample_time_s: 0.1", "sample_time_s: -1").replace("trials: 5", "trials: 0")
    text += "vehicle: {backend: dronekit}\n"
    assert problems(text) == [
        "m.yaml:2: sample_time_s: expected a number > 0, got -1",
        "m.yaml:12: ilc.trials: expected an integer from 1 to 10000, got 0",
        "m.yaml:13: vehicle.backend: expected one of pymavlink, mavsdk, got 'dronekit'",
    ]


def test_error_message_is_one_line_per_problem():
    text = sub("sample_time_s: 0.1", "sample_time_s: -1").replace("trials: 5", "trials: 0")
    with pytest.raises(MissionError) as info:
        parse(text)
    assert str(info.value).splitlines() == info.value.problems
    assert isinstance(info.value, ValueError)


BROKEN_OVERRIDES = [
    (
        "bad_value",
        ["ilc.compensator.design=7"],
        "--set:1: ilc.compensator.design: expected an integer from 1 to 4, got 7",
    ),
    (
        "no_equals",
        ["sitl.seed=2", "ilc.trials"],
        "--set:2: (override): expected dotted.key=value, got 'ilc.trials'",
    ),
    (
        "bad_key",
        ["ilc..trials=3"],
        "--set:1: (override): expected dotted.key=value with keys like ilc.compensator.design, "
        "got 'ilc..trials=3'",
    ),
    (
        "unknown_key",
        ["ilc.bogus=1"],
        f"--set:1: ilc.bogus: expected one of the keys {KEYS_ILC}, got unknown key 'bogus'",
    ),
    (
        "yaml_value",
        ["ilc.trials=[1"],
        "--set:1: ilc.trials: expected a YAML value, got invalid YAML "
        "(expected ',' or ']', but got '<stream end>')",
    ),
    (
        "cutoff",
        ["ilc.Q.lowpass.cutoff_hz=0"],
        "--set:1: ilc.Q.lowpass.cutoff_hz: expected a cutoff 0 < cutoff_hz < 5 Hz (Nyquist), got 0",
    ),
    (
        "nested_value",
        ["reference={sine: {amplitude_deg: 1, frequency_hz: 0.1, duration_s: 0}}"],
        "--set:1: reference.sine.duration_s: expected a number > 0, got 0",
    ),
]


@pytest.mark.parametrize(
    ("overrides", "expected"),
    [(o, e) for _, o, e in BROKEN_OVERRIDES],
    ids=[i for i, _, _ in BROKEN_OVERRIDES],
)
def test_broken_override(overrides, expected):
    assert problems(overrides=overrides) == [expected]


def test_file_problems_come_before_override_problems():
    text = sub("trials: 5", "trials: 0")
    assert problems(text, ["vehicle.transport=tcp"]) == [
        "m.yaml:12: ilc.trials: expected an integer from 1 to 10000, got 0",
        "--set:1: vehicle.transport: expected one of upload, stream, got 'tcp'",
    ]


def test_cannot_read(tmp_path):
    missing = tmp_path / "nope.yaml"
    with pytest.raises(MissionError) as info:
        load_mission(missing)
    assert info.value.problems == [f"{missing}: cannot read: No such file or directory"]


def test_broken_file_names_the_file(tmp_path):
    f = tmp_path / "m.yaml"
    f.write_text(sub("trials: 5", "trials: five"))
    with pytest.raises(MissionError) as info:
        load_mission(f)
    assert info.value.problems == [
        f"{f}:12: ilc.trials: expected an integer from 1 to 10000, got 'five'"
    ]


def test_csv_problems_name_the_csv_line(tmp_path):
    (tmp_path / "m.yaml").write_text(sub(WP, "  csv: ref.csv\n"))
    csv = tmp_path / "ref.csv"
    csv.write_text("time_s,heading_deg\n0,0\n0.1,1\n0.25,2\n0.3,x\n")
    with pytest.raises(MissionError) as info:
        load_mission(tmp_path / "m.yaml")
    assert info.value.problems == [
        f"{csv}:4: reference.csv: expected time 0.2 (row 2 of the 0.1 s grid from 0), got 0.25",
        f"{csv}:5: reference.csv: expected two finite numbers time_s,heading_deg, got '0.3,x'",
    ]
    csv.write_text("t,h\n0,0\n")
    with pytest.raises(MissionError) as info:
        load_mission(tmp_path / "m.yaml")
    assert info.value.problems == [
        f"{csv}:1: reference.csv: expected the header time_s,heading_deg, got 't,h'"
    ]
    csv.unlink()
    with pytest.raises(MissionError) as info:
        load_mission(tmp_path / "m.yaml")
    assert info.value.problems == [
        f"{tmp_path / 'm.yaml'}:4: reference.csv: expected a readable CSV file, "
        f"got {csv}: cannot read: No such file or directory"
    ]


# ----------------------------------------------------------------------------- properties

SAMPLE_TIMES = st.sampled_from([0.01, 0.02, 0.05, 0.1, 0.2, 0.25, 0.5, 1.0])
HEADINGS = st.floats(-720, 720, allow_nan=False, allow_infinity=False)


@st.composite
def waypoint_lists(draw):
    ts = draw(SAMPLE_TIMES)
    steps = draw(st.lists(st.integers(1, 60), min_size=1, max_size=8))
    ks = [0]
    for s in steps:
        ks.append(ks[-1] + s)
    if ks[-1] < 2:
        ks.append(2)
    heads = draw(st.lists(HEADINGS, min_size=len(ks), max_size=len(ks)))
    return ts, ks, heads


@settings(max_examples=60, deadline=None)
@given(waypoint_lists())
def test_waypoints_hit_every_waypoint(case):
    """Waypoints on the grid give N = last_t / Ts + 1 samples and r[k_i] == heading_i exactly."""
    ts, ks, heads = case
    pts = [[k * ts, h] for k, h in zip(ks, heads, strict=True)]
    text = (
        sub("sample_time_s: 0.1", f"sample_time_s: {ts!r}")
        .replace("[[0, 0], [1, 10], [2, 0]]", yaml.safe_dump(pts, default_flow_style=True).strip())
        .replace("cutoff_hz: 0.6", f"cutoff_hz: {0.2 / ts!r}")
        .replace("  trials: 5\n", f"  trials: 5\n  band_hz: {0.5 / ts!r}\n")
    )
    m = parse(text)
    assert m.n_samples == ks[-1] + 1 == round(pts[-1][0] / ts) + 1
    for k, h in zip(ks, heads, strict=True):
        assert m.reference_deg[k] == h
    r = m.reference
    for i in range(len(ks) - 1):
        (k0, h0), (k1, h1) = (ks[i], heads[i]), (ks[i + 1], heads[i + 1])
        lo, hi = min(h0, h1), max(h0, h1)
        seg = r[k0 : k1 + 1]
        assert np.all(seg >= lo - 1e-9 * (1 + abs(lo))) and np.all(seg <= hi + 1e-9 * (1 + abs(hi)))


FILTERS = st.sampled_from(
    [
        {"num": [0, 0.01241], "den": [0.9829, -1.775, 0.8041]},
        {"num": [0, 0.01241], "den": [0.7175, -1.292, 0.587]},
        {"num": [0.2, 0.1], "den": [1, -0.5]},
    ]
)
COMPENSATORS = st.one_of(
    st.just("none"),
    st.builds(lambda d: {"design": d}, st.integers(1, 4)),
    st.builds(
        lambda k, m, n: {"k": k, "m": m, "n": n},
        st.integers(1, 10),
        st.integers(0, 10),
        st.integers(0, 10),
    ),
)
Q_FORMS = st.one_of(
    st.builds(
        lambda fc, o, zp, e: {
            "lowpass": {"cutoff_hz": fc, "order": o, "zero_phase": zp, "edge": e}
        },
        st.floats(0.01, 4.99),
        st.integers(1, 10),
        st.booleans(),
        st.sampled_from(["hold", "zero", "odd", "even"]),
    ),
    st.builds(lambda lead: {"num": [0.25, 0.5, 0.25], "den": [1], "lead": lead}, st.integers(0, 3)),
)
L_FORMS = st.one_of(
    st.builds(
        lambda g, m: {"inverse_of": "model", "gain": g, "method": m},
        st.floats(0.01, 2),
        st.sampled_from(["auto", "exact", "zpetc"]),
    ),
    st.builds(
        lambda lead: {"num": [80.0, -140.0, 65.0], "den": [1], "lead": lead}, st.integers(0, 2)
    ),
)
REFERENCES = st.one_of(
    st.builds(
        lambda a, f, d, o, p: {
            "sine": {
                "amplitude_deg": a,
                "frequency_hz": f,
                "duration_s": d,
                "offset_deg": o,
                "phase_deg": p,
            }
        },
        HEADINGS,
        st.floats(0.01, 4.9),
        st.integers(2, 60).map(lambda k: k / 10),
        HEADINGS,
        HEADINGS,
    ),
    st.builds(
        lambda hs: {"waypoints": [[i, h] for i, h in enumerate(hs)]},
        st.lists(HEADINGS, min_size=2, max_size=6),
    ),
)


@st.composite
def missions(draw):
    doc = {
        "name": draw(
            st.text(min_size=1, max_size=12).filter(
                lambda s: s.strip() and s.isprintable() and "/" not in s and "\\" not in s
            )
        ),
        "sample_time_s": 0.1,
        "reference": draw(REFERENCES),
        "model": draw(FILTERS),
        "ilc": {
            "Q": draw(Q_FORMS),
            "L": draw(L_FORMS),
            "compensator": draw(COMPENSATORS),
            "sigma": draw(st.floats(1e-9, 1)),
            "convergence": draw(st.sampled_from(["paper", "plateau"])),
            "trials": draw(st.integers(1, 100)),
        },
        "vehicle": {
            "connection": draw(st.sampled_from(["sitl", "udpin:0.0.0.0:14550"])),
            "transport": draw(st.sampled_from(["upload", "stream"])),
            "lockstep": draw(st.sampled_from([None, True, False])),
        },
        "sitl": {
            "noise_std_deg": draw(st.floats(0, 1)),
            "noise_frozen": draw(st.booleans()),
            "seed": draw(st.integers(0, 2**31)),
            "initial_heading_deg": draw(st.one_of(st.none(), HEADINGS)),
        },
    }
    if draw(st.booleans()):
        doc["sitl"]["plant"] = draw(FILTERS)
    return doc


# Hypothesis found it: PyYAML's safe_dump writes the name 0E0 unquoted (no float under its
# YAML 1.1 rules), and gcs-ilc, which reads YAML 1.2 floats, takes it for the number 0.0.
NAME_0E0 = {**yaml.safe_load(BASE), "name": "0E0"}


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(missions())
@example(NAME_0E0)
def test_mission_to_yaml_round_trips(doc):
    """parse(mission_to_yaml(parse(doc))) == parse(doc) for any valid mission, written as YAML
    the way gcs-ilc reads it (dump_yaml quotes what its loader would take for a number)."""
    m = parse(dump_yaml(doc))
    text = mission_to_yaml(m)
    again = parse_mission_text(text, "again.yaml")
    assert again == m
    assert mission_to_yaml(again) == text


@pytest.mark.parametrize("text", ["0E0", "1e5", "-2.5E-3", ".inf", "0x1F", "1_000", "null", "yes"])
def test_names_that_look_like_numbers_survive_dump_yaml(text):
    """A name that a YAML 1.2 reader takes for a number or a keyword stays a string through
    dump_yaml (PyYAML's safe_dump leaves 0E0 and 1e5 bare, which gcs-ilc reads as floats)."""
    doc = {**NAME_0E0, "name": text}
    assert parse(dump_yaml(doc)).name == text


def test_an_unquoted_number_as_name_is_bad_input():
    """What a user's editor writes unquoted is read as YAML 1.2 does: name: 0E0 is a number."""
    with pytest.raises(MissionError, match=r"m\.yaml:\d+: name: expected a non-empty .*, got 0\.0"):
        parse(yaml.safe_dump(NAME_0E0))


def test_vehicle_system_id():
    assert parse().vehicle.system_id is None
    assert parse(overrides=["vehicle.system_id=7"]).vehicle.system_id == 7
    for bad in ("0", "256", "x"):
        (line,) = problems(overrides=[f"vehicle.system_id={bad}"])
        want = "--set:1: vehicle.system_id: expected an integer from 1 to 255"
        assert line.startswith(want), line
