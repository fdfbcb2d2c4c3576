"""gcs-ilc: fly a repetitive heading manoeuvre on a MAVLink vehicle (PX4, ArduPilot, sitl-mock)
again and again, and make it better every trial with iterative learning control.

``main(argv) -> exit code``; each command is a thin function over the library.
Exit status: 0 done; 1 the campaign stopped early or a check failed; 2 bad input.
"""

from __future__ import annotations

import argparse
import errno
import math
import os
import shlex
import signal
import sys
import threading
from pathlib import Path

from gcs_ilc.errors import (
    GcsIlcError,
    LinkError,
    MissionError,
    RunFolderError,
    SafetyAbort,
    Terminated,
)

EXIT_OK, EXIT_STOPPED, EXIT_BAD_INPUT = 0, 1, 2

DESCRIPTION = """\
A MAVLink ground station that flies one heading manoeuvre trial after trial and refines the
command sequence with iterative learning control (Q-filtered ILC plus a compensation term each
time the error converges). `fly` flies a vehicle (by default an embedded sitl-mock), `simulate`
runs the same campaign with no MAVLink, `check` tests a design before flying; `export`, `plot`
and `report` read a run folder.
"""
EPILOG = """\
examples:
  gcs-ilc check missions/default.yaml
  gcs-ilc fly missions/default.yaml
  gcs-ilc fly my-vehicle.yaml --connect udpin:0.0.0.0:14550 --events events.jsonl
  gcs-ilc export runs/RUN --format csv
exit status: 0 done; 1 stopped early (safety abort, vehicle lost, pilot took over,
interrupted) or a check failed; 2 bad input (one line per problem, no traceback).
"""


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("gcs-ilc")
    except PackageNotFoundError:  # running from a source tree that is not installed
        return "unknown"


class _VersionAction(argparse.Action):
    """--version, looked up only when asked (package metadata costs ~40 ms at every start)."""

    def __init__(self, option_strings, dest=argparse.SUPPRESS, **kw):
        super().__init__(option_strings, dest, nargs=0, default=argparse.SUPPRESS, **kw)

    def __call__(self, parser, namespace, values, option_string=None):
        _out(f"gcs-ilc {_version()}")
        parser.exit(0)


def _plural(n: int, word: str) -> str:
    return f"{n} {word}" if n == 1 else f"{n} {word}s"


