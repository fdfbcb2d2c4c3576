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


def test_a_created_run_keeps_the_mission_the_mock_flew_made_once(tmp_path, monkeypatch):
    """The run's mission.yaml is the pending file the embedded mock was started from, byte for
    byte, and the mission is turned into YAML once for both (it is 30 ms of start-up)."""
    import gcs_ilc.runs as runs
    from gcs_ilc.mission import mission_to_yaml

    calls = []

    def counted(mission):
        calls.append(mission)
        return mission_to_yaml(mission)

    monkeypatch.setattr(runs, "mission_to_yaml", counted)
    pending = PendingRun(tmp_path / "run", load_mission(SHORT), {"command": "fly"})
    flown = pending.mission_file().read_bytes()
    run = pending.created(autopilot="px4")
    assert (run.path / "mission.yaml").read_bytes() == flown
    assert len(calls) == 1
    assert runs.RunFolder.open(run.path).meta["autopilot"] == "px4"
    # a mission changed after the pending file was written is written anew
    other = PendingRun(tmp_path / "run2", load_mission(SHORT), {"command": "fly"})
    other.mission_file()
    other.mission = load_mission(SHORT, ["name=renamed"])
    run2 = other.created()
    assert (run2.path / "mission.yaml").read_text() == mission_to_yaml(other.mission)
    assert "renamed" in (run2.path / "mission.yaml").read_text()
