"""Regenerate the run folders under tests/data/run-folders/ from tests/data/short.yaml.

    python tests/data/make_runs.py

``short-design1``: Table 1's design 1; ``short-tilc``: traditional ILC (compensator none).
Both simulated with ``gcs-ilc simulate`` for 8 trials (noise-free, eq. (20) plant).
"""

from __future__ import annotations

import contextlib
import shutil
import sys
from pathlib import Path

from gcs_ilc.cli import main

HERE = Path(__file__).resolve().parent
MISSION = HERE / "short.yaml"
RUNS = {
    "short-design1": [],
    "short-tilc": ["--set", "ilc.compensator=none"],
}
TRIALS = 8


def make_runs(root: Path = HERE / "run-folders") -> list[Path]:
    out = []
    for name, extra in RUNS.items():
        path = root / name
        if path.exists():
            shutil.rmtree(path)
        with contextlib.chdir(HERE):  # relative paths in run.json
            code = main(
                ["simulate", MISSION.name, "--out", str(path.relative_to(HERE)), "--quiet"]
                + ["--trials", str(TRIALS)]
                + extra
            )
        if code != 0:
            raise SystemExit(f"simulate {name}: exit {code}")
        out.append(path)
    return out


if __name__ == "__main__":
    for p in make_runs():
        print(p)
    sys.exit(0)