def _int_arg(text: str, expected: str, high: int | None = None) -> int:
    """An option's integer >= 1 (and <= ``high``); else argparse's error "expected ...,
    got ..."."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}") from None
    if value < 1 or (high is not None and value > high):
        raise argparse.ArgumentTypeError(f"expected {expected}, got {value}")
    return value


def _trial_count(text: str) -> int:
    from gcs_ilc.mission import MAX_TRIALS

    return _int_arg(text, f"an integer from 1 to {MAX_TRIALS}", MAX_TRIALS)


def _positive_int(text: str) -> int:
    return _int_arg(text, "an integer >= 1")


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # argparse's own exit code 2 is right; keep its one-line form
        self.print_usage(sys.stderr)
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: error: {message}\n")


def _parser() -> argparse.ArgumentParser:
    p = _Parser(
        prog="gcs-ilc",
        description=DESCRIPTION,
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--version", action=_VersionAction, help="print the version and exit")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser, metavar="COMMAND")

    def mission_args(sp, required=True):
        sp.add_argument(
            "mission",
            type=Path,
            nargs=None if required else "?",
            help="mission YAML (missions/default.yaml documents every key; docs/defaults.md"
            " lists the defaults)",
        )
        sp.add_argument(
            "--set",
            dest="overrides",
            action="append",
            default=[],
            metavar="dotted.key=value",
            help="override one mission value, e.g. ilc.compensator.design=3 (repeatable)",
        )

    def campaign_args(sp):
        sp.add_argument(
            "--out",
            type=Path,
            metavar="DIR",
            help="run folder to create (default: runs/STAMP-NAME); must not exist or be empty",
        )
        sp.add_argument(
            "--trials",
            type=_trial_count,
            metavar="N",
            help="valid trials to learn from, 1 to 10000 (default: the mission's ilc.trials)",
        )
        output_args(sp)

    def run_dir_arg(sp):
        sp.add_argument("run_dir", type=Path, metavar="RUN_DIR", help="the run folder")

    def output_path_arg(sp, help, metavar=None):
        sp.add_argument("-o", "--output", type=Path, metavar=metavar, help=help)

    def output_args(sp):
        sp.add_argument(
            "--quiet",
            action="store_true",
            help="print no per-trial lines and no status line (the summary still prints)",
        )
        sp.add_argument(
            "--events",
            type=Path,
            metavar="FILE",
            help="append the live status as JSON lines to FILE (one event per phase, sample"
            " batch, trial and end; see README 'Live status')",
        )

    sp = sub.add_parser(
        "simulate",
        help="the campaign against the mission's sitl.plant, no MAVLink",
        description="Run the campaign with the mission's sitl.plant (and its noise) standing in"
        " for the vehicle. Prints one line per trial and writes a run folder.",
    )
    mission_args(sp)
    campaign_args(sp)

    sp = sub.add_parser(
        "fly",
        help="the campaign over MAVLink (embedded sitl-mock by default)",
        description="Fly the campaign over MAVLink. With vehicle.connection: sitl and no"
        " --connect, starts its own sitl-mock (lockstep) and stops it afterwards. The run folder"
        " is created once the vehicle has answered. With --replay RUN, flies that run's learned"
        " command without learning.",
    )
    mission_args(sp, required=False)
    sp.add_argument(
        "--connect",
        metavar="URL",
        help="vehicle URL, e.g. udpin:0.0.0.0:14550, tcp:HOST:PORT, /dev/ttyACM0,57600 (mavsdk:"
        " udpin://0.0.0.0:14540); default: the mission's vehicle.connection",
    )
    sp.add_argument(
        "--backend",
        choices=("pymavlink", "mavsdk"),
        help="MAVLink library (default: the mission's vehicle.backend; mavsdk needs"
        " pip install 'gcs-ilc[mavsdk]')",
    )
    sp.add_argument(
        "--replay",
        type=Path,
        metavar="RUN",
        help="fly the learned command of run folder RUN (its mission unless MISSION is given),"
        " --trials times (default 1), without learning",
    )
    campaign_args(sp)

    sp = sub.add_parser(
        "check",
        help="design checks (5), (9), (17) and the finite-trial truth",
        description="Validate the mission and print the paper's design checks over the band of"
        " interest and the predicted final errors. Exit 1 when a check fails.",
    )
    mission_args(sp)
    sp.add_argument(
        "--plot",
        type=Path,
        metavar="DIR",
        help="also write Bode plots of P, Q, L and of Λ, Γ, Ω (Figs. 2 and 7) as PNG into DIR",
    )

    sp = sub.add_parser(
        "resume",
        help="continue an interrupted campaign, or extend a finished one with --trials",
        description="Continue a campaign from its last complete trial with the same learning"
        " state. A flown run reconnects to its vehicle (or starts a new embedded sitl-mock).",
    )
    run_dir_arg(sp)
    sp.add_argument(
        "--connect", metavar="URL", help="vehicle URL (default: the one the run was flown with)"
    )
    sp.add_argument(
        "--trials",
        type=_trial_count,
        metavar="N",
        help="learn from N valid trials in all (default: the run's target); more than a"
        " finished run has extends it",
    )
    output_args(sp)

    sp = sub.add_parser(
        "export",
        help="write a campaign as csv, mat or json, or its learned command",
        description="Write a run for analysis (README 'Run folder and export' lists every"
        " column and its unit). Prints the paths written.",
    )
    run_dir_arg(sp)
    sp.add_argument(
        "--format",
        required=True,
        choices=("csv", "mat", "json", "command"),
        help="csv: run.csv, trials.csv, samples.csv; json: campaign.json; mat: campaign.mat;"
        " command: command.csv, the learned command sequence (time_s,command_deg)",
    )
    output_path_arg(
        sp, "folder (csv) or file (json, mat, command); default: RUN_DIR/export/", "PATH"
    )

    sp = sub.add_parser(
        "plot",
        help="PNG figures of one or several runs",
        description="Write PNG figures of each run; prints the paths written.",
    )
    sp.add_argument("run_dirs", type=Path, nargs="+", metavar="RUN_DIR", help="run folders")
    output_path_arg(
        sp,
        "output folder (default: ./plots); each run's figures go to OUT/<run folder name>/,"
        " several runs also get OUT/error-norms-overlay.png; never inside a run folder",
        "DIR",
    )

    sp = sub.add_parser(
        "identify",
        help="fit P̂ to a run's trials; print a model: block",
        description="Fit a discrete model to the recorded (command, response) pairs of a run's "
        "valid trials (output-error, orders chosen by the held-out fit); print the fit, its "
        "uncertainty over the band and a model: block ready to paste.",
    )
    run_dir_arg(sp)
    sp.add_argument("--trials", help="trials to fit, e.g. 0,1 or 0-3 (default: every valid one)")
    sp.add_argument("--orders", help="na,nb,nk (default: chosen by the held-out fit)")
    sp.add_argument(
        "--write", type=Path, metavar="MISSION", help="replace MISSION's model: by the fit"
    )
    sp.add_argument("--plot", type=Path, metavar="DIR", help="write a Bode plot with the band")

    sp = sub.add_parser(
        "sweep",
        help="many simulations over a grid of overrides, in parallel",
        description="Simulate the mission for every combination of the --grid values in worker "
        "processes; print and write the final errors with their spread per group and an "
        "overlay figure (the same tables at any --jobs).",
    )
    sp.add_argument("mission", type=Path, help="mission YAML")
    sp.add_argument(
        "--grid",
        action="append",
        default=[],
        required=True,
        metavar="dotted.key=v1,v2|a..b",
        help="values of one mission key (repeatable: the grid is their product)",
    )
    sp.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="k=v",
        help="override one mission value for every simulation (repeatable)",
    )
    sp.add_argument("--trials", type=_trial_count, help="trials per simulation")
    sp.add_argument("--jobs", type=_positive_int, help="worker processes (default: CPU count)")
    output_path_arg(sp, "folder (default: runs/sweep-STAMP-NAME)")
    sp.add_argument(
        "--keep-runs", action="store_true", help="write every simulation's run folder to DIR/runs/"
    )

    sp = sub.add_parser(
        "report",
        help="one self-contained HTML report of a run",
        description="Write one HTML file (figures embedded, no network); prints its path.",
    )
    run_dir_arg(sp)
    output_path_arg(sp, "HTML file (default: RUN_DIR.report.html beside the run folder)", "FILE")

    from gcs_ilc.onboard.commands import add_parsers as add_onboard_parsers

    add_onboard_parsers(sub)
    return p


# --- output that survives a closed pipe (gcs-ilc ... | head) -------------------------------
def _stdout_gone() -> None:
    """stdout's reader left: send the rest of our output to /dev/null and carry on (a campaign
    must not stop because nobody reads its trial lines)."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    except (OSError, ValueError):
        pass


