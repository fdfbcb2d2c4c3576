"""``sitl-mock``: a MAVLink vehicle whose closed-loop heading follows P(z).

See docs/sitl-mock.md."""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import sys

from .config import ConfigError, MockConfig, load_mission, read_signing_key
from .dynamics import Plant, PlantError


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # exit status 2, one line, no traceback
        self.print_usage(sys.stderr)
        print(f"sitl-mock: {message}", file=sys.stderr)
        raise SystemExit(2)


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("gcs-ilc")  # sitl-mock ships in the gcs-ilc distribution
    except PackageNotFoundError:
        return "unknown"


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(
        prog="sitl-mock",
        description="A MAVLink vehicle (PX4-style) whose closed-loop "
        "heading follows a discrete transfer function P(z).",
    )
    p.add_argument(
        "--version", action="version", version=f"sitl-mock {_version()}", help="print the version"
    )
    p.add_argument(
        "--connect",
        metavar="URL",
        help="pymavlink-style URL: udpin:HOST:PORT (listen, answer the last sender; "
        "default udpin:127.0.0.1:14540), udpout:HOST:PORT, tcp:HOST:PORT, "
        "tcpin:HOST:PORT",
    )
    p.add_argument(
        "--port",
        type=int,
        metavar="N",
        help="shorthand for --connect udpin:127.0.0.1:N; 0 picks a free port "
        "(printed on the ready line)",
    )
    p.add_argument(
        "--mission",
        metavar="MISSION.yaml",
        help="take sample_time_s, r[0] and the sitl: section from this mission",
    )
    p.add_argument(
        "--plant",
        metavar="NUM;DEN",
        help="P(z) as coefficients of powers of z^-1, e.g. '0,0.01241;0.9829,-1.775,"
        "0.8041' (overrides the mission's sitl.plant)",
    )
    p.add_argument("--sample-time-s", type=float, metavar="S", help="plant sample time")
    p.add_argument(
        "--initial-heading-deg",
        type=float,
        metavar="DEG",
        help="h0, the heading at rest at boot (default: the mission's r[0], else 0)",
    )
    p.add_argument(
        "--autopilot",
        choices=("px4", "ardupilot", "ideal"),
        help="personality (docs/autopilots.md): px4 or ardupilot behave on the wire as that "
        "firmware does; ideal (default) is the original mock, not a real autopilot "
        "(default: the mission's sitl.autopilot, else ideal)",
    )
    p.add_argument(
        "--yaw-rate-limit-deg-s",
        type=float,
        metavar="DEG_S",
        help="px4/ardupilot: yaw rate limit on top of P(z), 0 = off (default: the mission's "
        "sitl.yaw_rate_limit_deg_s, else the firmware's MC_YAWRATE_MAX / ATC_SLEW_YAW)",
    )
    p.add_argument(
        "--step-ms",
        type=float,
        metavar="MS",
        help="px4/ardupilot with --lockstep: vehicle time per stepping message "
        "(default: sample_time_s)",
    )
    p.add_argument(
        "--lua-script",
        metavar="FILE",
        help="ardupilot: run this Lua script against the scripting-API emulation "
        "(sitl_mock/ap_scripting.py; docs/onboard-players.md)",
    )
    clock = p.add_mutually_exclusive_group()
    clock.add_argument(
        "--lockstep",
        action="store_true",
        help="advance the plant one step per SET_POSITION_TARGET_LOCAL_NED and run "
        "mission playback back to back",
    )
    clock.add_argument(
        "--speedup",
        type=float,
        metavar="S",
        default=1.0,
        help="real time S times faster (default 1)",
    )
    p.add_argument(
        "--playback-rate-hz",
        type=float,
        metavar="HZ",
        default=1000.0,
        help="lockstep playback: at most this many steps per wall second "
        "(0: unpaced; default 1000)",
    )
    p.add_argument(
        "--heading-e7",
        action="store_true",
        help="also send, at every step, NAMED_VALUE_INT 'hdg_e7' = the reported "
        "heading wrapped to (-180, 180] in 1e-7 deg (ATTITUDE.yaw is float32)",
    )
    p.add_argument(
        "--noise-std",
        type=float,
        metavar="DEG",
        help="measurement noise std on the reported heading (default: mission's "
        "sitl.noise_std_deg, else 0)",
    )
    p.add_argument(
        "--noise-frozen",
        action="store_true",
        default=None,
        help="same noise realisation per playback sample index in every playback",
    )
    p.add_argument(
        "--seed",
        type=int,
        metavar="N",
        help="seed for noise and --loss (default: mission's sitl.seed, else 1)",
    )
    p.add_argument(
        "--loss",
        type=float,
        default=0.0,
        metavar="P",
        help="drop each packet in each direction with probability P",
    )
    p.add_argument(
        "--latency-ms", type=float, default=0.0, metavar="MS", help="delay every outgoing packet"
    )
    p.add_argument(
        "--jitter-ms",
        type=float,
        default=0.0,
        metavar="MS",
        help="with --latency-ms: each outgoing packet waits latency + uniform(0, MS), "
        "in order (a radio link does not reorder)",
    )
    p.add_argument(
        "--reboot-at-s",
        type=float,
        metavar="T",
        help="reboot once when the vehicle clock reaches T: silent for --reboot-s, then a "
        "fresh vehicle (disarmed, AUTO.LOITER, no mission, time_boot_ms from 0)",
    )
    p.add_argument(
        "--reboot-s", type=float, default=2.0, metavar="S", help="reboot duration (default 2)"
    )
    p.add_argument(
        "--outage",
        metavar="START_S,DURATION_S",
        help="drop everything both ways for DURATION_S seconds (--outage-clock) once the "
        "vehicle clock reaches START_S",
    )
    p.add_argument(
        "--outage-clock",
        choices=("wall", "vehicle"),
        default="wall",
        help="what --outage's DURATION_S counts. wall (default): wall seconds; in lockstep the "
        "vehicle clock stands still meanwhile (the ground's steps are lost). vehicle: in "
        "lockstep the vehicle flies on without the ground, stepped by the mock once per step "
        "of wall time, until its clock has moved DURATION_S (in real time the same as wall)",
    )
    p.add_argument(
        "--takeover-at-s",
        type=float,
        metavar="T",
        help="switch to POSCTL when the vehicle clock reaches T, as if a pilot took over",
    )
    p.add_argument(
        "--offboard-timeout-s",
        type=float,
        default=1.0,
        metavar="S",
        help="OFFBOARD falls back to AUTO.LOITER after S seconds without a setpoint: "
        "wall seconds in real time, vehicle seconds in lockstep (default 1.0)",
    )
    p.add_argument(
        "--mission-timeout-s",
        type=float,
        default=0.5,
        metavar="S",
        help="vehicle side of a mission upload: re-request an item after S seconds "
        "(default 0.5), give up after --mission-retries",
    )
    p.add_argument("--mission-retries", type=int, default=5, metavar="N", help="default 5")
    p.add_argument(
        "--signing-key-file",
        metavar="F",
        help="MAVLink 2 signing: 64 hex characters; sign everything, refuse unsigned, "
        "forged and replayed packets",
    )
    p.add_argument(
        "--allow-unsigned-heartbeat",
        action="store_true",
        help="with a signing key, accept unsigned HEARTBEAT",
    )
    p.add_argument("--system-id", type=int, default=1, metavar="ID", help="default 1")
    p.add_argument("--stats-file", metavar="PATH", help="write the counters as JSON on exit")
    p.add_argument(
        "--rt-priority",
        type=int,
        default=0,
        metavar="N",
        help="run at SCHED_FIFO priority N (1-99, needs root or CAP_SYS_NICE), as PX4's POSIX "
        "build runs its tasks (px4_platform_common/tasks.h SCHED_DEFAULT); default 0: normal "
        "scheduling",
    )
    p.add_argument(
        "--trace-file",
        metavar="PATH",
        help="CSV of every plant step in full double precision: time_boot_ms,"
        "playback_index,target_deg,heading_deg,reported_deg",
    )
    p.add_argument(
        "--trace-drops",
        action="store_true",
        help="with --trace-file (px4): also a row for every SET_POSITION_TARGET_LOCAL_NED the "
        "vehicle drops: time_boot_ms,-3,yaw_deg (nan: none),arrival_ms,reason (1 not in "
        "OFFBOARD, 2 coordinate frame unsupported, 3 force unsupported, 4 invalid), and one for "
        "every mode change: time_boot_ms,-4,new custom_mode,time ms,old custom_mode",
    )
    return p


