"""Run one gcs-ilc command and kill -9 itself at the N-th write of a run-folder file.

    python benchmarks/crash_child.py N MODE -- gcs-ilc-args...

MODE ``before`` dies just before the N-th file is written, ``torn`` half-way through writing
its temporary file (what power loss or a kill mid-write leaves), ``after`` right after its
rename. Used by benchmarks/reliability.py (kill points in "writing") and tests/reliability.
"""

from __future__ import annotations

import os
import signal
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> int:
    n, mode = int(sys.argv[1]), sys.argv[2]
    assert sys.argv[3] == "--" and mode in ("before", "torn", "after")
    import gcs_ilc.runs as runs

    real = runs._atomic_write
    count = [0]

    def die(path):
        print(
            f"crash_child: kill -9 at write {n} {mode} {Path(path).name}",
            file=sys.stderr,
            flush=True,
        )
        os.kill(os.getpid(), signal.SIGKILL)

    def write(path, data):
        count[0] += 1
        if count[0] == n:
            if mode == "before":
                die(path)
            if mode == "torn":
                path = Path(path)
                with open(path.parent / f".{path.name}.torn", "wb") as f:
                    f.write(data[: len(data) // 2])
                    f.flush()
                    os.fsync(f.fileno())
                die(path)
        real(path, data)
        if count[0] == n:
            die(path)

    runs._atomic_write = write
    from gcs_ilc.cli import main as cli_main

    return cli_main(sys.argv[4:])


if __name__ == "__main__":
    raise SystemExit(main())