def _out(text: str = "") -> None:
    try:
        print(text, flush=True)
    except BrokenPipeError:
        _stdout_gone()


def _err(text: str) -> None:
    try:
        print(text, file=sys.stderr, flush=True)
    except (BrokenPipeError, ValueError):
        pass


def _on_sigterm(signum, frame):
    raise Terminated()


#: Commands whose every file is closed (and fsynced) when they return: run as the program,
#: they end without the interpreter's teardown (:func:`_exit_without_teardown`).
_ENDS_WITHOUT_TEARDOWN = frozenset({"fly", "resume", "simulate"})


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    code = _run(args)
    if argv is None and args.command in _ENDS_WITHOUT_TEARDOWN:  # gcs-ilc itself, not a caller
        _exit_without_teardown(code)
    return code


def _exit_without_teardown(code: int) -> None:
    """End the process now that the command is done: its run folder is on disk (every write
    fsynced before it returned), its events file, .tlog and the embedded sitl-mock's pipes are
    closed and the mock has exited. The atexit functions run and stdout and stderr are flushed
    here; what is skipped is freeing every module (numpy, pymavlink, scipy: 80-300 ms after the
    summary, measured in BENCHMARKS.md section 5). Not taken while a thread other than daemons
    still runs (the interpreter would wait for it), nor under ``python -X dev`` (the full
    teardown, with its ResourceWarnings for any file left open)."""
    if sys.flags.dev_mode or any(
        not t.daemon for t in threading.enumerate() if t is not threading.main_thread()
    ):
        return
    import atexit

    atexit._run_exitfuncs()  # first: what they print is flushed below
    for stream in (sys.stdout, sys.stderr):
        try:
            if stream is not None:
                stream.flush()
        except (OSError, ValueError):
            pass
    os._exit(code)


