"""Real-time fidelity of the stream transport: send-time jitter and alignment on the vehicle clock.

    python benchmarks/realtime.py [--quick] [--trials N]

``sitl-mock`` in real time (no lockstep; the ideal personality, which echoes the setpoint each
step used in POSITION_TARGET_LOCAL_NED) and ``gcs-ilc fly tests/data/short.yaml --connect``
with ``vehicle.transport: stream`` at Ts = 100 ms (10 Hz) and 20 ms (50 Hz), each once on the
machine as it is and once with one more process spinning (``python -c 'while 1: pass'``, which
takes a whole core of the two). From every trial's telemetry log (.tlog):

- send jitter: each setpoint's send time (the log's stamp, written just before the send)
  against the trial's drift-free schedule t_0 + k Ts, t_0 fitted as the earliest; median, p99
  and max over all trials' samples;
- alignment on the vehicle clock: the echo the vehicle sent at step t_0 + k Ts (its
  time_boot_ms) against command k: samples whose step used another command (a late or early
  setpoint) and the largest |time_boot_ms[k] - time_boot_ms[0] - k Ts| of the recorded samples.
"""

from __future__ import annotations

import argparse
import math
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
from benchmarks.mockproc import start_mock  # noqa: E402

MISSION = ROOT / "tests" / "data" / "short.yaml"


def read_tlog(path: Path):
    """(send times of setpoints, [(time_boot_ms, yaw_deg) of echoes])."""
    from pymavlink import mavutil

    log = mavutil.mavlink_connection(str(path))
    sends, echoes = [], []
    while True:
        m = log.recv_match()
        if m is None:
            break
        kind = m.get_type()
        if kind == "SET_POSITION_TARGET_LOCAL_NED":
            sends.append(m._timestamp)
        elif kind == "POSITION_TARGET_LOCAL_NED":
            echoes.append((m.time_boot_ms, math.degrees(m.yaw)))
    return np.array(sends), echoes


def fly_case(ts_s: float, trials: int, busy: bool, tmp: Path, repeat: int = 1) -> dict:
    outs = [fly_once(ts_s, trials, busy, tmp) for _ in range(repeat)]
    return summarise(outs, ts_s, busy)


def fly_once(ts_s: float, trials: int, busy: bool, tmp: Path) -> Path:
    mock, port = start_mock(["--mission", MISSION, "--sample-time-s", ts_s])
    spinner = None
    try:
        if busy:
            spinner = subprocess.Popen([sys.executable, "-c", "while 1: pass"])
        out = tmp / f"rt-{time.monotonic_ns()}"
        rest = max(10, round(1.0 / ts_s))  # 1 s at rest (the plant settles well within)
        cmd = [
            sys.executable,
            "-m",
            "gcs_ilc.cli",
            "fly",
            str(MISSION),
            "--connect",
            f"udpout:127.0.0.1:{port}",
            "--out",
            str(out),
            "--quiet",
            "--trials",
            str(trials),
        ]
        for s in (
            "vehicle.transport=stream",
            "vehicle.lockstep=false",
            f"sample_time_s={ts_s}",
            f"vehicle.rest_samples={rest}",
        ):
            cmd += ["--set", s]
        done = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
        if done.returncode != 0 and not list((out / "trials").glob("*.tlog")):
            raise RuntimeError(f"fly exit {done.returncode}: {done.stderr[-300:]}")
        # a campaign stopped by invalid trials (exit 1) still has their timing to show
    finally:
        if spinner is not None:
            spinner.kill()
            spinner.wait()
        mock.terminate()
        mock.wait()
    return out


def summarise(outs, ts_s: float, busy: bool) -> dict:
    from gcs_ilc.runs import RunFolder

    late, misapplied, grid_dev, n_total, invalid = [], 0, 0.0, 0, 0
    ts_ms = ts_s * 1000.0
    for out, t in ((o, t) for o in outs for t in RunFolder.open(o).trials()):
        if not (out / "trials" / f"{t.trial:04d}.tlog").exists():
            continue
        n = len(t.command_deg)
        n_total += n
        invalid += not t.valid
        sends, echoes = read_tlog(out / "trials" / f"{t.trial:04d}.tlog")
        sends = sends[-n:]  # the trial's setpoints close the log
        k = np.arange(sends.size)
        offset = sends - k * ts_s
        late.extend((offset - offset.min()) * 1e3)
        vt = np.asarray(t.vehicle_time_ms, dtype=float)
        ok = vt >= 0
        if ok.any():
            grid_dev = max(
                grid_dev,
                float(
                    np.max(
                        np.abs(
                            vt[ok]
                            - vt[ok][0]
                            - (np.flatnonzero(ok) - np.flatnonzero(ok)[0]) * ts_ms
                        )
                    )
                ),
            )
        by_time = dict(echoes)
        for i in range(n):
            echo = by_time.get(round(vt[0] + i * ts_ms)) if vt[0] >= 0 else None
            cmd_deg = float(t.command_deg[i])
            if echo is None or abs((echo - cmd_deg + 180.0) % 360.0 - 180.0) > 1e-3:
                misapplied += 1
    late = np.asarray(late)
    return dict(
        ts_ms=ts_ms,
        busy=busy,
        samples=n_total,
        invalid=invalid,
        median=float(np.median(late)),
        p99=float(np.percentile(late, 99)),
        max=float(late.max()),
        misapplied=misapplied,
        grid_dev=grid_dev,
    )


def measure(trials: int, repeat: int = 1, rates_hz=(10, 50)):
    rows = []
    with tempfile.TemporaryDirectory() as tmpdir:
        for ts_s in (1.0 / r for r in rates_hz):
            for busy in (False, True):
                try:
                    rows.append(fly_case(ts_s, trials, busy, Path(tmpdir), repeat))
                except RuntimeError as exc:
                    rows.append(dict(ts_ms=round(ts_s * 1e3, 6), busy=busy, error=str(exc)))
    return rows


def table(rows) -> str:
    out = [
        "| rate | other load | samples (trials invalid) | send late: median | p99 | max | "
        "samples not applied at their step (or not reported) | "
        "max vehicle-clock deviation from the grid |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        rate = f"{1000 / r['ts_ms']:.0f} Hz"
        load = "+ 1 spinning process" if r["busy"] else "as it was"
        if "error" in r:
            out.append(
                f"| {rate} | {load} | failed: {r['error'][:160].replace(chr(10), ' ')} | | | | | |"
            )
            continue
        out.append(
            f"| {rate} | {load} | {r['samples']} ({r['invalid']}) | {r['median']:.2f} ms | "
            f"{r['p99']:.2f} ms | {r['max']:.2f} ms | {r['misapplied']} | {r['grid_dev']:.0f} ms |"
        )
    return "\n".join(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="2 trials per case")
    ap.add_argument("--trials", type=int, default=4, help="trials per flight")
    ap.add_argument("--repeat", type=int, default=1, help="flights per case (samples pooled)")
    ap.add_argument("--rate-hz", type=int, action="append", help="10 and 50 unless given")
    args = ap.parse_args(argv)
    rates = tuple(args.rate_hz or (10, 50))
    print(table(measure(2 if args.quick else args.trials, args.repeat, rates)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
