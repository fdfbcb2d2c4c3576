"""The .tlog's durability: each trial's raw traffic is on disk, whole, before the trial is
committed, with one fsync of the file per trial (the writer's close), not two.

Counted, not timed: ``os.fsync`` is wrapped to record which file each call syncs (its path
through /proc/self/fd) and how many bytes it held then."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

from gcs_ilc.cli import main
from gcs_ilc.link.tlog import TlogWriter, read_tlog
from tests.sitl.mockproc import start_mock

ROOT = Path(__file__).resolve().parents[2]
SHORT = ROOT / "tests" / "data" / "short.yaml"
PACKET = bytes([0xFE, 2, 0, 1, 1, 0, 7, 7, 0, 0])  # a v1 frame of 2 payload bytes: 10 B

pytestmark = pytest.mark.skipif(
    not sys.platform.startswith("linux"), reason="names an fd's file through /proc/self/fd"
)


def _counting_fsync(monkeypatch) -> list[tuple[str, int]]:
    """``os.fsync`` recording ``(path, size)`` of every file (or directory) it syncs."""
    synced: list[tuple[str, int]] = []
    fsync = os.fsync

    def counting(fd):
        synced.append((os.readlink(f"/proc/self/fd/{fd}"), os.fstat(fd).st_size))
        fsync(fd)

    monkeypatch.setattr(os, "fsync", counting)
    return synced


def test_flush_hands_the_records_to_the_file_and_close_syncs_them_once(tmp_path, monkeypatch):
    synced = _counting_fsync(monkeypatch)
    path = tmp_path / "t.tlog"
    w = TlogWriter(path, clock=lambda: 1.0)
    try:
        for _ in range(3):
            w.write(PACKET, outgoing=True)
        w.flush()
        assert path.stat().st_size == 3 * (8 + len(PACKET))  # a reader sees every record
        assert synced == []  # not synced yet: that is close's, once
        w.write_received([(2.0, PACKET)])  # what the reader thread records after the flush
    finally:
        w.close()
    assert synced == [(str(path), 4 * (8 + len(PACKET)))]
    assert [p for _, p in read_tlog(path)] == [PACKET] * 4
    w.write(PACKET, outgoing=False)  # ignored once closed
    w.flush()
    w.close()
    assert len(synced) == 1 and path.stat().st_size == 4 * (8 + len(PACKET))


@pytest.mark.sitl
def test_each_flown_trial_tlog_is_synced_once_whole_before_its_commit(tmp_path, monkeypatch):
    trials = 3
    mock = start_mock("--lockstep", "--mission", str(SHORT), trace=False)
    out = tmp_path / "run"
    try:
        synced = _counting_fsync(monkeypatch)
        args = ["fly", str(SHORT), "--connect", mock.url_for_pymavlink, "--out", str(out)]
        args += ["--quiet", "--trials", str(trials), "--set", "vehicle.lockstep=true"]
        assert main([*args, "--set", "ilc.compensator=none"]) == 0
    finally:
        mock.stop()
    for k in range(trials):
        tlog = out / "trials" / f"{k:04d}.tlog"
        assert tlog.is_file() and not tlog.with_name(tlog.name + ".partial").exists()
        mine = [i for i, (p, _) in enumerate(synced) if p == f"{tlog}.partial"]
        # once, under its partial name, holding every byte the committed file has
        assert len(mine) == 1, f"trial {k}: its .tlog synced {len(mine)} times"
        assert synced[mine[0]][1] == tlog.stat().st_size > 0
        assert len(list(read_tlog(tlog))) > 0
        # before its commit: the rename, then the trial's .npz, .json and state.npz
        npz = [i for i, (p, _) in enumerate(synced) if Path(p).name.startswith(f".{k:04d}.npz.")]
        assert len(npz) == 1 and mine[0] < npz[0], (k, mine, npz)
