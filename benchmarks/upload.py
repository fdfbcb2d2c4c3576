"""Upload of one 600-sample trial over loopback at 0, 10 and 20 % packet loss, pymavlink and MAVSDK.

    python benchmarks/upload.py [--quick] [--repeat R] [--loss P ...] [--first-seed S]
                                [--against OLD_TREE]

missions/default.yaml with a 60 s reference (600 samples at 10 Hz), one trial (``--trials 1``)
flown with ``vehicle.transport: upload`` in lockstep against ``sitl-mock --lockstep --loss P``
(each packet in each direction dropped with probability P, seeded; --seed differs per repeat).
Per upload, from the trial's record: the upload time (MISSION_COUNT to the final MISSION_ACK)
and the items and counts gcs-ilc sent again (both backends run gcs-ilc's mission transfer, the
MAVSDK one through MavlinkDirect); for both backends, from the mock's
counters, the MISSION_ITEM_INT it received and the MISSION_REQUEST_INT it sent per upload (600
each without loss; more when the vehicle asked again or a resent item got through; every
message is counted after the loss, so a lost one is not). Download-verify time beside it.
A trial the loss spoiled is flown again (its upload counts too). Medians over the uploads.
The mock is the ideal vehicle (``--autopilot ideal``: the mission names px4, whose upload
transport needs a player). ``--against OLD_TREE``: each flight also flown by another copy of the
repository's gcs_ilc (the mock stays this checkout's), old and new in turns, one table each,
with the 1-min load beside each row.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
from benchmarks.mockproc import start_mock  # noqa: E402

DEFAULT = ROOT / "missions" / "default.yaml"
N_SAMPLES = 600
LOSSES = (0.0, 0.1, 0.2)


def mission_600(tmp: Path) -> Path:
    text = DEFAULT.read_text()
    old = "  waypoints: [[0, 0], [5, 30], [10, 30], [15, -20], [25, 0]]"
    assert old in text
    path = tmp / "upload600.yaml"
    path.write_text(text.replace(old, "  waypoints: [[0, 0], [20, 30], [40, -20], [59.9, 0]]"))
    return path


def fly_once(
    mission: Path, backend: str, loss: float, seed: int, tmp: Path, tree: Path | None = None
) -> dict:
    stats_file = tmp / "stats.json"
    stats_file.unlink(missing_ok=True)
    mock, port = start_mock(
        [
            "--lockstep",
            "--autopilot",
            "ideal",
            "--mission",
            mission,
            "--loss",
            loss,
            "--seed",
            seed,
            "--stats-file",
            stats_file,
            "--playback-rate-hz",
            "3000" if backend == "pymavlink" else "1000",
        ]
    )
    try:
        url = f"udpout://127.0.0.1:{port}" if backend == "mavsdk" else f"udpout:127.0.0.1:{port}"
        out = tmp / f"up-{backend}-{loss}-{seed}-{'new' if tree is None else 'old'}"
        done = subprocess.run(
            [
                sys.executable,
                "-m",
                "gcs_ilc.cli",
                "fly",
                str(mission),
                "--connect",
                url,
                "--backend",
                backend,
                "--out",
                str(out),
                "--quiet",
                "--trials",
                "1",
                "--set",
                "vehicle.transport=upload",
                "--set",
                "vehicle.lockstep=true",
            ],
            capture_output=True,
            text=True,
            cwd=ROOT if tree is None else tree,
            env=None if tree is None else {**os.environ, "PYTHONPATH": str(tree)},
            timeout=600,
        )
    finally:
        mock.terminate()
        mock.wait()
    stats = json.loads(stats_file.read_text()) if stats_file.exists() else {}
    links = []
    for p in sorted((out / "trials").glob("*.json")) if out.exists() else ():
        link = json.loads(p.read_text()).get("link", {})
        if "upload_s" in link:
            links.append(link)
    if not links:
        raise RuntimeError(f"no upload recorded (exit {done.returncode}): {done.stderr[-200:]}")
    uploads = len(links)
    return dict(
        exit=done.returncode,
        load=os.getloadavg()[0],
        uploads=links,
        items_rx=stats.get("rx_msg_MISSION_ITEM_INT", 0),
        requests_tx=stats.get("tx_msg_MISSION_REQUEST_INT", 0),
        n_uploads=uploads,
    )


def measure(
    repeat: int, backends, against: Path | None = None, losses=LOSSES, first_seed: int = 1
) -> dict:
    """{side: rows}; side "new" (this checkout) and, with ``against``, "old", flown in turns."""
    sides = {"new": None} if against is None else {"new": None, "old": against}
    rows = {side: [] for side in sides}
    with tempfile.TemporaryDirectory() as tmpdir:
        tmp = Path(tmpdir)
        mission = mission_600(tmp)
        for backend in backends:
            for loss in losses:
                runs = {side: [] for side in sides}
                # every seed flown, whatever the last did
                for seed in range(first_seed, first_seed + repeat):
                    order = list(sides) if seed % 2 else list(sides)[::-1]
                    for side in order:
                        try:
                            runs[side].append(
                                fly_once(mission, backend, loss, seed, tmp, sides[side])
                            )
                        except (RuntimeError, subprocess.TimeoutExpired) as exc:
                            rows[side].append(dict(backend=backend, loss=loss, error=str(exc)))
                for side in sides:
                    if runs[side]:
                        row = _row(backend, loss, runs[side])
                        row["flights"] = f"{sum(r['exit'] == 0 for r in runs[side])}/{repeat}"
                        row["seeds"] = f"{first_seed}-{first_seed + repeat - 1}"
                        rows[side].append(row)
    return rows


def _row(backend: str, loss: float, runs: list) -> dict:
    ups = [u for r in runs for u in r["uploads"]]
    n_up = sum(r["n_uploads"] for r in runs)
    return dict(
        backend=backend,
        loss=loss,
        uploads=n_up,
        upload_s=statistics.median(u["upload_s"] for u in ups),
        upload_max=max(u["upload_s"] for u in ups),
        verify_s=statistics.median(u.get("verify_s", float("nan")) for u in ups),
        resent=(
            statistics.median(u["upload_resent"] for u in ups)
            if all("upload_resent" in u for u in ups)
            else None
        ),
        items_rx=sum(r["items_rx"] for r in runs) / n_up,
        requests_tx=sum(r["requests_tx"] for r in runs) / n_up,
        exits=sorted({r["exit"] for r in runs}),
        load=[round(r["load"], 1) for r in runs],
    )


def table(rows) -> str:
    out = [
        "| backend | loss | seeds | flights completed | uploads | upload: median (max) | "
        "sent again by gcs-ilc (median) | "
        "items the vehicle received per upload | item requests it sent per upload | "
        "download-verify | fly exit | 1-min load |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        head = f"| {r['backend']} | {100 * r['loss']:.0f} % |"
        if "error" in r:
            err = r["error"][:160].replace(chr(10), " ")
            out.append(f"{head} | failed: {err} | | | | | | | | |")
            continue
        resent = "-" if r["resent"] is None else f"{r['resent']:.0f}"
        out.append(
            f"{head} {r['seeds']} | {r['flights']} | {r['uploads']} | {r['upload_s'] * 1e3:.0f} ms "
            f"({r['upload_max'] * 1e3:.0f} ms) "
            f"| {resent} | {r['items_rx']:.0f} | {r['requests_tx']:.0f} | "
            f"{r['verify_s'] * 1e3:.0f} ms | {','.join(map(str, r['exits']))} | "
            f"{', '.join(map(str, r['load']))} |"
        )
    return "\n".join(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="one flight per case")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--backend", action="append", choices=("pymavlink", "mavsdk"))
    ap.add_argument("--loss", action="append", type=float, help="default 0, 0.1 and 0.2")
    ap.add_argument("--first-seed", type=int, default=1, help="seeds from this one (default 1)")
    ap.add_argument("--against", type=Path, help="another copy of the repository (old code)")
    args = ap.parse_args(argv)
    backends = args.backend or ["pymavlink", "mavsdk"]
    against = None if args.against is None else args.against.resolve()
    losses = tuple(args.loss) if args.loss else LOSSES
    rows = measure(1 if args.quick else args.repeat, backends, against, losses, args.first_seed)
    for side, side_rows in rows.items():
        if len(rows) > 1:
            print(f"\n{side} ({'this checkout' if side == 'new' else against}):\n")
        print(table(side_rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