def _run(args) -> int:
    previous = None
    if threading.current_thread() is threading.main_thread():
        previous = signal.signal(signal.SIGTERM, _on_sigterm)
    try:
        return _COMMANDS[args.command](args)
    except MissionError as exc:
        for line in exc.problems:
            _err(line)
        return EXIT_BAD_INPUT
    except RunFolderError as exc:
        _err(f"gcs-ilc: {exc}")
        return EXIT_BAD_INPUT
    except GcsIlcError as exc:
        _err(f"gcs-ilc: {exc}")
        return EXIT_STOPPED
    except KeyboardInterrupt as exc:  # before a campaign started (inside one, _campaign does)
        _err(f"gcs-ilc: {'terminated' if isinstance(exc, Terminated) else 'interrupted'}")
        return EXIT_STOPPED
    except BrokenPipeError:
        _stdout_gone()
        return EXIT_STOPPED
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


# --- commands -----------------------------------------------------------------------------
def _load(args):
    from gcs_ilc.mission import load_mission

    return load_mission(args.mission, args.overrides)


class Console:
    """What the operator sees (trial lines on stdout, the status line on stderr) and the
    machine-readable events (``--events``)."""

    def __init__(self, quiet: bool = False, events_path: Path | None = None):
        from gcs_ilc.status import Status

        self.quiet = quiet
        self.events_file = None
        if events_path is not None:
            try:
                self.events_file = open(events_path, "a", encoding="utf-8")  # noqa: SIM115
            except OSError as exc:
                raise RunFolderError(
                    f"--events: expected a writable file, got {events_path}: {exc.strerror}"
                ) from None
        self.status = Status(events=self.events_file, show=not quiet)
        self._previous_norm = None

    @classmethod
    def of(cls, value) -> Console:
        return value if hasattr(value, "status") else cls(quiet=bool(value))

    def say(self, text: str) -> None:
        """One line on stdout, below the status line (cleared first on a terminal)."""
        self.status.clear()
        _out(text)

    def trial(self, res) -> None:
        self.status.trial_done(res)
        if self.quiet:
            return
        change = ""
        last = self._previous_norm
        if res.valid and last:
            change = f"{100.0 * (res.error_norm - last) / last:+8.2f}%"
        if res.valid:
            self._previous_norm = res.error_norm
        flags = []
        if res.eq6:
            flags.append("converged (eq. 6)")
        if res.converged and not res.eq6:  # the mission's plateau rule
            flags.append("plateau")
        if res.law_updated:
            flags.append("law updated")
        if not res.valid:
            flags.append(f"INVALID: {res.reason}")
        flags.extend(res.notes)

        def g(x, width):
            return f"{'nan' if not math.isfinite(x) else f'{x:.6g}':>{width}s}"

        line = (
            f"trial {res.trial:3d}  j={res.iteration:<3d} {'valid' if res.valid else 'invalid':7s}"
            f" |e|={g(res.error_norm, 11)} {change:>9s}  rms={g(res.rms_error_deg, 9)}"
            f"  max={g(res.max_error_deg, 9)} deg  terms={res.law_terms}  {'; '.join(flags)}"
        )
        _out(line.rstrip())

    def close(self, exit_code: int | None = None) -> None:
        """Close the events file; an end event goes in first if the campaign never ended
        (e.g. the vehicle never answered)."""
        if exit_code is not None and not self.status.ended:
            self.status.end("stopped before the campaign", exit_code)
        if self.events_file is not None:
            self.events_file.close()
            self.events_file = None


def _finishing(console: Console, work) -> int:
    """``work()``'s exit code; the events file is closed with an end event whatever happens."""
    rc = EXIT_STOPPED
    try:
        rc = work()
        return rc
    except (MissionError, RunFolderError):
        rc = EXIT_BAD_INPUT
        raise
    finally:
        console.close(rc)


def _summary(run, outcome_text: str) -> None:
    where = shlex.quote(str(run.path))
    _out(
        f"{outcome_text}\nrun folder: {run.path}\n"
        f"  export: gcs-ilc export {where} --format csv\n"
        f"  plot:   gcs-ilc plot {where}\n"
        f"  report: gcs-ilc report {where}"
    )


