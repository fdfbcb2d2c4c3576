"""Regenerate docs/defaults.md: every mission key, whether it is required, its built-in default.

    python docs/make_defaults.py          # rewrite docs/defaults.md
    python docs/make_defaults.py --check  # exit 1 when docs/defaults.md is out of date

The defaults are not copied by hand: a mission holding only the required keys is validated by
gcs_ilc.mission and the resolved mission is read back, so the table shows what the validator
really fills in. A key without a line in DESCRIPTIONS below shows up as "(not described)" and the
test of this file fails until it is described.
"""

from __future__ import annotations

import sys
from pathlib import Path

import yaml

from gcs_ilc.mission import mission_to_yaml, parse_mission_text

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "docs" / "defaults.md"

# The smallest valid mission: only what has no default. Each value here is a required key.
MINIMAL = """\
name: minimal
sample_time_s: 0.1
reference: {waypoints: [[0, 0], [1, 10]]}
model: {num: [0, 0.01241], den: [0.9829, -1.775, 0.8041]}
ilc:
  Q: {lowpass: {cutoff_hz: 0.6, order: 2}}
  L: {inverse_of: model}
  compensator: {design: 2}
"""

REQUIRED = {
    "name": "free text, one printable line without / or \\; names the run folder",
    "sample_time_s": "Ts (s): one command and one heading sample per Ts",
    "reference": "the heading trajectory: waypoints, sine or csv (see missions/default.yaml)",
    "model": "nominal closed-loop model P-hat {num, den} in powers of z^-1",
    "ilc.Q": "Q filter: {lowpass: {cutoff_hz, order}} or {num, den, lead}",
    "ilc.L": "learning filter: {inverse_of: model} or {num, den, lead}",
    "ilc.compensator": "Δ of eq. (12): {design: 1..4}, {k, m, n} or none",
}

DESCRIPTIONS = {
    "ilc.Q.lowpass.zero_phase": "run the low-pass forward and backward (no phase lag)",
    "ilc.Q.lowpass.edge": (
        "how the zero-phase pass treats the trial's ends: auto|hold|zero|odd|even (auto: hold, "
        "or with noise_robust the least noise gain; a written rule wins over noise_robust)"
    ),
    "ilc.L.gain": "gain on the inverse of the model",
    "ilc.L.method": "inverse: auto | exact | zpetc (auto: exact when minimum-phase)",
    "ilc.sigma": "convergence threshold σ of eq. (6)",
    "ilc.convergence": "paper = eq. (6) as written; plateau = the noise-robust rule (README)",
    "ilc.plateau_tolerance": "plateau rule: relative change of ||e_j|| counted as flat",
    "ilc.plateau_trials": "plateau rule: that many flat trials in a row",
    "ilc.trials": "valid trials learned from (1 to 10000; --trials overrides)",
    "ilc.guard": (
        "judge the first trial under a new Δ term (shrink or withdraw it when worse) and "
        "withdraw a term whose converged error is not below the last one"
    ),
    "ilc.band_hz": "band of interest of the checks (5), (9), (17), Hz",
    "ilc.noise_robust": (
        "learning for fresh measurement noise: e[0] not learned from, Q's edge rule by noise "
        "gain (edge: auto), Δ from averaged trials, the averaged convergence rule"
    ),
    "ilc.average_trials": "with noise_robust: a Δ term is built from the mean of this many trials",
    "vehicle.connection": "sitl (start the embedded sitl-mock) or a connection URL",
    "vehicle.backend": "pymavlink | mavsdk (mavsdk needs the gcs-ilc[mavsdk] extra)",
    "vehicle.transport": "upload (onboard playback) | stream (setpoints from the ground)",
    "vehicle.player": "who plays an upload: auto (from the autopilot: ArduPilot the Lua player, "
    "PX4 the companion, sitl-mock's ideal vehicle its built-in one) | lua | companion | none",
    "vehicle.signing_key_file": "MAVLink 2 signing key file (64 hex characters); none: unsigned",
    "vehicle.signing_key_env": "or an environment variable holding the key",
    "vehicle.rest_tolerance_deg": "at rest when the heading changes by less than this per sample",
    "vehicle.rest_samples": "... for this many consecutive samples (200 = 20 s at 10 Hz)",
    "vehicle.rest_timeout_s": "give up resting after this long (s; lockstep: of vehicle time)",
    "vehicle.connect_timeout_s": "wait this long for the vehicle's first answer (s)",
    "vehicle.link_timeout_s": (
        "vehicle silence ridden through (commands retried, a spoiled trial flown again) "
        "before gcs-ilc stops (s)"
    ),
    "vehicle.trial_retries": "an invalid trial is flown again at most this many times",
    "vehicle.lockstep": "the vehicle's clock is stepped by the ground (null: measured from the"
    " vehicle at connect; the embedded sitl-mock is)",
    "vehicle.start": "a real autopilot: airborne (refuse unless armed, in the air, holding) or"
    " takeoff",
    "vehicle.takeoff_altitude_m": "takeoff altitude above the ground (m); required with"
    " start: takeoff",
    "vehicle.land_at_end": "land after a completed campaign (false: leave it holding)",
    "vehicle.gcs_system_id": "our MAVLink system id, 1-255 (null: the backend's, pymavlink 255,"
    " MAVSDK 245); gcs-ilc refuses to start when another ground station uses our ids",
    "vehicle.gcs_component_id": "our MAVLink component id, 1-255 (null: 190, both backends)",
    "vehicle.system_id": "the vehicle's MAVLink system id, 1-255: only its messages are taken"
    " (null: the one autopilot on the link; gcs-ilc refuses to start when it hears autopilots of"
    " several systems at connect)",
    "sitl.plant": "true closed-loop dynamics of the simulated vehicle (null: the model)",
    "sitl.noise_std_deg": "measurement noise on the reported heading (std, deg)",
    "sitl.noise_frozen": "true: the same noise realisation every trial",
    "sitl.seed": "noise seed",
    "sitl.initial_heading_deg": "the embedded sitl-mock's heading at boot (null: the reference's"
    " first heading)",
    "sitl.autopilot": "the embedded sitl-mock's personality: ideal | px4 | ardupilot",
    "sitl.yaw_rate_limit_deg_s": "px4/ardupilot mock: yaw rate limit on top of P(z), 0 off"
    " (null: the firmware's default; simulate does not model it)",
    "safety.max_command_deviation_deg": "bound on |u - r| of every command sent (deg)",
    "safety.max_learning_signal_deg": "bound on |s_j| (deg)",
    "safety.max_learning_rate_deg_s": "bound on |s_j[t] - s_j[t-1]| / Ts (deg/s)",
    "safety.abort_error_growth": "stop when ||e_j|| exceeds this times the best so far",
    "safety.abort_on_mode_change": "stop when the vehicle leaves the commanded mode (always true)",
}


