"""``gcs-ilc fly`` run as the program (the embedded sitl-mock on loopback, real processes): when
it has exited, its run folder is whole and no process it started is left. It ends without the
interpreter's teardown (cli._exit_without_teardown), which relies on every file being closed
when the command returns: ``python -X dev`` keeps the teardown and says so of any left open."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from gcs_ilc.runs import RunFolder

ROOT = Path(__file__).resolve().parent.parent
DEFAULT = ROOT / "missions" / "default.yaml"
TRIALS = 2  # the default mission's first two trials: px4 personality, takeoff, stream, lockstep

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="Linux subreaper")


#: Runs argv[1:] as a child subreaper (Linux): a process the command started and did not wait
#: for is left to us when the command exits, alive or a zombie, and found by waitpid
_SUBREAPER = """
import ctypes, json, os, subprocess, sys
PR_SET_CHILD_SUBREAPER = 36
assert ctypes.CDLL(None, use_errno=True).prctl(PR_SET_CHILD_SUBREAPER, 1) == 0
done = subprocess.run(sys.argv[1:], capture_output=True, text=True)
left = []
while True:
    try:
        pid, _ = os.waitpid(-1, 0)  # one alive is waited for: it dies with its parent
    except ChildProcessError:
        break
    left.append(pid)
print(json.dumps({"rc": done.returncode, "out": done.stdout, "err": done.stderr, "left": left}))
"""


def _fly(tmp_path: Path, *python_flags: str) -> tuple[dict, Path]:
    """``python -m gcs_ilc.cli fly`` (the program: main() without arguments) of the default
    mission; its exit status, output and the processes it left behind."""
    out = tmp_path / "run"
    cmd = [sys.executable, *python_flags, "-m", "gcs_ilc.cli", "fly", str(DEFAULT)]
    cmd += ["--trials", str(TRIALS), "--out", str(out)]
    helper = [sys.executable, "-c", _SUBREAPER, *cmd]
    done = subprocess.run(helper, capture_output=True, text=True, cwd=ROOT, timeout=120, check=True)
    return json.loads(done.stdout), out


def _assert_whole(out: Path) -> None:
    meta = json.loads((out / "run.json").read_text())
    assert meta["status"] == "done" and meta["autopilot"] == "px4"
    for trial in range(TRIALS):
        for ext in ("json", "npz", "tlog"):
            assert (out / "trials" / f"{trial:04d}.{ext}").stat().st_size > 0
    run = RunFolder.open(out)
    assert run.committed_trials() == TRIALS
    state, _progress = run.load_state()  # state.npz, whole
    assert state.iteration == TRIALS and len(state.norms) == TRIALS


def test_after_fly_exits_its_run_folder_is_whole_and_the_mock_is_gone(tmp_path):
    done, out = _fly(tmp_path)
    assert done["rc"] == 0, done["err"]
    assert f"done: {TRIALS} trials learned from" in done["out"]
    assert done["left"] == []  # the mock had exited, and was waited for, before gcs-ilc ended
    _assert_whole(out)


def test_fly_leaves_no_file_open_for_the_teardown_it_skips(tmp_path):
    done, out = _fly(tmp_path, "-X", "dev", "-W", "always::ResourceWarning")
    assert done["rc"] == 0, done["err"]
    assert "ResourceWarning" not in done["err"], done["err"]
    assert done["left"] == []
    _assert_whole(out)


def test_closing_a_udp_link_wakes_its_reader(monkeypatch):
    """close() stops the UDP reader at once: here its idle select would last 30 s, past
    close()'s 1 s join, unless close() woke it; its wake-up pipe is closed with it."""
    import select as real_select
    import threading

    from gcs_ilc.link import pymavlink_link
    from gcs_ilc.link.mav import mavutil

    class LongSelect:
        @staticmethod
        def select(r, w, x, timeout=None):
            return real_select.select(r, w, x, 30.0)

    monkeypatch.setattr(pymavlink_link, "select", LongSelect)
    link = pymavlink_link.PymavlinkLink("udpin:127.0.0.1:0", transport="stream")
    link._conn = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=255)
    reader = threading.Thread(target=link._reader, daemon=True)
    link._threads.append(reader)
    reader.start()
    while link._reader_wake is None:  # the reader is in its loop
        reader.join(0.01)
    wake = link._reader_wake
    link.close()
    assert not reader.is_alive()
    assert link._reader_wake is None
    for fd in wake:
        with pytest.raises(OSError):
            os.fstat(fd)
