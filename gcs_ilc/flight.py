"""``gcs-ilc fly`` / ``resume`` of a flown run: connect (or start the embedded sitl-mock), fly.

With ``vehicle.connection: sitl`` and no ``--connect``, a ``sitl-mock`` process is started on a
free loopback port in lockstep with the run's own mission file (so ``--set`` overrides reach
the vehicle too) and stopped afterwards. It is a separate process: gcs_ilc never imports
sitl_mock.
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import sys
import threading
from collections.abc import Callable
from pathlib import Path

from gcs_ilc.errors import LinkError, MissionError
from gcs_ilc.runs import PendingRun, RunFolder, check_run_path

_READY = re.compile(r"^sitl-mock: listening on udpin:127\.0\.0\.1:(\d+)\s*$")


ID_CLASH_LISTEN_S = 1.5  # a ground station's heartbeat comes every second

CampaignRunner = Callable[..., int]  # the CLI's: (run, link, console, trials, replay) -> status


def _own_session_dying_with_parent() -> None:  # runs in the child between fork and exec
    os.setsid()
    if sys.platform.startswith("linux"):
        import ctypes

        PR_SET_PDEATHSIG = 1
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)


#: The mock's numpy arrays are a few numbers each: no BLAS threads. OpenBLAS starts one per
#: core as numpy is imported, and they spin: ``import numpy`` 0.20-0.29 s of CPU against
#: 0.10-0.11 s with one thread here, taken from gcs-ilc's own start-up on a 2-core machine
#: (a variable the user set is kept).
_SITL_ENV = {"OPENBLAS_NUM_THREADS": "1"}


class EmbeddedSitl:
    """A ``sitl-mock --lockstep`` child process for one campaign."""

    def __init__(self, mission_path: Path, extra_args=(), ready_timeout_s: float = 15.0):
        """Start the process and return at once; :meth:`wait_ready` waits for its port (so that
        its start-up runs on the other core while gcs-ilc imports and designs)."""
        exe = shutil.which("sitl-mock", path=str(Path(sys.executable).parent))
        cmd = ([exe] if exe else [sys.executable, "-m", "sitl_mock"]) + [
            "--port",
            "0",
            "--lockstep",
            "--mission",
            str(mission_path),
            *extra_args,
        ]
        self.ready_timeout_s = ready_timeout_s
        self.port: int | None = None
        # Its own session: a Ctrl-C at the terminal reaches gcs-ilc, which sends the vehicle to
        # hold before it stops the mock; the mock must not die first. And it goes when gcs-ilc
        # goes, even by kill -9 (Linux: parent-death signal).
        self.proc = subprocess.Popen(
            cmd,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            preexec_fn=_own_session_dying_with_parent,
            env=_SITL_ENV | dict(os.environ) if _SITL_ENV.keys() - os.environ.keys() else None,
        )
        self._found: list[int] = []
        self._reader = threading.Thread(
            target=lambda: self._found.extend(self._read_port()), daemon=True
        )
        self._reader.start()

    def wait_ready(self) -> None:
        """Wait (up to ``ready_timeout_s`` from this call) for the mock's port; stop it and
        raise LinkError when it does not come."""
        if self.port is not None:
            return
        self._reader.join(self.ready_timeout_s)
        if not self._found:
            self._end_process()
            err = self.proc.stderr.read() if self.proc.stderr else ""
            self.stop()
            raise LinkError(f"the embedded sitl-mock did not start: {err.strip()[-500:]}")
        self.port = self._found[0]

    def _read_port(self):
        for line in self.proc.stdout:
            m = _READY.match(line)
            if m:
                return [int(m.group(1))]
        return []

    def url(self, backend: str) -> str:
        if backend == "mavsdk":
            return f"udpout://127.0.0.1:{self.port}"
        return f"udpout:127.0.0.1:{self.port}"

    def terminate(self) -> None:
        """Ask the process to end (SIGTERM) and return at once; :meth:`stop` waits for it."""
        if self.proc.poll() is None:
            self.proc.terminate()

    def _end_process(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()

    def stop(self) -> None:
        """End the process (SIGTERM, then SIGKILL after 5 s); idempotent."""
        self._end_process()
        self._reader.join(1.0)  # at the pipe's end now: let it finish before closing its stream
        for stream in (self.proc.stdout, self.proc.stderr):
            if stream is not None:
                stream.close()


def _signing_key(mission):
    from gcs_ilc.link.wire import load_signing_key

    v = mission.vehicle
    if v.signing_key_file is None and v.signing_key_env is None:
        return None
    if v.signing_key_file is not None:
        return load_signing_key(v.signing_key_file)
    key = load_signing_key(None, env_var=v.signing_key_env)
    if key is None:
        raise MissionError(
            [
                f"{mission.source}: vehicle.signing_key_env: expected the environment variable "
                f"{v.signing_key_env} to hold a key, got nothing"
            ]
        )
    return key


def _check_connection(url: str, backend: str, mission, flag: str | None) -> None:
    from gcs_ilc.link import check_url

    if url == "sitl":
        return
    expected = check_url(url, backend)
    if expected is not None:
        where = f"{flag}" if flag else f"{mission.source}: vehicle.connection"
        raise MissionError([f"{where}: expected {expected}, got {url!r}"])


def _sitl_args(mission, backend: str) -> list[str]:
    """The embedded sitl-mock's arguments beyond the mission file."""
    # Lockstep playback pace: pymavlink keeps up with 3000 steps/s on loopback (a 14-trial
    # default campaign in 5.3 s against 7.5 s at the mock's default 1000); MAVSDK's link lost
    # ~10 % of reports at 5000, so it keeps the default.
    extra = ["--playback-rate-hz", "3000" if backend == "pymavlink" else "1000"]
    if mission.vehicle.signing_key_file is not None:
        extra += ["--signing-key-file", str(mission.vehicle.signing_key_file)]
    if mission.vehicle.system_id is not None:
        extra += ["--system-id", str(mission.vehicle.system_id)]
    if (
        mission.sitl.autopilot == "ardupilot"
        and mission.vehicle.transport == "upload"
        and mission.vehicle.player in ("auto", "lua")
    ):  # the shipped Lua player, as installed on the vehicle's SD card
        from importlib.resources import files

        extra += ["--lua-script", str(files("gcs_ilc.onboard") / "ilc_player.lua")]
    return extra


