"""``gcs-ilc``: thin argparse over the library. ``main(argv) -> exit code``.

Exit status: 0 done; 1 the campaign stopped early or a check failed; 2 bad input.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from gcs_ilc.errors import GcsIlcError, LinkError, MissionError, RunFolderError, SafetyAbort

EXIT_OK, EXIT_STOPPED, EXIT_BAD_INPUT = 0, 1, 2


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {value}")
    return value


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # argparse's own exit code 2 is right; keep its one-line form
        self.print_usage(sys.stderr)
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: error: {message}\n")


def _parser() -> argparse.ArgumentParser:
    p = _Parser(prog="gcs-ilc", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    def mission_args(sp):
        sp.add_argument("mission", type=Path, help="mission YAML")
        sp.add_argument(
            "--set",
            dest="overrides",
            action="append",
            default=[],
            metavar="dotted.key=value",
            help="override one mission value (repeatable)",
        )

    sp = sub.add_parser(
        "simulate", help="the campaign against the mission's sitl.plant, no MAVLink"
    )
    mission_args(sp)
    sp.add_argument("--out", type=Path, help="run folder (default: runs/STAMP-NAME)")
    sp.add_argument(
        "--trials", type=_positive_int, help="valid trials to learn from (default: ilc.trials)"
    )
    sp.add_argument("--quiet", action="store_true", help="no per-trial lines")

    sp = sub.add_parser("fly", help="the campaign over MAVLink")
    mission_args(sp)
    sp.add_argument("--connect", help="vehicle URL (default: the mission's vehicle.connection)")
    sp.add_argument("--backend", choices=("pymavlink", "mavsdk"))
    sp.add_argument("--out", type=Path)
    sp.add_argument("--trials", type=_positive_int)
    sp.add_argument("--quiet", action="store_true")

    sp = sub.add_parser("check", help="design checks (5), (9), (17) and the finite-trial truth")
    mission_args(sp)
    sp.add_argument("--plot", type=Path, metavar="DIR", help="write Bode plots (Figs. 2 and 7)")

    sp = sub.add_parser("resume", help="continue an interrupted campaign")
    sp.add_argument("run_dir", type=Path)
    sp.add_argument("--connect")
    sp.add_argument("--quiet", action="store_true")

    sp = sub.add_parser("export", help="write a campaign as csv, mat or json")
    sp.add_argument("run_dir", type=Path)
    sp.add_argument("--format", required=True, choices=("csv", "mat", "json"))
    sp.add_argument("-o", "--output", type=Path)

    sp = sub.add_parser("plot", help="PNG figures of one or several runs")
    sp.add_argument("run_dirs", type=Path, nargs="+")
    sp.add_argument(
        "-o",
        "--output",
        type=Path,
        help="output folder (default: ./plots); each run's figures go to OUT/<run folder name>/,"
        " several runs also get OUT/error-norms-overlay.png; never inside a run folder",
    )

    sp = sub.add_parser("report", help="one self-contained HTML report of a run")
    sp.add_argument("run_dir", type=Path)
    sp.add_argument(
        "-o",
        "--output",
        type=Path,
        help="HTML file (default: RUN_DIR.report.html beside the run folder)",
    )

    from gcs_ilc.onboard.commands import add_parsers as add_onboard_parsers

    add_onboard_parsers(sub)
    return p


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    try:
        return _COMMANDS[args.command](args)
    except MissionError as exc:
        for line in exc.problems:
            print(line, file=sys.stderr)
        return EXIT_BAD_INPUT
    except RunFolderError as exc:
        print(f"gcs-ilc: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except GcsIlcError as exc:
        print(f"gcs-ilc: {exc}", file=sys.stderr)
        return EXIT_STOPPED
    except KeyboardInterrupt:  # before a campaign started (inside one, _campaign handles it)
        print("gcs-ilc: interrupted", file=sys.stderr)
        return EXIT_STOPPED


# --- commands -----------------------------------------------------------------------------
def _load(args):
    from gcs_ilc.mission import load_mission

    return load_mission(args.mission, args.overrides)


def _trial_printer(quiet: bool):
    previous = {}

    def show(res):
        if quiet:
            return
        change = ""
        last = previous.get("norm")
        if res.valid and last:
            change = f"{100.0 * (res.error_norm - last) / last:+8.2f}%"
        if res.valid:
            previous["norm"] = res.error_norm
        flags = []
        if res.converged:
            flags.append("converged")
        if res.law_updated:
            flags.append("law updated")
        if not res.valid:
            flags.append(f"INVALID: {res.reason}")
        flags.extend(res.notes)
        norm = "nan" if not math.isfinite(res.error_norm) else f"{res.error_norm:.6g}"
        print(
            f"trial {res.trial:3d}  j={res.iteration:<3d} {'valid' if res.valid else 'invalid':7s}"
            f" |e|={norm:>11s} {change:>9s}  terms={res.law_terms}  {'; '.join(flags)}",
            flush=True,
        )

    return show


def _progress_printer(quiet: bool):
    if quiet or not sys.stderr.isatty():
        return None

    def show(trial, done, total):
        print(
            f"\r  trial {trial}: {done}/{total} samples",
            end="" if done < total else "\r",
            file=sys.stderr,
            flush=True,
        )

    return show


def _summary(run, outcome_text: str) -> None:
    print(
        f"{outcome_text}\nrun folder: {run.path}\n"
        f"  export: gcs-ilc export {run.path} --format csv\n"
        f"  plot:   gcs-ilc plot {run.path}\n"
        f"  report: gcs-ilc report {run.path}"
    )


def _campaign(run, link, quiet: bool, trials=None) -> int:
    from gcs_ilc.campaign import run_campaign
    from gcs_ilc.laws import build_design, learning_law

    design = build_design(run.mission)
    law = learning_law(run.mission, design)
    try:
        outcome = run_campaign(
            run,
            link,
            law,
            trials=trials,
            on_trial=_trial_printer(quiet),
            on_progress=_progress_printer(quiet),
        )
    except KeyboardInterrupt:
        link.hold()
        run.set_status("interrupted")
        _summary(run, "interrupted: the vehicle was sent to hold; `gcs-ilc resume` continues")
        return EXIT_STOPPED
    except (SafetyAbort, LinkError) as exc:
        link.hold()
        run.set_status(f"stopped: {exc}")
        print(f"gcs-ilc: stopped: {exc}", file=sys.stderr)
        _summary(run, "stopped early; every trial flown is in the run folder")
        return EXIT_STOPPED
    except BaseException as exc:  # a bug: keep the vehicle safe and say so in the run folder
        link.hold()
        run.set_status(f"crashed: {type(exc).__name__}: {exc}")
        raise
    norms = outcome.state.norms
    _summary(
        run,
        f"done: {len(norms)} trials learned from, final |e| = {norms[-1]:.6g}"
        f" ({outcome.state.n_terms} compensation terms, {design.label})",
    )
    return EXIT_OK


def _simulated_link(mission, first_trial: int = 0):
    from gcs_ilc.laws import build_design
    from gcs_ilc.link.simulated import SimulatedVehicle

    return SimulatedVehicle.for_mission(mission, build_design(mission).plant, first_trial)


def cmd_simulate(args) -> int:
    from gcs_ilc.laws import build_design
    from gcs_ilc.runs import RunFolder

    mission = _load(args)
    build_design(mission)  # design problems are bad input: report before creating a folder
    path = args.out or RunFolder.default_path(mission)
    run = RunFolder.create(
        path,
        mission,
        {
            "command": "simulate",
            "name": mission.name,
            "mission_source": str(args.mission),
            "overrides": list(args.overrides),
        },
    )
    return _campaign(run, _simulated_link(mission), args.quiet, args.trials)


def cmd_fly(args) -> int:
    from gcs_ilc.flight import fly

    return fly(args)


def cmd_resume(args) -> int:
    from gcs_ilc.runs import RunFolder

    run = RunFolder.open(args.run_dir)
    if run.meta.get("status") == "done":
        print(f"gcs-ilc: {run.path}: campaign already done", file=sys.stderr)
        return EXIT_OK
    trials = run.meta.get("target_trials")
    if run.meta.get("command") == "simulate":
        link = _simulated_link(run.mission, first_trial=run.committed_trials())
        return _campaign(run, link, args.quiet, trials)
    from gcs_ilc.flight import fly_run

    return fly_run(run, connect=args.connect, quiet=args.quiet, trials=trials)


def _cannot_write(exc: OSError) -> int:
    print(
        f"gcs-ilc: -o: expected a writable path, got {exc.filename}: {exc.strerror}",
        file=sys.stderr,
    )
    return EXIT_BAD_INPUT


def cmd_export(args) -> int:
    from gcs_ilc.runs import RunFolder, export_run

    run = RunFolder.open(args.run_dir)
    try:
        paths = export_run(run, args.format, args.output)
    except OSError as exc:
        return _cannot_write(exc)
    for p in paths:
        print(p)
    return EXIT_OK


def cmd_check(args) -> int:
    from gcs_ilc.checks import format_report, run_checks

    mission = _load(args)
    report = run_checks(mission)
    print(format_report(report))
    if args.plot:
        from gcs_ilc.plots import design_bode_plots

        for p in design_bode_plots(mission, args.plot):
            print(f"wrote {p}")
    return EXIT_OK if report.ok else EXIT_STOPPED


def cmd_plot(args) -> int:
    from gcs_ilc.plots import plot_runs

    try:
        paths = plot_runs(args.run_dirs, args.output)
    except OSError as exc:
        return _cannot_write(exc)
    for p in paths:
        print(p)
    return EXIT_OK


def cmd_report(args) -> int:
    from gcs_ilc.report import write_report

    try:
        print(write_report(args.run_dir, args.output))
    except OSError as exc:
        return _cannot_write(exc)
    return EXIT_OK


_COMMANDS = {
    "simulate": cmd_simulate,
    "fly": cmd_fly,
    "check": cmd_check,
    "resume": cmd_resume,
    "export": cmd_export,
    "plot": cmd_plot,
    "report": cmd_report,
}

from gcs_ilc.onboard.commands import COMMANDS as _ONBOARD_COMMANDS  # noqa: E402

_COMMANDS.update(_ONBOARD_COMMANDS)


if __name__ == "__main__":
    sys.exit(main())
