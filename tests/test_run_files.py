"""Every file of a run folder is private to its owner (0600), the raw .tlog included."""

from __future__ import annotations

import os
import stat

from gcs_ilc.link.tlog import TlogWriter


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
