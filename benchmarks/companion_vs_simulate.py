"""How far a PX4 + companion campaign's responses are from simulate's, trial by trial.
Rerun: python benchmarks/companion_vs_simulate.py [--trials N] [--runs R]

`sitl-mock --autopilot px4` (real time, `--rt-priority 20`) and `gcs-ilc onboard` (SCHED_FIFO
10 by default) as separate processes on loopback, `gcs-ilc fly` of tests/data/short.yaml with
`transport: upload` through the companion, no faults, no yaw-rate limit (P(z) alone, as
simulate). For each valid trial: max |response - simulate's response to the same commands|
(deg), and the alignment error bound the trial measured itself.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from gcs_ilc.runs import RunFolder  # noqa: E402
from tests.onboard.companion_proc import CompanionProcess  # noqa: E402
from tests.onboard.test_upload_players import _fly, _mission, _predicted  # noqa: E402
from tests.sitl.mockproc import start_mock  # noqa: E402


def gaps(trials: int) -> list[tuple[int, bool, float, float, float]]:
    """(trial, valid, max |fly - simulate| deg, alignment bound deg, t0's phase on the mock's
    P(z) grid in ms) per trial of one campaign."""
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        mission = _mission(tmp, trials, ", rest_samples: 30, lockstep: false")
        with start_mock(
            "--autopilot", "px4", "--mission", str(mission), "--rt-priority", "20", trace=False
        ) as mock:  # fmt: skip
            comp = CompanionProcess(mock.port)
            try:
                with contextlib.redirect_stdout(io.StringIO()):
                    rc = _fly(mission, f"udpout:127.0.0.1:{comp.port}", tmp / "fly")
            finally:
                comp.cleanup()
            mock.stop()
        if rc != 0:
            raise SystemExit(f"fly exited {rc}: {mock.stderr_text()[-2000:]}")
        out = []
        for t in RunFolder.open(tmp / "fly").trials():
            if not t.valid:
                out.append((t.trial, False, float("nan"), float("nan"), float("nan")))
                continue
            d = (t.response_deg - _predicted(mission, t) + 180.0) % 360.0 - 180.0
            link = t.extra["link"]
            bound = link.get("alignment_error_deg_max", float("nan"))
            phase = link["vehicle_t0_ms"] % (1000.0 * mission_ts_s(mission))
            out.append((t.trial, True, float(np.nanmax(np.abs(d))), float(bound), phase))
        return out


def mission_ts_s(path: Path) -> float:
    from gcs_ilc.mission import load_mission

    return load_mission(path).sample_time_s


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=2)
    ap.add_argument("--runs", type=int, default=3)
    args = ap.parse_args()
    print(f"load average at start: {os.getloadavg()[0]:.1f}")
    for r in range(args.runs):
        for trial, valid, gap, bound, phase in gaps(args.trials):
            state = "valid" if valid else "INVALID"
            print(f"run {r} trial {trial} {state}: max |fly - simulate| = {gap:.4f} deg "
                  f"(alignment bound {bound:.4f} deg; t0 {phase:.0f} ms after a P(z) instant)",
                  flush=True)  # fmt: skip
    print(f"load average at end: {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