#: OSErrors that mean "the run folder cannot be written": a clean stop, the run resumable.
_DISK_ERRNOS = frozenset(
    {
        errno.ENOSPC,
        errno.EDQUOT,
        errno.EFBIG,
        errno.EROFS,
        errno.EACCES,
        errno.EPERM,
        errno.EIO,
        errno.ENOENT,
        errno.ENOTDIR,
    }
)


def _safe_status(run, status: str) -> None:
    try:
        run.set_status(status)
    except OSError as exc:  # the disk that failed may refuse this too; the state is intact
        _err(f"gcs-ilc: could not record status {status!r} in run.json: {exc.strerror}")


def _campaign(run, link, console, trials=None, replay=None) -> int:
    """Run (or replay) the campaign on ``link`` and turn its ending into an exit code; the
    vehicle is left holding whenever it stops early."""
    from gcs_ilc.campaign import replay_campaign, run_campaign
    from gcs_ilc.errors import IdentificationError
    from gcs_ilc.laws import build_design, learning_law

    console = Console.of(console)
    status = console.status
    try:
        if replay is None and _prepared_campaign(run):
            # model: identify / compensator: auto: fly the reference, fit, choose
            from gcs_ilc.identification import prepare_campaign

            say = None if console.quiet else (lambda text, **_: console.say(text))
            prepare_campaign(run, link, console.trial, say)
        design = build_design(run.mission)
        if replay is not None:
            outcome = replay_campaign(
                run,
                link,
                replay,
                trials=trials,
                on_trial=console.trial,
                on_progress=status.samples,
                on_phase=status.phase,
            )
        else:
            outcome = run_campaign(
                run,
                link,
                learning_law(run.mission, design),
                trials=trials,
                on_trial=console.trial,
                on_progress=status.samples,
                on_phase=status.phase,
            )
    except KeyboardInterrupt as exc:
        link.hold()
        what = "terminated (SIGTERM)" if isinstance(exc, Terminated) else "interrupted"
        _safe_status(run, "interrupted")
        status.end("interrupted", EXIT_STOPPED)
        _summary(run, f"{what}: the vehicle was sent to hold; `gcs-ilc resume` continues")
        return EXIT_STOPPED
    except (SafetyAbort, LinkError, IdentificationError) as exc:
        link.hold()
        _safe_status(run, f"stopped: {exc}")
        status.end(f"stopped: {exc}", EXIT_STOPPED)
        _err(f"gcs-ilc: stopped: {exc}")
        _summary(run, "stopped early; every trial flown is in the run folder")
        return EXIT_STOPPED
    except OSError as exc:  # the run folder cannot be written (disk full, removed, read-only)
        if exc.errno not in _DISK_ERRNOS:
            link.hold()
            _safe_status(run, f"crashed: {type(exc).__name__}: {exc}")
            raise
        link.hold()
        what = f"cannot write the run folder: {exc.filename or run.path}: {exc.strerror or exc}"
        _safe_status(run, f"stopped: {what}")
        status.end(f"stopped: {what}", EXIT_STOPPED)
        _err(f"gcs-ilc: stopped: {what}")
        _summary(
            run,
            "stopped early; every committed trial is in the run folder; free space, then"
            " `gcs-ilc resume` continues",
        )
        return EXIT_STOPPED
    except BaseException as exc:  # a bug: keep the vehicle safe and say so in the run folder
        link.hold()
        _safe_status(run, f"crashed: {type(exc).__name__}: {exc}")
        raise
    status.end("done", EXIT_OK)
    if replay is not None:
        n = len(outcome.norms)
        _summary(
            run,
            f"done: {_plural(n, 'replayed trial')} of the learned command, last |e| ="
            f" {outcome.norms[-1]:.6g}"
            if n
            else "done: nothing flown",
        )
        return EXIT_OK
    norms = outcome.state.norms
    _summary(
        run,
        f"done: {_plural(len(norms), 'trial')} learned from, final |e| = {norms[-1]:.6g}"
        f" ({_plural(outcome.state.n_terms, 'compensation term')}, {design.label})",
    )
    return EXIT_OK


