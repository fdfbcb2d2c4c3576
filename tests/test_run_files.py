"""Every file of a run folder is private to its owner (0600), the raw .tlog included."""

from __future__ import annotations

import os
import stat
import subprocess
import tempfile
from pathlib import Path

from gcs_ilc.link.tlog import TlogWriter
from gcs_ilc.mission import load_mission
from gcs_ilc.runs import PENDING_OWNER, PendingRun, remove_abandoned_pending

SHORT = Path(__file__).parent / "data" / "short.yaml"


def test_a_tlog_is_created_0600_whatever_the_umask(tmp_path):
    old = os.umask(0o022)
    try:
        path = tmp_path / "0000.tlog"
        w = TlogWriter(path)
        w.write(b"\xfd\x00", outgoing=True, time_s=1.0)
        w.close()
    finally:
        os.umask(old)
    assert stat.S_IMODE(path.stat().st_mode) == 0o600


def _dead_pid() -> int:
    proc = subprocess.Popen(["true"])  # exits at once: a pid no process has any more
    proc.wait()
    return proc.pid


def test_pending_folders_of_killed_processes_are_removed_and_no_other(tmp_path):
    """A gcs-ilc killed before its vehicle answered leaves its pending mission folder behind;
    the next PendingRun removes it, and only it: not a live process's, not one without owner."""
    dead = tmp_path / "gcs-ilc-pending-dead"
    live = tmp_path / "gcs-ilc-pending-live"
    unowned = tmp_path / "gcs-ilc-pending-unowned"
    other = tmp_path / "not-ours"
    for folder in (dead, live, unowned, other):
        folder.mkdir()
        (folder / "mission.yaml").write_text("x: 1\n")
    (dead / PENDING_OWNER).write_text(f"{_dead_pid()}\n")
    (live / PENDING_OWNER).write_text(f"{os.getppid()}\n")
    (other / PENDING_OWNER).write_text(f"{_dead_pid()}\n")
    assert remove_abandoned_pending(tmp_path) == [dead]
    assert not dead.exists() and live.exists() and unowned.exists() and other.exists()


def test_a_pending_run_owns_its_folder_and_removes_it_once_created(tmp_path, monkeypatch):
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "tmp"))
    (tmp_path / "tmp").mkdir()
    leftover = tmp_path / "tmp" / "gcs-ilc-pending-leftover"
    leftover.mkdir()
    (leftover / PENDING_OWNER).write_text(f"{_dead_pid()}\n")
    pending = PendingRun(tmp_path / "run", load_mission(SHORT), {})
    file = pending.mission_file()
    assert not leftover.exists()
    assert (file.parent / PENDING_OWNER).read_text() == f"{os.getpid()}\n"
    assert load_mission(file) == load_mission(SHORT)
    pending.created()
    assert not file.parent.exists()
    assert (tmp_path / "run" / "mission.yaml").is_file()