def _checked_input(args, mission):
    """The checks of ``fly``'s input that need no design (nothing is made): the backend, the
    signing key, the connection and the run folder's path. Returns (backend, path)."""
    from gcs_ilc.link import require_backend

    backend = args.backend or mission.vehicle.backend
    if backend == "mavsdk" and (
        mission.vehicle.signing_key_file or mission.vehicle.signing_key_env
    ):
        raise MissionError(
            [
                f"{mission.source}: vehicle.backend: expected pymavlink when signing "
                "is configured, got mavsdk (MAVSDK has no MAVLink 2 signing)"
            ]
        )
    _signing_key(mission)  # a bad key is bad input: say so before creating anything
    _check_connection(
        args.connect or mission.vehicle.connection,
        backend,
        mission,
        "--connect" if args.connect else None,
    )
    path = args.out or RunFolder.default_path(mission)
    check_run_path(path, mission, args.trials or mission.ilc.trials, flown=True)
    require_backend(backend)
    return backend, path


def fly(args, console, replay=None, *, campaign: CampaignRunner) -> int:
    """Load and check the mission, then fly it. With the embedded sitl-mock, the mock is
    started once every check that needs no design has passed, and boots on the other core
    while the design (scipy.signal's import, the filters) is built; a design error stops it
    before it is reported. The errors and their order are those of checking everything first:
    a design error is said before any other."""
    from gcs_ilc.mission import load_mission

    mission = load_mission(args.mission, args.overrides)
    try:
        backend, path = _checked_input(args, mission)
    except Exception:
        _validate_design(mission)  # a design error is said first, as it always was
        raise
    run = PendingRun(  # made once the vehicle answers
        path,
        mission,
        {
            "command": "fly",
            "name": mission.name,
            "mission_source": str(args.mission),
            "overrides": list(args.overrides),
            "backend": backend,
            "transport": mission.vehicle.transport,
            "connection": args.connect or mission.vehicle.connection,
            "target_trials": args.trials or mission.ilc.trials,
            **(
                {"replay_of": str(replay[0]), "replay_command_deg": list(replay[1])}
                if replay
                else {}
            ),
        },
    )
    sitl = None
    if (args.connect or mission.vehicle.connection) == "sitl":
        sitl = EmbeddedSitl(run.mission_file(), _sitl_args(mission, backend))
    try:
        _validate_design(mission)
    except BaseException:
        if sitl is not None:
            sitl.stop()
        raise
    return fly_run(
        run, args.connect, args.quiet, args.trials, console, replay, campaign=campaign, sitl=sitl
    )


def _validate_design(mission) -> None:
    """``identification.validate_design``; a mission with its model and compensator given
    is checked by building its design alone, without importing the identification (and with
    it scipy.optimize and scipy.stats, about 1 s of CPU before the first trial)."""
    if mission.decided_in_flight:
        from gcs_ilc.identification import validate_design

        validate_design(mission)
        return
    from gcs_ilc.laws import build_design

    build_design(mission)  # what validate_design builds for such a mission