def _prepared_campaign(run) -> bool:
    """Whether ``identification.prepare_campaign`` has anything to do for ``run`` (identify
    the model, choose the compensator, or say what an earlier part of the run found): it is
    a no-op otherwise, and importing it costs scipy.optimize and scipy.stats (about 1 s of CPU
    before the first trial)."""
    from gcs_ilc.runs import AUTO_COMPENSATOR, IDENTIFIED_MODEL

    return (
        run.mission.decided_in_flight
        or (run.path / IDENTIFIED_MODEL).is_file()
        or (run.path / AUTO_COMPENSATOR).is_file()
    )


def _simulated_link(mission, first_trial: int = 0):
    from gcs_ilc.core.filters import TransferFunction
    from gcs_ilc.link.simulated import SimulatedVehicle

    plant = TransferFunction(mission.sitl.plant.num, mission.sitl.plant.den)
    return SimulatedVehicle.for_mission(mission, plant, first_trial)


def cmd_simulate(args) -> int:
    from gcs_ilc.identification import validate_design
    from gcs_ilc.runs import RunFolder, check_run_path

    mission = _load(args)
    validate_design(mission)  # design problems are bad input: report before creating a folder
    path = args.out or RunFolder.default_path(mission)
    check_run_path(path, mission, args.trials or mission.ilc.trials, flown=False)
    console = Console(args.quiet, args.events)
    console.status.arms = False  # no vehicle to arm
    run = RunFolder.create(
        path,
        mission,
        {
            "command": "simulate",
            "name": mission.name,
            "mission_source": str(args.mission),
            "overrides": list(args.overrides),
            "target_trials": args.trials or mission.ilc.trials,
        },
    )
    return _finishing(
        console, lambda: _campaign(run, _simulated_link(mission), console, args.trials)
    )


def cmd_fly(args) -> int:
    from gcs_ilc.flight import fly

    if args.replay is not None:
        return _fly_replay(args)
    if args.mission is None:
        raise MissionError(["fly: expected a MISSION file (or --replay RUN), got neither"])
    console = Console(args.quiet, args.events)
    return _finishing(console, lambda: fly(args, console, campaign=_campaign))


def _fly_replay(args) -> int:
    """``fly --replay RUN``: a new run folder flying RUN's learned command, never learning."""
    from gcs_ilc.flight import fly
    from gcs_ilc.mission import load_mission
    from gcs_ilc.runs import RunFolder, learned_command

    source = RunFolder.open(args.replay)
    command = learned_command(source)
    if args.mission is None:
        args.mission = source.path / "mission.yaml"
    mission = load_mission(args.mission, args.overrides)
    if mission.n_samples != command.size or mission.time_s != source.mission.time_s:
        raise MissionError(
            [
                f"{args.mission}: reference: expected the sample grid of {source.path}"
                f" ({source.mission.n_samples} samples at {source.mission.sample_time_s} s),"
                f" got {mission.n_samples} samples at {mission.sample_time_s} s"
            ]
        )
    _check_replay_bounds(mission, command)
    args.trials = args.trials or 1
    console = Console(args.quiet, args.events)
    return _finishing(
        console, lambda: fly(args, console, replay=(source.path, command), campaign=_campaign)
    )


def _check_replay_bounds(mission, command) -> None:
    """A replayed command is sent as it is: it must sit inside the mission's safety bounds."""
    import numpy as np

    safety = mission.safety
    s = np.asarray(command) - mission.reference
    rate = float(np.max(np.abs(np.diff(s)))) / mission.sample_time_s if s.size > 1 else 0.0
    peak = float(np.max(np.abs(s)))
    bound = min(safety.max_command_deviation_deg, safety.max_learning_signal_deg)
    problems = []
    if peak > bound:
        problems.append(f"|u - r| <= {bound:g} deg, got {peak:.4g} deg")
    if rate > safety.max_learning_rate_deg_s:
        problems.append(f"rate <= {safety.max_learning_rate_deg_s:g} deg/s, got {rate:.4g} deg/s")
    if problems:
        raise MissionError(
            [
                f"{mission.source}: safety: expected the replayed command within {p}"
                for p in problems
            ]
        )