def _leaves(doc, prefix=""):
    for key, value in doc.items():
        dotted = f"{prefix}{key}"
        if isinstance(value, dict) and value and not {"num", "den"} <= set(value):
            yield from _leaves(value, dotted + ".")
        else:
            yield dotted, value


def _cell(value) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k}: {_cell(v)}" for k, v in value.items()) + "}"
    if isinstance(value, list):
        return "[" + ", ".join(_cell(v) for v in value) + "]"
    return str(value)


def _escape(text: str) -> str:
    return text.replace("|", "\\|")


def render() -> str:
    resolved = yaml.safe_load(mission_to_yaml(parse_mission_text(MINIMAL, source="minimal")))
    given = yaml.safe_load(MINIMAL)
    lines = [
        "# Mission keys and their built-in defaults",
        "",
        "Generated by `python docs/make_defaults.py` from the mission validator itself (a mission",
        "holding only the required keys, validated and read back); a test fails when this file",
        "is out of date. `missions/default.yaml` explains each key in context.",
        "",
        "## Required keys",
        "",
        "| key | what |",
        "|---|---|",
    ]
    lines += [f"| `{k}` | {_escape(v)} |" for k, v in REQUIRED.items()]
    lines += [
        "",
        "## Keys with a default",
        "",
        "| key | default | what |",
        "|---|---|---|",
    ]
    for dotted, value in _leaves(resolved):
        top = dotted.split(".")[0]
        if any(dotted == r or dotted.startswith(r + ".") for r in REQUIRED) and (
            dotted not in DESCRIPTIONS
        ):
            continue  # part of a required value (given in MINIMAL, not a default)
        if top in given and not isinstance(given[top], dict):
            continue
        if dotted == "sitl.plant":
            value = None  # resolved to the model; the default is "the model"
        text = DESCRIPTIONS.get(dotted, "(not described)")
        lines.append(f"| `{dotted}` | `{_cell(value)}` | {_escape(text)} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    text = render()
    if "--check" in argv:
        if not OUT.exists() or OUT.read_text() != text:
            print(f"{OUT} is out of date: run python docs/make_defaults.py", file=sys.stderr)
            return 1
        return 0
    OUT.write_text(text)
    print(OUT)
    return 0


if __name__ == "__main__":
    sys.exit(main())
