"""The ``gcs-ilc onboard-script`` and ``gcs-ilc onboard`` subcommands (kept out of cli.py)."""

from __future__ import annotations

import sys
from pathlib import Path

SCRIPT_NAME = "ilc_player.lua"


def add_parsers(sub) -> None:
    sp = sub.add_parser(
        "onboard-script",
        help="write the ArduPilot Lua player for the SD card's APM/scripts",
        description="Write the ArduPilot Lua heading player (docs/onboard-players.md) into DIR, "
        "to be copied to the SD card's APM/scripts; prints the path written.",
    )
    sp.add_argument(
        "-o", "--output", type=Path, required=True, metavar="DIR", help="folder to write it into"
    )
    sp = sub.add_parser(
        "onboard",
        help="the PX4 companion player: route MAVLink and fly uploaded trials",
        description="On a companion computer wired to a PX4 autopilot: route MAVLink between the "
        "ground station and the autopilot, accept trials uploaded to this component (191) and "
        "fly them as OFFBOARD setpoints on a drift-free schedule (docs/onboard-players.md).",
    )
    sp.add_argument(
        "--autopilot", required=True, metavar="URL", help="pymavlink URL of the autopilot link"
    )
    sp.add_argument("--gcs", required=True, metavar="URL", help="pymavlink URL of the ground link")
    sp.add_argument(
        "--autopilot-timeout-s",
        type=float,
        default=1.0,
        help="autopilot silent this long: the trial stops (default 1.0)",
    )
    sp.add_argument("--quiet", action="store_true", help="no status lines on stderr")
    sp.add_argument(
        "--rt-priority",
        type=int,
        default=10,
        metavar="N",
        help="run the player at SCHED_FIFO priority N (1-99; needs root or CAP_SYS_NICE; 0: "
        "normal scheduling). Default 10: a busy computer then cannot delay a setpoint",
    )
    sp.add_argument(
        "--gcs-loss",
        type=float,
        default=0.0,
        metavar="P",
        help="test fault: lose each ground-link frame, either way, with probability P",
    )
    sp.add_argument(
        "--gcs-outage",
        default=None,
        metavar="START_S,DURATION_S",
        help="test fault: lose the ground link for DURATION_S seconds, START_S after the first "
        "trial started",
    )


def script_text() -> str:
    from importlib.resources import files  # here, not at import: --help does not need it

    return (files("gcs_ilc.onboard") / SCRIPT_NAME).read_text()


def cmd_onboard_script(args) -> int:
    out = args.output
    if out.exists() and not out.is_dir():
        print(f"{out}: output: expected a folder, got a file", file=sys.stderr)
        return 2
    out.mkdir(parents=True, exist_ok=True)
    target = out / SCRIPT_NAME
    target.write_text(script_text())
    print(f"wrote {target}: copy it to the SD card's APM/scripts/ (SCR_ENABLE=1, then reboot)")
    return 0


def cmd_onboard(args) -> int:
    from gcs_ilc.onboard.companion import run_companion

    outage = None
    if args.gcs_outage is not None:
        try:
            outage = tuple(float(x) for x in args.gcs_outage.split(","))
            if len(outage) != 2 or min(outage) < 0:
                raise ValueError
        except ValueError:
            print(
                f"gcs-ilc onboard: --gcs-outage: expected START_S,DURATION_S (two numbers >= 0),"
                f" got {args.gcs_outage!r}",
                file=sys.stderr,
            )
            return 2
    if not 0 <= args.rt_priority <= 99:
        print(
            f"gcs-ilc onboard: --rt-priority: expected 0..99, got {args.rt_priority}",
            file=sys.stderr,
        )
        return 2
    if not 0.0 <= args.gcs_loss < 1.0:
        print(
            f"gcs-ilc onboard: --gcs-loss: expected a probability in [0, 1), got {args.gcs_loss}",
            file=sys.stderr,
        )
        return 2
    return run_companion(
        args.autopilot,
        args.gcs,
        autopilot_timeout_s=args.autopilot_timeout_s,
        quiet=args.quiet,
        gcs_loss=args.gcs_loss,
        gcs_outage=outage,
        rt_priority=args.rt_priority,
    )


COMMANDS = {"onboard-script": cmd_onboard_script, "onboard": cmd_onboard}