def _positive(value: float | None, name: str, allow_zero: bool = False) -> None:
    if value is None:
        return
    if not math.isfinite(value) or value < 0 or (value == 0 and not allow_zero):
        raise ConfigError(
            f"{name}: expected a finite number {'>=' if allow_zero else '>'} 0, found {value}"
        )


def config_from_args(args: argparse.Namespace) -> MockConfig:
    """Command line (+ mission file) -> MockConfig; raises ConfigError on bad input."""
    cfg = MockConfig()
    changes: dict = {}
    if args.mission:
        m = load_mission(args.mission)
        changes.update(
            sample_time_s=m.sample_time_s,
            initial_heading_deg=m.first_heading_deg,
            plant=m.plant,
            noise_std_deg=m.noise_std_deg,
            noise_frozen=m.noise_frozen,
            seed=m.seed,
        )
        if m.autopilot is not None:
            changes["autopilot"] = m.autopilot
        if m.yaw_rate_limit_deg_s is not None:
            changes["yaw_rate_limit_deg_s"] = m.yaw_rate_limit_deg_s
    if args.connect and args.port is not None:
        raise ConfigError("--connect and --port: expected one of them, found both")
    if args.port is not None:
        if not 0 <= args.port <= 65535:
            raise ConfigError(f"--port: expected 0..65535, found {args.port}")
        changes["connect"] = f"udpin:127.0.0.1:{args.port}"
    elif args.connect:
        changes["connect"] = args.connect
    if args.plant:
        try:
            changes["plant"] = Plant.parse(args.plant)
        except PlantError as exc:
            text = str(exc)
            raise ConfigError(text if text.startswith("--plant") else f"--plant: {text}") from None
    _positive(args.sample_time_s, "--sample-time-s")
    _positive(args.speedup, "--speedup")
    _positive(args.noise_std, "--noise-std", allow_zero=True)
    _positive(args.latency_ms, "--latency-ms", allow_zero=True)
    _positive(args.offboard_timeout_s, "--offboard-timeout-s")
    _positive(args.playback_rate_hz, "--playback-rate-hz", allow_zero=True)
    _positive(args.mission_timeout_s, "--mission-timeout-s")
    if args.mission_retries < 0:
        raise ConfigError(f"--mission-retries: expected >= 0, found {args.mission_retries}")
    _positive(args.yaw_rate_limit_deg_s, "--yaw-rate-limit-deg-s", allow_zero=True)
    _positive(args.step_ms, "--step-ms")
    if args.autopilot is not None:
        changes["autopilot"] = args.autopilot
    if args.yaw_rate_limit_deg_s is not None:
        changes["yaw_rate_limit_deg_s"] = args.yaw_rate_limit_deg_s
    if args.step_ms is not None:
        changes["step_ms"] = args.step_ms
    if args.lua_script is not None:
        if not os.path.isfile(args.lua_script):
            raise ConfigError(f"--lua-script: expected a Lua file, found {args.lua_script!r}")
        if changes.get("autopilot", cfg.autopilot) != "ardupilot":
            raise ConfigError("--lua-script: expected with --autopilot ardupilot")
        changes["lua_script"] = args.lua_script
    if not (0.0 <= args.loss < 1.0):
        raise ConfigError(f"--loss: expected a probability in [0, 1), found {args.loss}")
    for name, value in (
        ("sample_time_s", args.sample_time_s),
        ("initial_heading_deg", args.initial_heading_deg),
        ("noise_std_deg", args.noise_std),
        ("noise_frozen", args.noise_frozen),
        ("seed", args.seed),
    ):
        if value is not None:
            changes[name] = value
    if args.initial_heading_deg is not None and not math.isfinite(args.initial_heading_deg):
        raise ConfigError(
            f"--initial-heading-deg: expected a finite number, found {args.initial_heading_deg}"
        )
    if args.outage:
        try:
            start, dur = (float(x) for x in args.outage.split(","))
        except ValueError:
            raise ConfigError(
                f"--outage: expected START_S,DURATION_S, found {args.outage!r}"
            ) from None
        _positive(start, "--outage START_S", allow_zero=True)
        _positive(dur, "--outage DURATION_S")
        changes["outage"] = (start, dur)
        changes["outage_clock"] = args.outage_clock
    elif args.outage_clock != "wall":
        raise ConfigError("--outage-clock: expected with --outage")
    if args.takeover_at_s is not None:
        _positive(args.takeover_at_s, "--takeover-at-s", allow_zero=True)
        changes["takeover_at_s"] = args.takeover_at_s
    _positive(args.jitter_ms, "--jitter-ms", allow_zero=True)
    _positive(args.reboot_s, "--reboot-s", allow_zero=True)
    if args.reboot_at_s is not None:
        _positive(args.reboot_at_s, "--reboot-at-s", allow_zero=True)
        changes["reboot_at_s"] = args.reboot_at_s
    changes.update(jitter_ms=args.jitter_ms, reboot_s=args.reboot_s)
    if args.signing_key_file:
        changes["signing_key"] = read_signing_key(args.signing_key_file)
    if not 1 <= args.system_id <= 255:
        raise ConfigError(f"--system-id: expected 1..255, found {args.system_id}")
    changes.update(
        lockstep=args.lockstep,
        speedup=args.speedup,
        loss=args.loss,
        latency_ms=args.latency_ms,
        offboard_timeout_s=args.offboard_timeout_s,
        allow_unsigned_heartbeat=args.allow_unsigned_heartbeat,
        system_id=args.system_id,
        stats_file=args.stats_file,
        playback_rate_hz=args.playback_rate_hz,
        heading_e7=args.heading_e7,
        mission_timeout_s=args.mission_timeout_s,
        mission_retries=args.mission_retries,
    )
    return dataclasses.replace(cfg, **changes)


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        cfg = config_from_args(args)
        from .server import Server  # after validation: keeps `--help` and bad input fast

        server = Server(cfg)
    except ConfigError as exc:
        print(f"sitl-mock: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # anything else the transport could not open
        print(f"sitl-mock: {cfg.connect}: cannot open it ({exc.strerror or exc})", file=sys.stderr)
        return 2
    server.install_signal_handlers()
    if args.rt_priority > 0:  # a real autopilot's loop is not delayed by a busy computer
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(min(args.rt_priority, 99)))
        except (OSError, AttributeError) as exc:
            print(f"sitl-mock: --rt-priority: normal scheduling ({exc})", file=sys.stderr)
    server.announce()
    trace = open(args.trace_file, "w") if args.trace_file else None  # noqa: SIM115
    server.trace_drops = bool(args.trace_drops)
    try:
        server.run(trace)
    finally:
        if trace is not None:
            trace.close()
        server.write_stats()
        server.transport.close()
    if argv is None:  # the program itself (sitl-mock, python -m sitl_mock), stopped cleanly
        _exit_without_teardown(0)
    return 0


def _exit_without_teardown(code: int) -> None:
    """End the process now, its work done: the trace and stats files closed, the socket
    closed, the atexit functions run and stdout and stderr flushed here, but not the
    interpreter's teardown (freeing every module: 40-60 ms of numpy and pymavlink here, which
    ``gcs-ilc fly`` waited for at its end). ``python -X dev`` keeps the full teardown."""
    if sys.flags.dev_mode:
        sys.exit(code)
    import atexit

    atexit._run_exitfuncs()  # first: what they print is flushed below
    for stream in (sys.stdout, sys.stderr):
        try:
            if stream is not None:
                stream.flush()
        except (OSError, ValueError):
            pass
    os._exit(code)


if __name__ == "__main__":
    sys.exit(main())