#: What a campaign may import on first use between trials: past small_signal's budget,
#: scipy.signal (core.filters; it imports scipy.stats too). The noise-robust rule's t
#: quantile is core.student_t's, without scipy
LATE_IMPORTS = ("scipy.signal",)


def _import_before_streaming(link) -> None:
    """On a vehicle in real time, import now, before :meth:`prepare` starts the setpoint
    stream, what the campaign would import between trials: 1-3 s that would stop the
    pymavlink backend's stream (its flying thread sends every setpoint), longer than PX4's
    offboard-loss timeout COM_OF_LOSS_T (1 s). In lockstep the vehicle waits for the ground:
    imported when first needed, they cost nothing before trial 0."""
    if link.lockstep:
        return
    import importlib

    for name in LATE_IMPORTS:
        importlib.import_module(name)


def _finish(link, land: bool, quiet: bool, console) -> int:
    """After a completed campaign on a real autopilot: land, or leave it holding."""
    if not land:
        link.hold()
        return 0
    try:
        done = link.land()
    except LinkError as exc:
        print(f"gcs-ilc: the campaign is done, landing failed: {exc}", file=sys.stderr)
        return 1
    if not quiet:
        console.say(f"end: {done}")
    return 0


def fly_run(
    run,
    connect=None,
    quiet=False,
    trials=None,
    console=None,
    replay=None,
    *,
    campaign: CampaignRunner,
    sitl: EmbeddedSitl | None = None,
) -> int:
    """Fly ``run``. ``console`` is the CLI's (what the operator sees) and ``campaign`` its
    campaign runner ``(run, link, console, trials, replay) -> exit status``: passed in, so that
    this module never imports the CLI (which imports this one). ``sitl``: the embedded mock
    :func:`fly` already started for this run (stopped here, whatever happens)."""
    try:
        return _fly_run(run, connect, quiet, trials, console, replay, campaign, sitl)
    finally:
        if sitl is not None:
            sitl.stop()


def _fly_run(run, connect, quiet, trials, console, replay, campaign, sitl) -> int:
    from gcs_ilc.link import link_class, open_link, require_backend

    mission = run.mission
    backend = run.meta.get("backend") or mission.vehicle.backend
    url = connect or run.meta.get("connection") or mission.vehicle.connection
    require_backend(backend)
    _check_connection(url, backend, mission, "--connect" if connect else None)
    key = _signing_key(mission)
    lockstep = mission.vehicle.lockstep  # None: the link measures the vehicle's clock
    try:
        if url == "sitl":
            if sitl is None:  # resume: started here
                sitl = EmbeddedSitl(run.mission_file(), _sitl_args(mission, backend))
            link_class(backend)  # its module imported while the mock boots (about 1 s)
            sitl.wait_ready()
            url = sitl.url(backend)
            lockstep = True if mission.vehicle.lockstep is None else lockstep
        link = open_link(
            url,
            backend=backend,
            transport=mission.vehicle.transport,
            signing_key=key,
            lockstep=lockstep,
            sample_time_s=mission.sample_time_s,
            link_timeout_s=mission.vehicle.link_timeout_s,
            gcs_ids=(mission.vehicle.gcs_system_id, mission.vehicle.gcs_component_id),
            player=mission.vehicle.player,
            system_id=mission.vehicle.system_id,
        )
        if sitl is None:  # a link others may share: hear their heartbeats before starting
            link.id_clash_listen_s = ID_CLASH_LISTEN_S
        else:  # our own sitl-mock on a port of its own: no other vehicle to hear
            link.vehicle_listen_s = 0.0
        try:
            console.status.phase("connecting", url=url)
            info = link.connect(mission.vehicle.connect_timeout_s)
            run = run.created(autopilot=info.autopilot, system_id=info.system_id)
            if not quiet:
                console.say(
                    f"connected: system {info.system_id} ({info.autopilot}) via {backend} "
                    f"{mission.vehicle.transport}{', lockstep' if link.lockstep else ''}"
                )
            _import_before_streaming(link)
            v = mission.vehicle
            started = link.prepare(v.start, v.takeoff_altitude_m, mission.sample_time_s)
            if started and not quiet:
                console.say(f"start: {started}")
            rc = campaign(run, link, console, trials, replay)
            if rc == 0 and started is not None:
                return _finish(link, v.land_at_end, quiet, console)
            return rc
        except LinkError as exc:
            run.set_status(f"stopped: {exc}")
            print(f"gcs-ilc: {exc}", file=sys.stderr)
            return 1  # stopped early
        finally:
            if sitl is not None:  # held (or landed) by now: it ends while the link closes
                sitl.terminate()
            link.close()
    finally:
        if sitl is not None:
            sitl.stop()
