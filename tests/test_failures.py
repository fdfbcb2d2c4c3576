"""Clean failures: bad places to write, a full disk, broken files, a closed pipe, no vehicle.

Each case ends with exit 2 (bad input) or 1 (stopped), one line on stderr, no traceback, and
nothing half-made. Read-only folders and a full disk are simulated by patching the system calls
under one folder (the tests run as root in CI, where permissions do not stop a write).
"""

from __future__ import annotations

import builtins
import errno
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from gcs_ilc import runs
from gcs_ilc.cli import main
from gcs_ilc.runs import RunFolder

ROOT = Path(__file__).resolve().parent.parent
DEFAULT = ROOT / "missions" / "default.yaml"
SHORT = ROOT / "tests" / "data" / "short.yaml"


def _one_line(err: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


@pytest.fixture
def read_only(monkeypatch):
    """Make writes under a folder fail with EROFS, as on a read-only mount."""

    def install(folder: Path):
        folder = str(Path(folder).resolve())

        def under(path) -> bool:
            try:
                p = os.path.abspath(os.fspath(path))
            except TypeError:
                return False
            return p == folder or p.startswith(folder + os.sep)

        def refuse(path):
            raise OSError(errno.EROFS, os.strerror(errno.EROFS), os.fspath(path))

        real_open, real_mkdir, real_os_open = builtins.open, os.mkdir, os.open

        def fake_open(file, mode="r", *a, **kw):
            if isinstance(file, str | os.PathLike) and under(file) and set(mode) & set("wax+"):
                refuse(file)
            return real_open(file, mode, *a, **kw)

        def fake_mkdir(path, *a, **kw):
            if under(path):
                refuse(path)
            return real_mkdir(path, *a, **kw)

        def fake_os_open(path, flags, *a, **kw):
            if under(path) and flags & (os.O_WRONLY | os.O_RDWR | os.O_CREAT):
                refuse(path)
            return real_os_open(path, flags, *a, **kw)

        monkeypatch.setattr(builtins, "open", fake_open)
        monkeypatch.setattr(os, "mkdir", fake_mkdir)
        monkeypatch.setattr(os, "open", fake_os_open)

    return install


@pytest.fixture(scope="module")
def short_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("runs") / "short"
    assert main(["simulate", str(SHORT), "--out", str(out), "--quiet"]) == 0
    return out


# --- where the run folder goes --------------------------------------------------------------
def test_out_below_a_file_is_bad_input(tmp_path, capsys):
    """`--out /etc/passwd/x`: the parent is a file."""
    a_file = tmp_path / "passwd"
    a_file.write_text("root:x:0:0\n")
    assert main(["simulate", str(SHORT), "--out", str(a_file / "x"), "--quiet"]) == 2
    line = _one_line(capsys.readouterr().err)
    assert line == (
        f"gcs-ilc: --out: {a_file / 'x'}: expected a folder path, got {a_file} which is a file"
    )
    assert main(["simulate", str(SHORT), "--out", "/etc/passwd/x", "--quiet"]) == 2
    assert "which is a file" in _one_line(capsys.readouterr().err)


def test_out_on_a_read_only_folder_is_bad_input_and_makes_nothing(tmp_path, capsys, read_only):
    ro = tmp_path / "ro"
    ro.mkdir()
    read_only(ro)
    assert main(["simulate", str(SHORT), "--out", str(ro / "run"), "--quiet"]) == 2
    line = _one_line(capsys.readouterr().err)
    assert "expected a writable place for the run folder" in line
    assert "Read-only file system" in line
    assert list(ro.iterdir()) == []


def test_fly_out_on_a_read_only_folder_fails_before_connecting(tmp_path, capsys, read_only):
    ro = tmp_path / "ro"
    ro.mkdir()
    read_only(ro)
    rc = main(["fly", str(SHORT), "--connect", "udpout:127.0.0.1:9", "--out", str(ro / "r")])
    assert rc == 2
    assert "Read-only file system" in _one_line(capsys.readouterr().err)


def test_check_plot_into_a_read_only_folder(tmp_path, capsys, read_only):
    ro = tmp_path / "ro"
    ro.mkdir()
    read_only(ro)
    assert main(["check", str(SHORT), "--plot", str(ro / "bode")]) == 2
    captured = capsys.readouterr()
    line = _one_line(captured.err)
    assert line.startswith("gcs-ilc: --plot: expected a writable path, got ")
    assert line.endswith("Read-only file system")
    assert "spectral radius" in captured.out  # the checks themselves were printed


def test_not_enough_free_disk_for_the_campaign(tmp_path, capsys, monkeypatch):
    """The campaign's estimated size is checked against the free space before anything."""

    class Usage:
        free = 20 * 2**20  # 20 MiB

    monkeypatch.setattr(runs.shutil, "disk_usage", lambda path: Usage)
    out = tmp_path / "r"
    assert main(["simulate", str(DEFAULT), "--out", str(out), "--trials", "10000"]) == 2
    line = _one_line(capsys.readouterr().err)
    assert "expected at least" in line and "MB free for 10000 trials of 251 samples" in line
    assert not out.exists()
    # a campaign that fits is accepted: 8 trials of 61 samples, far below 20 MiB - reserve
    assert main(["simulate", str(SHORT), "--out", str(out), "--quiet"]) == 0


def test_estimated_size_bounds_a_real_run(short_run):
    """The estimate is an upper bound of what a simulated run really writes."""
    run = RunFolder.open(short_run)
    used = sum(p.stat().st_size for p in (short_run / "trials").iterdir())
    est = runs.estimated_campaign_bytes(run.mission, run.committed_trials(), flown=False)
    assert used <= est < 4 * used


# --- a full disk in the middle of a campaign ------------------------------------------------
def test_enospc_mid_run_stops_cleanly_and_the_run_resumes(tmp_path, capsys, monkeypatch):
    out = tmp_path / "full"
    reference = tmp_path / "reference"
    assert main(["simulate", str(SHORT), "--out", str(reference), "--quiet"]) == 0
    capsys.readouterr()
    real = os.replace
    failing = {"on": True}

    def replace(src, dst):  # the write of trial 3's samples fails as write(2) would: no name
        if failing["on"] and Path(dst).name == "0003.npz":
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real(src, dst)

    monkeypatch.setattr(runs.os, "replace", replace)
    assert main(["simulate", str(SHORT), "--out", str(out), "--quiet"]) == 1
    captured = capsys.readouterr()
    line = _one_line(captured.err)
    assert line.startswith("gcs-ilc: stopped: cannot write the run folder: ")
    assert line.endswith("0003.npz: No space left on device")
    assert "gcs-ilc resume" in captured.out
    run = RunFolder.open(out)
    assert run.committed_trials() == 3
    assert run.meta["status"].startswith("stopped: cannot write")
    assert not list((out / "trials").glob(".*"))  # no temporary file left behind
    failing["on"] = False
    assert main(["resume", str(out), "--quiet"]) == 0
    a, b = RunFolder.open(out).load_state()[0], RunFolder.open(reference).load_state()[0]
    assert a.norms == b.norms and a.law_terms == b.law_terms
    np.testing.assert_array_equal(a.s, b.s)


# --- broken run folders -----------------------------------------------------------------------
def test_export_of_a_truncated_state_npz(short_run, tmp_path, capsys):
    import shutil

    broken = tmp_path / "broken"
    shutil.copytree(short_run, broken)
    state = broken / "state.npz"
    state.write_bytes(state.read_bytes()[: state.stat().st_size // 2])
    assert main(["export", str(broken), "--format", "csv", "-o", str(tmp_path / "x")]) == 2
    line = _one_line(capsys.readouterr().err)
    assert line.startswith(f"gcs-ilc: {state}: unreadable learning state (BadZipFile")
    assert main(["resume", str(broken)]) == 2
    assert "unreadable learning state" in _one_line(capsys.readouterr().err)


def test_export_of_a_truncated_trial(short_run, tmp_path, capsys):
    import shutil

    broken = tmp_path / "broken"
    shutil.copytree(short_run, broken)
    npz = broken / "trials" / "0002.npz"
    npz.write_bytes(npz.read_bytes()[:100])
    assert main(["export", str(broken), "--format", "json", "-o", str(tmp_path / "x.json")]) == 2
    assert "trial 2 is missing or unreadable" in _one_line(capsys.readouterr().err)


# --- a closed pipe (gcs-ilc ... | head) ---------------------------------------------------------
PIPE_CASES = {
    "check": ["check", str(SHORT)],
    "simulate": ["simulate", str(SHORT), "--trials", "3", "--out", "{tmp}/run"],
    "export": ["export", "{run}", "--format", "csv", "-o", "{tmp}/csv"],
    "help": ["--help"],
}


@pytest.fixture(scope="module")
def closed_pipe_runs(short_run, tmp_path_factory):
    """Every case's real ``python -m gcs_ilc.cli`` process, started together (each spends most
    of its time importing numpy and scipy, so they overlap on the cores), its stdout a pipe
    whose reader is already closed. Returns {case: (completed process, its working folder)}."""
    procs = {}
    for case, args in PIPE_CASES.items():
        tmp = tmp_path_factory.mktemp(f"pipe-{case}")
        args = [a.format(tmp=tmp, run=short_run) for a in args]
        r, w = os.pipe()
        os.close(r)  # every write to w now fails with EPIPE
        try:
            proc = subprocess.Popen(
                [sys.executable, "-m", "gcs_ilc.cli", *args],
                stdout=w,
                stderr=subprocess.PIPE,
                text=True,
                cwd=tmp,
            )
        finally:
            os.close(w)
        procs[case] = (proc, args, tmp)
    done = {}
    try:
        for case, (proc, args, tmp) in procs.items():
            _, err = proc.communicate(timeout=300)
            done[case] = (subprocess.CompletedProcess(args, proc.returncode, None, err), tmp)
    finally:
        for proc, _, _ in procs.values():
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    return done


@pytest.mark.parametrize("case", list(PIPE_CASES))
def test_a_closed_stdout_pipe_is_no_traceback(case, closed_pipe_runs):
    """The reader is gone before the first line (the worst case of `| head -1`): no
    BrokenPipeError traceback, and simulate still finishes its campaign."""
    proc, tmp_path = closed_pipe_runs[case]
    assert "Traceback" not in proc.stderr and "BrokenPipe" not in proc.stderr, proc.stderr
    assert proc.returncode in (0, 1), proc.stderr
    if case == "simulate":
        assert RunFolder.open(tmp_path / "run").meta["status"] == "done"


# --- no vehicle: nothing made -----------------------------------------------------------------
def test_a_vehicle_that_never_answers_leaves_no_run_folder(tmp_path, capsys, monkeypatch):
    """udpout to a port nobody listens on: the connection times out, exit 1, and neither
    --out nor the default runs/ folder was created."""
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "r"
    timeout = ["--set", "vehicle.connect_timeout_s=0.5"]
    assert (
        main(["fly", str(SHORT), "--connect", "udpout:127.0.0.1:9", "--out", str(out), *timeout])
        == 1
    )
    err = capsys.readouterr().err
    assert "Traceback" not in err and err.strip()
    assert not out.exists()
    assert main(["fly", str(SHORT), "--connect", "udpout:127.0.0.1:9", *timeout]) == 1
    assert not (tmp_path / "runs").exists()


@pytest.mark.parametrize(
    "case",
    [
        # the pymavlink link leaves the socket of a failed udpin bind unclosed (a ResourceWarning
        # from gcs_ilc/link/, outside this test's subject: the run folder)
        pytest.param(
            "udpin-port-in-use",
            marks=pytest.mark.filterwarnings(
                "ignore::pytest.PytestUnraisableExceptionWarning", "ignore::ResourceWarning"
            ),
        ),
        "tcp-refused",
        "no-serial-device",
    ],
)
def test_a_failed_connection_leaves_no_run_folder(case, tmp_path, capsys, monkeypatch):
    import socket

    monkeypatch.chdir(tmp_path)
    busy = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    busy.bind(("127.0.0.1", 0))
    try:
        url = {
            "udpin-port-in-use": f"udpin:127.0.0.1:{busy.getsockname()[1]}",
            "tcp-refused": "tcp:127.0.0.1:1",
            "no-serial-device": str(tmp_path / "ttyACM9") + ",57600",
        }[case]
        rc = main(["fly", str(SHORT), "--connect", url, "--set", "vehicle.connect_timeout_s=1"])
    finally:
        busy.close()
    assert rc in (1, 2)
    err = capsys.readouterr().err
    assert "Traceback" not in err and "gcs-ilc: " in err
    assert not (tmp_path / "runs").exists()


def test_mavsdk_backend_without_the_extra_says_how_to_install_it(tmp_path, capsys, monkeypatch):
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util, "find_spec", lambda name, *a: None if name == "mavsdk" else real(name, *a)
    )
    out = tmp_path / "r"
    assert main(["fly", str(SHORT), "--backend", "mavsdk", "--out", str(out)]) == 2
    line = _one_line(capsys.readouterr().err)
    assert "pip install 'gcs-ilc[mavsdk]'" in line
    assert not out.exists()


def test_an_unwritable_events_file_is_bad_input(tmp_path, capsys, read_only):
    ro = tmp_path / "ro"
    ro.mkdir()
    read_only(ro)
    out = tmp_path / "r"
    rc = main(["simulate", str(SHORT), "--out", str(out), "--events", str(ro / "e.jsonl")])
    assert rc == 2
    assert _one_line(capsys.readouterr().err).startswith("gcs-ilc: --events: expected a writable")
    assert not out.exists()


def test_resume_trials_checks_the_free_space_for_the_extension(
    short_run, tmp_path, capsys, monkeypatch
):
    import shutil

    run_dir = tmp_path / "copy"
    shutil.copytree(short_run, run_dir)

    class Usage:
        free = 20 * 2**20

    monkeypatch.setattr(runs.shutil, "disk_usage", lambda path: Usage)
    assert main(["resume", str(run_dir), "--trials", "10000"]) == 2
    line = _one_line(capsys.readouterr().err)
    assert line.startswith("gcs-ilc: resume: expected at least")
    assert "for 9992 trials of 61 samples" in line
    assert RunFolder.open(run_dir).committed_trials() == 8  # nothing flown


def test_an_oserror_that_is_not_the_disk_is_not_called_a_full_disk(tmp_path, monkeypatch):
    """Only the errors of a folder that cannot be written stop cleanly as "cannot write";
    anything else is a bug: the vehicle is held, run.json says crashed, the error propagates."""
    from gcs_ilc.link.simulated import SimulatedVehicle

    def broken(self, *a, **kw):
        raise ConnectionResetError(errno.ECONNRESET, "Connection reset by peer")

    monkeypatch.setattr(SimulatedVehicle, "fly_trial", broken)
    out = tmp_path / "r"
    with pytest.raises(ConnectionResetError):
        main(["simulate", str(SHORT), "--out", str(out), "--quiet"])
    assert RunFolder.open(out).meta["status"].startswith("crashed: ConnectionResetError")


# --- URLs the backend cannot open: refused at once ----------------------------------------
@pytest.mark.parametrize(
    ("backend", "url", "words"),
    [
        ("pymavlink", "udpout:127.0.0.1:99999", "port from 1 to 65535"),
        ("pymavlink", "udpin:0.0.0.0:0", "port from 1 to 65535"),
        ("pymavlink", "udpout://127.0.0.1:14540", "--backend mavsdk"),
        ("mavsdk", "udpout://127.0.0.1:99999", "port from 1 to 65535"),
        ("mavsdk", "udpout:127.0.0.1:14540", "a MAVSDK URL"),
    ],
)
def test_a_connection_url_the_backend_cannot_open_is_bad_input(
    backend, url, words, tmp_path, capsys, monkeypatch
):
    """Exit 2 with one line before any socket is opened (no 20 s wait for a heartbeat), and
    no run folder."""
    monkeypatch.chdir(tmp_path)
    rc = main(["fly", str(SHORT), "--backend", backend, "--connect", url])
    assert rc == 2
    line = _one_line(capsys.readouterr().err)
    assert line.startswith("--connect: expected ") and words in line and repr(url) in line
    assert not (tmp_path / "runs").exists()
