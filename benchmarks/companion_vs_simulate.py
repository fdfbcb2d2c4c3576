"""How far a PX4 + companion campaign's responses are from simulate's, trial by trial.
Rerun: python benchmarks/companion_vs_simulate.py [--trials N] [--runs R]

`sitl-mock --autopilot px4` (real time, `--rt-priority 20`) and `gcs-ilc onboard` (SCHED_FIFO
10 by default) as separate processes on loopback, `gcs-ilc fly` of tests/data/short.yaml with
`transport: upload` through the companion, no faults, no yaw-rate limit (P(z) alone, as
simulate). For each valid trial: max |response - simulate's response to the same commands|
(deg); the trial's own alignment bound (`alignment_error_deg_max`, what the ground station
measured); how late its setpoints arrived after their grid times (the mock's trace, vehicle
clock); ``dy``, that measured timing error propagated through the plant, and what is left
after it, against the bound tests/onboard/fidelity.py derives (alignment + float32 wire +
the input before its 25 s window).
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

from gcs_ilc.link.simulated import as_float32_rad_deg  # noqa: E402
from gcs_ilc.runs import RunFolder  # noqa: E402
from tests.onboard.companion_proc import CompanionProcess  # noqa: E402
from tests.onboard.fidelity import trial_arrivals  # noqa: E402
from tests.onboard.test_fly_equals_simulate import trial_gaps  # noqa: E402
from tests.onboard.test_upload_players import _fly, _mission  # noqa: E402
from tests.sitl.mockproc import start_mock  # noqa: E402


def gaps(trials: int) -> list[dict]:
    """One dict per trial of one campaign (see the module docstring)."""
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        mission = _mission(tmp, trials, ", rest_samples: 30, lockstep: false")
        with start_mock(
            "--autopilot", "px4", "--mission", str(mission), "--rt-priority", "20"
        ) as mock:
            comp = CompanionProcess(mock.port)
            try:
                with contextlib.redirect_stdout(io.StringIO()):
                    rc = _fly(mission, f"udpout:127.0.0.1:{comp.port}", tmp / "fly")
            finally:
                comp.cleanup()
            mock.stop()
        if rc != 0:
            raise SystemExit(f"fly exited {rc}: {mock.stderr_text()[-2000:]}")
        trace = mock.trace()
        out = []
        for t in RunFolder.open(tmp / "fly").trials():
            if not t.valid:
                out.append({"trial": t.trial, "valid": False})
                continue
            link = t.extra["link"]
            t0, n = float(link["vehicle_t0_ms"]), len(t.command_deg)
            residual, bound, timing, gap = trial_gaps(mission, t, trace)
            c = np.asarray(t.command_deg, dtype=float)
            cmd = c + ((as_float32_rad_deg(c) - c + 180.0) % 360.0 - 180.0)
            arrived = np.array(trial_arrivals(trace, t0, 100.0, cmd))
            late = arrived - (t0 + 100.0 * np.arange(n))
            out.append({
                "trial": t.trial, "valid": True, "gap": gap, "own": link["alignment_error_deg_max"],
                "late_max": link["player_command_late_ms_max"], "arrival": late,
                "dy": timing, "residual": residual, "bound": bound, "phase": t0 % 100.0,
                "one_way": link["alignment_timing_one_way_ms"],
                "unc": link["alignment_t0_uncertainty_ms"],
            })  # fmt: skip
        return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=2)
    ap.add_argument("--runs", type=int, default=3)
    args = ap.parse_args()
    print(f"load average at start: {os.getloadavg()[0]:.1f}")
    for r in range(args.runs):
        for g in gaps(args.trials):
            if not g["valid"]:
                print(f"run {r} trial {g['trial']} INVALID", flush=True)
                continue
            a = g["arrival"]
            own = "within" if g["gap"] <= g["own"] else "OUTSIDE"
            fits = "yes" if g["residual"] <= g["bound"] else "NO"
            print(
                f"run {r} trial {g['trial']}: max |fly - simulate| {g['gap']:.4f} deg, own "
                f"alignment bound {g['own']:.4f} deg ({own}, ratio {g['gap'] / g['own']:.2f}; "
                f"timing {g['unc']:.1f} ms, one-way {g['one_way']:.2f} ms); setpoints arrived "
                f"{a.min():.2f} .. {a.max():.2f} ms after the grid (median {np.median(a):.2f}; "
                f"sent at most {g['late_max']:.0f} ms late); |dy| {g['dy']:.4f} deg; "
                f"|fly - simulate - dy| {g['residual']:.5f} <= {g['bound']:.5f} deg: {fits}; "
                f"t0 {g['phase']:.0f} ms after an instant",
                flush=True,
            )
    print(f"load average at end: {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