def cmd_resume(args) -> int:
    from gcs_ilc.runs import RunFolder

    run = RunFolder.open(args.run_dir)
    if run.interrupted:
        _err(
            f"gcs-ilc: {run.path}: the campaign was interrupted (killed while running);"
            f" {_plural(run.committed_trials(), 'trial')} committed, resuming from there"
        )
    run.lock()  # refused while another gcs-ilc flies this folder
    trials = args.trials or run.meta.get("target_trials")
    loaded = run.load_state()
    learned = 0 if loaded is None else loaded[0].iteration
    if run.meta.get("status") == "done" and (trials is None or learned >= trials):
        _err(
            f"gcs-ilc: {run.path}: campaign already done ({_plural(learned, 'trial')} learned"
            " from); --trials N with N larger extends it"
        )
        return EXIT_OK
    if trials is not None and trials > learned:
        from gcs_ilc.runs import check_free_space

        flown = run.meta.get("command") == "fly"
        check_free_space(run.path, run.mission, trials - learned, flown, "resume")
    console = Console(args.quiet, args.events)
    replay = None
    if run.meta.get("replay_of"):
        import numpy as np

        replay = (Path(run.meta["replay_of"]), np.asarray(run.meta["replay_command_deg"]))
    if run.meta.get("command") == "simulate":
        link = _simulated_link(run.mission, first_trial=run.committed_trials())
        return _finishing(console, lambda: _campaign(run, link, console, trials))
    from gcs_ilc.flight import fly_run

    return _finishing(
        console,
        lambda: fly_run(run, args.connect, args.quiet, trials, console, replay, campaign=_campaign),
    )


def _cannot_write(exc: OSError, flag: str = "-o") -> int:
    _err(f"gcs-ilc: {flag}: expected a writable path, got {exc.filename}: {exc.strerror}")
    return EXIT_BAD_INPUT


def cmd_export(args) -> int:
    from gcs_ilc.runs import RunFolder, export_run

    run = RunFolder.open(args.run_dir)
    if run.interrupted:
        _err(
            f"gcs-ilc: {run.path}: the campaign was interrupted (killed while running); the "
            f"export has its {_plural(run.committed_trials(), 'committed trial')}"
            " (status: interrupted); `gcs-ilc resume` continues it"
        )
    try:
        paths = export_run(run, args.format, args.output)
    except OSError as exc:
        return _cannot_write(exc)
    for p in paths:
        _out(str(p))
    return EXIT_OK


def cmd_check(args) -> int:
    from gcs_ilc.checks import format_report, run_checks
    from gcs_ilc.identification import stand_in

    mission, notes = stand_in(_load(args))  # model: identify / compensator: auto
    for line in notes:
        print(line)
    report = run_checks(mission)
    _out(format_report(report))
    if args.plot:
        from gcs_ilc.plots import design_bode_plots

        try:
            paths = design_bode_plots(mission, args.plot)
        except OSError as exc:
            return _cannot_write(exc, "--plot")
        for p in paths:
            _out(f"wrote {p}")
    return EXIT_OK if report.ok else EXIT_STOPPED


def cmd_plot(args) -> int:
    from gcs_ilc.plots import plot_runs

    try:
        paths = plot_runs(args.run_dirs, args.output)
    except OSError as exc:
        return _cannot_write(exc)
    for p in paths:
        _out(str(p))
    return EXIT_OK


def cmd_report(args) -> int:
    from gcs_ilc.report import write_report

    try:
        path = write_report(args.run_dir, args.output)
    except OSError as exc:
        return _cannot_write(exc)
    _out(str(path))
    return EXIT_OK


def cmd_identify(args) -> int:
    from gcs_ilc.identification import identify_command

    return identify_command(args)


def cmd_sweep(args) -> int:
    from gcs_ilc.sweep import run_sweep

    return run_sweep(args)


_COMMANDS = {
    "simulate": cmd_simulate,
    "fly": cmd_fly,
    "check": cmd_check,
    "resume": cmd_resume,
    "export": cmd_export,
    "plot": cmd_plot,
    "report": cmd_report,
    "identify": cmd_identify,
    "sweep": cmd_sweep,
}

from gcs_ilc.onboard.commands import COMMANDS as _ONBOARD_COMMANDS  # noqa: E402

_COMMANDS.update(_ONBOARD_COMMANDS)


if __name__ == "__main__":  # python -m gcs_ilc.cli: the one gcs_ilc.cli module, not a copy
    from gcs_ilc.cli import main as _main

    sys.exit(_main())
