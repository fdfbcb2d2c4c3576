"""Reliability figures: the fault matrix, kill -9 at seeded points, the soak; writes RELIABILITY.md.

    python benchmarks/reliability.py kill [--points 50] [--seed 1] [--jobs 2]
    python benchmarks/reliability.py matrix [--quick] [--jobs 2]
    python benchmarks/reliability.py soak [--trials 1000]
    python benchmarks/reliability.py transfer --against OLD_TREE [--repeat 2] [--seeds 1,2]
    python benchmarks/reliability.py render

Each part stores its results in benchmarks/results/reliability-PART.json and then rewrites
RELIABILITY.md from every stored part, so parts can be rerun one at a time. Every run is a real
``gcs-ilc`` process against a real ``sitl-mock`` process over UDP on 127.0.0.1.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import json
import os
import platform
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
RESULTS = ROOT / "benchmarks" / "results"
SHORT = ROOT / "tests" / "data" / "short.yaml"
DEFAULT = ROOT / "missions" / "default.yaml"
BIN = Path(sys.executable).parent
GCS = (
    [str(BIN / "gcs-ilc")] if (BIN / "gcs-ilc").exists() else [sys.executable, "-m", "gcs_ilc.cli"]
)
# 400 rest samples leave the plant within ~1e-16 of rest, so a trial flown after a fresh mock
# (resume) and one flown after the previous trial start from the same state to float32 precision
TIGHT_REST = ["--set", "vehicle.rest_samples=400"]


def machine() -> str:
    cpus = os.cpu_count()
    mem = ""
    try:
        kb = int(
            next(line for line in open("/proc/meminfo") if line.startswith("MemTotal")).split()[1]
        )
        mem = f", {kb / 2**20:.0f} GiB"
    except (OSError, StopIteration, ValueError):
        pass
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    cpu = platform.processor() or platform.machine()
    return f"{cpu}, {cpus} cores{mem}, load {load:.1f} (1-min average, when recorded)"


def _state(run_dir: Path):
    from gcs_ilc.runs import RunFolder

    return RunFolder.open(run_dir).load_state()


def same_outcome(a_dir: Path, b_dir: Path) -> tuple[bool, str]:
    """The resumed run's final learning state equals the uninterrupted run's (float32 wire)."""
    (a, _), (b, _) = _state(a_dir), _state(b_dir)
    if a.iteration != b.iteration:
        return False, f"learned {b.iteration} trials, expected {a.iteration}"
    if a.law_terms != b.law_terms or a.converged != b.converged:
        return False, "law terms or convergence differ"
    ds = float(np.max(np.abs(a.s - b.s)))
    dn = float(np.max(np.abs(np.subtract(a.norms, b.norms)) / np.maximum(1e-12, np.abs(a.norms))))
    if ds > 1e-6 or dn > 1e-7:
        return False, f"max |ds| = {ds:.3g} deg, max relative |dnorm| = {dn:.3g}"
    return True, f"max |ds| = {ds:.2g} deg"


def trusted_files_ok(run_dir: Path, resumed: bool) -> tuple[bool, str]:
    """No file a reader would trust is half-written: run.json, state.npz and every trial file
    under its own name (``NNNN.npz``/``.json``, committed or not) load; a flight in progress is
    only ever ``NNNN.tlog.partial``. After the resume, nothing under a trial's own name is past
    the commit point (the interrupted flight's files were set aside as ``.interrupted-K``)."""
    from gcs_ilc.runs import RunFolder

    try:
        run = RunFolder.open(run_dir)
        n = run.committed_trials()
        run.trials()
        for p in sorted((run_dir / "trials").glob("[0-9]*.json")):
            if ".interrupted-" not in p.name:
                run.load_trial(int(p.name.split(".")[0]))
    except Exception as exc:  # noqa: BLE001 - any failure to read is the finding
        return False, f"unreadable: {exc}"
    stray = []
    for p in (run_dir / "trials").iterdir():
        if p.name.startswith(".") or ".interrupted-" in p.name or p.name.endswith(".partial"):
            continue
        if resumed and int(p.name.split(".")[0]) >= n:
            stray.append(p.name)
    return (not stray), (f"uncommitted files under trusted names: {stray}" if stray else "")


# ------------------------------------------------------------------------- kill -9 points
def _phase_at_kill(events: Path) -> str:
    last = "before any event"
    try:
        for line in events.read_text().splitlines():
            d = json.loads(line)
            if d["event"] == "phase":
                last = d["phase"]
            elif d["event"] == "trial":
                last = "learning/writing (trial ended)"
            elif d["event"] == "samples":
                last = "flying"
    except (OSError, ValueError, KeyError):
        pass
    return last


def _kill_one(point: dict, work: Path, trials: int, reference: Path) -> dict:
    run = work / f"p{point['index']:02d}"
    events = work / f"p{point['index']:02d}.events"
    args = [
        "fly",
        str(SHORT),
        "--trials",
        str(trials),
        "--out",
        str(run),
        "--quiet",
        "--events",
        str(events),
        *TIGHT_REST,
    ]
    if point["kind"] == "time":
        cmd = GCS + args
    else:
        cmd = [
            sys.executable,
            str(ROOT / "benchmarks" / "crash_child.py"),
            str(point["write"]),
            point["mode"],
            "--",
            *args,
        ]
    t0 = time.monotonic()
    proc = subprocess.Popen(
        cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, start_new_session=True
    )
    if point["kind"] == "time":
        # at_s after the first event (the `connecting` phase; "startup" points: after the
        # process started), so that points fall in the campaign whatever the import time
        if point.get("from") != "startup":
            while proc.poll() is None and not (events.exists() and events.stat().st_size):
                time.sleep(0.01)
        try:
            proc.wait(point["at_s"])
        except subprocess.TimeoutExpired:
            os.kill(proc.pid, signal.SIGKILL)
    err = proc.communicate()[1]
    killed = proc.returncode == -signal.SIGKILL
    out = dict(
        point,
        killed=killed,
        killed_after_s=round(time.monotonic() - t0, 2),
        phase=_phase_at_kill(events) if killed else "ended before the kill",
    )
    if killed and point["kind"] == "write":
        name = next((x.split()[-1] for x in err.splitlines() if x.startswith("crash_child:")), "?")
        name = "NNNN" + name[4:] if name[:4].isdigit() else name
        out["phase"] = f"writing {name} ({point['mode']}; during {out['phase']})"
    if not killed and proc.returncode != 0:
        out.update(held=False, detail=f"fly exited {proc.returncode}: {err.strip()[-200:]}")
        return out
    out["status_after_kill"] = None
    if (run / "run.json").exists():
        from gcs_ilc.runs import RunFolder

        rf = RunFolder.open(run)
        out["status_after_kill"] = rf.status
        ok, why = trusted_files_ok(run, resumed=False)
        if not ok:
            out.update(held=False, detail=why)
            return out
        again = GCS + ["resume", str(run), "--quiet"]
        out["recovery"] = "resume"
    else:
        out["recovery"] = "fly again (no run folder)"
        again = GCS + args
    res = subprocess.run(again, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    if res.returncode != 0:
        out.update(
            held=False,
            detail=f"{out['recovery']} exited {res.returncode}: {res.stderr.strip()[-300:]}",
        )
        return out
    ok, why = same_outcome(reference, run)
    ok2, why2 = trusted_files_ok(run, resumed=True)
    kept = sorted(p.name for p in (run / "trials").glob("*.interrupted-*"))
    out.update(held=ok and ok2, detail=why if ok else why, set_aside=kept)
    if not ok2:
        out["detail"] = why2
    return out


def part_kill(opts) -> dict:
    work = Path(tempfile.mkdtemp(prefix="gcs-ilc-kill-"))
    reference = work / "reference"
    ref_events = work / "reference.events"
    subprocess.run(
        GCS
        + [
            "fly",
            str(SHORT),
            "--trials",
            str(opts.trials),
            "--out",
            str(reference),
            "--quiet",
            "--events",
            str(ref_events),
            *TIGHT_REST,
        ],
        check=True,
        stdout=subprocess.DEVNULL,
    )
    elapsed = [json.loads(x)["elapsed_s"] for x in ref_events.read_text().splitlines()]
    ref_wall = elapsed[-1] - elapsed[0]  # from `connecting` to the end
    writes = 3 + 3 * opts.trials + 1  # mission.yaml, run.json, run.json running, 3/trial, done
    rng = random.Random(opts.seed)
    points = []
    for i in range(opts.points):
        if i % 10 == 0:
            points.append(
                dict(
                    index=i,
                    kind="time",
                    at_s=round(rng.uniform(0.3, 3.0), 2),
                    **{"from": "startup"},
                )
            )
        elif i % 2 == 0:
            points.append(dict(index=i, kind="time", at_s=round(rng.uniform(0.0, ref_wall), 2)))
        else:
            points.append(
                dict(
                    index=i,
                    kind="write",
                    write=rng.randint(1, writes),
                    mode=rng.choice(("before", "torn", "after")),
                )
            )
    results = []
    with cf.ThreadPoolExecutor(opts.jobs) as ex:
        for r in ex.map(lambda p: _kill_one(p, work, opts.trials, reference), points):
            print(
                f"kill {r['index']:2d} {r['kind']:5s} {r.get('at_s', r.get('write'))!s:>6} "
                f"{r.get('mode', ''):6s} phase={r['phase']:32s} "
                f"{'held' if r['held'] else 'FAILED'} {r.get('detail', '')}",
                flush=True,
            )
            results.append(r)
    shutil.rmtree(work, ignore_errors=True)
    return dict(
        trials=opts.trials,
        seed=opts.seed,
        reference_wall_s=round(ref_wall, 1),
        points=results,
        machine=machine(),
        command=f"python benchmarks/reliability.py kill --points {opts.points} "
        f"--seed {opts.seed} --trials {opts.trials}",
    )


# ------------------------------------------------------------------------- the fault matrix
def _mock(args: list[str]):
    from tests.sitl.mockproc import start_mock

    return start_mock(*args)


def _code_version() -> str:
    """The commit the cell ran on (``+`` when the tree had uncommitted changes)."""
    try:
        head = subprocess.run(
            ["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(ROOT), "status", "--porcelain", "--untracked-files=no", "gcs_ilc"],
            capture_output=True,
            text=True,
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "?"
    return head + ("+" if dirty else "")


def _fly_cell(cell: dict, work: Path, tree: Path | None = None, tag: str = "") -> dict:
    """One cell: an external sitl-mock with the cell's faults, gcs-ilc fly against it.
    ``tree``: another copy of the repository whose ``gcs_ilc`` the gcs-ilc process imports
    (PYTHONPATH; the mock stays this checkout's). ``tag``: added to the run folder's name (a
    cell flown more than once)."""
    from tests.sitl.mockproc import start_mock

    mission = str(cell.get("mission", DEFAULT))
    out = work / (cell["name"].replace(" ", "_").replace("/", "-").replace(",", "") + tag)
    mock_args = [
        "--lockstep",
        "--mission",
        mission,
        "--seed",
        str(cell.get("seed", 1)),
        *cell.get("mock", []),
    ]
    args = [
        "fly",
        mission,
        "--out",
        str(out),
        "--quiet",
        "--trials",
        str(cell["trials"]),
        "--set",
        "vehicle.lockstep=true",
        "--set",
        f"vehicle.transport={cell['transport']}",
        "--backend",
        cell.get("backend", "pymavlink"),
        *cell.get("fly", []),
    ]
    events = out.parent / (out.name + ".events")
    args += ["--events", str(events)]
    t0 = time.monotonic()
    # what the cell's processes import, before anything else changes it
    code = _code_version() if tree is None else _tree_version(tree)
    stats = {}
    mock = start_mock(*mock_args, trace=False, ready_timeout_s=120)
    try:
        url = (
            mock.url_for_pymavlink
            if cell.get("backend", "pymavlink") == "pymavlink"
            else mock.url_for_mavsdk
        )
        proc = subprocess.Popen(
            GCS + args + ["--connect", url],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
            env=None if tree is None else {**os.environ, "PYTHONPATH": str(tree)},
        )
        if cell.get("restart_mock_after_trial") is not None:
            # kill -9 the mock once trial K is committed (the vehicle is resting for K+1),
            # then start a new one on the same port: a vehicle that lost power and came back
            mark = out / "trials" / f"{cell['restart_mock_after_trial']:04d}.npz"
            while proc.poll() is None and not mark.exists():
                time.sleep(0.02)
            if proc.poll() is None:
                time.sleep(0.3)
                mock.proc.kill()
                mock.stop()
                time.sleep(cell.get("restart_gap_s", 2.0))
                mock = start_mock(
                    *mock_args, "--port", str(mock.port), trace=False, ready_timeout_s=120
                )
        try:
            _, err = proc.communicate(timeout=cell.get("timeout_s", 900))
        except subprocess.TimeoutExpired:
            proc.kill()
            _, err = proc.communicate()
            err += "\n(timed out)"
    finally:
        try:
            stats = mock.stop() or {}
        except Exception:  # noqa: BLE001 - the stats are a bonus
            stats = {}
    wall = time.monotonic() - t0
    res = dict(
        cell,
        rc=proc.returncode,
        wall_s=round(wall, 1),
        reason=err.strip().splitlines()[-1][:200] if err.strip() else "",
    )
    res.pop("mock", None)
    res["mock_args"] = " ".join(cell.get("mock", []))
    if (out / "run.json").exists():
        from gcs_ilc.runs import RunFolder

        run = RunFolder.open(out)
        trials = run.trials()
        res["flown"] = len(trials)
        res["invalid"] = sum(not t.valid for t in trials)
        # why trials were flown again (the first few distinct reasons)
        reasons = list(dict.fromkeys(str(t.reason)[:120] for t in trials if not t.valid))
        res["invalid_reasons"] = reasons[:3]
        res["norms"] = [t.error_norm for t in trials if t.valid]
        res["missing_samples"] = int(
            sum(int(np.sum(~np.isfinite(t.response_deg))) for t in trials if t.valid)
        )
        res["time_split_s"] = _time_split(events, out, wall)
        res["transfer"] = _transfer_per_trial(out)
    res["code"] = code
    res["load_1min"] = round(os.getloadavg()[0], 1)
    res["outages"] = stats.get("outages", 0)
    res["dropped"] = stats.get("tx_dropped_loss", 0) + stats.get("rx_dropped_loss", 0)
    return res


def _tree_version(tree: Path) -> str:
    """The commit another copy of the repository was taken from (its ``COMMIT`` file, as
    ``transfer --against`` asks for), else its folder name."""
    f = tree / "COMMIT"
    return f.read_text().strip() if f.exists() else tree.name


#: What each trial's mission transfer recorded (its ``link`` stats, upload_mission)
TRANSFER_KEYS = (
    "upload_s",
    "verify_s",
    "upload_resent",
    "upload_restarts",
    "upload_requests_absorbed",
    "upload_retry_s",
    "upload_retry_wait_s",
    "verify_retry_wait_s",
    "verify_restarts",
)


def _transfer_per_trial(out: Path) -> list[dict]:
    """Each trial's mission upload and verifying download: times, items sent again, restarts."""
    rows = []
    for p in sorted((out / "trials").glob("[0-9]*.json")):
        try:
            link = json.loads(p.read_text()).get("link", {})
        except (OSError, ValueError):
            continue
        rows.append({k: link[k] for k in TRANSFER_KEYS if k in link})
    return rows


def _time_split(events: Path, out: Path, wall_s: float) -> dict:
    """Where a cell's campaign spent its wall time, from its events and trial files: resting
    (the first rest is the ``arming`` phase), the upload transport's mission upload and
    verifying download (each trial's ``link.upload_s``, ``link.verify_s``), the rest of
    ``flying`` (a trial's playback or stream), and the rest of the cell's ``wall_s``
    (starting the mock, gcs-ilc's start-up and connect, learning and writing between trials)."""
    split = {"rest": 0.0, "upload": 0.0, "verify": 0.0, "fly": 0.0, "other": 0.0}
    try:
        marks = [
            (d["elapsed_s"], d.get("phase", d["event"]))
            for d in map(json.loads, events.read_text().splitlines())
            if d["event"] in ("phase", "trial", "end")
        ]
    except (OSError, ValueError, KeyError):
        return {}
    for (a, name), (b, _) in zip(marks, marks[1:], strict=False):
        key = {"arming": "rest", "resting": "rest", "flying": "fly"}.get(name, "other")
        split[key] += b - a
    for p in sorted((out / "trials").glob("[0-9]*.json")):
        try:
            link = json.loads(p.read_text()).get("link", {})
        except (OSError, ValueError):
            continue
        split["upload"] += link.get("upload_s", 0.0)
        split["verify"] += link.get("verify_s", 0.0)
    split["fly"] -= split["upload"] + split["verify"]
    split["other"] = wall_s - sum(v for k, v in split.items() if k != "other")
    return {k: round(v, 1) for k, v in split.items()}


def matrix_cells(quick: bool, every_value: bool = False) -> list[dict]:
    """The full matrix, or (``quick``) the subset that fits a loaded machine: one seed, 3
    trials, the harder value of each fault (``every_value``: every value of each fault)."""
    trials = 3 if quick else 6
    cells = []

    def add(name, transport="upload", mock=(), fly=(), seeds=(1,), full_only=False, **kw):
        if quick and full_only and not every_value:
            return
        if transport == "upload" and "--autopilot" not in mock:
            # px4/ardupilot fly the upload transport through an onboard player that runs in
            # real time (docs/onboard-players.md); the ideal vehicle has one built in
            mock = ["--autopilot", "ideal", *mock]
        for s in seeds:
            cells.append(
                dict(
                    name=f"{name} [{transport}, seed {s}]",
                    fault=name,
                    transport=transport,
                    mock=list(mock),
                    fly=list(fly),
                    seed=s,
                    trials=trials,
                    timeout_s=kw.pop("timeout_s", 900),
                    **kw,
                )
            )

    seeds = (1,) if quick else (1, 2)
    for transport in ("upload", "stream"):
        add("loss-free", transport)
        for loss in (0.05, 0.2, 0.4):
            add(
                f"loss {loss:.0%}",
                transport,
                ["--loss", str(loss)],
                seeds=seeds,
                full_only=loss == 0.05,
            )
        for lat in (50, 200):
            add(
                f"latency {lat} ms + jitter {lat // 4} ms",
                transport,
                ["--latency-ms", str(lat), "--jitter-ms", str(lat // 4)],
                full_only=lat == 50,
            )
        add(
            "latency 200 ms + jitter 50 ms + loss 5%",
            transport,
            ["--latency-ms", "200", "--jitter-ms", "50", "--loss", "0.05"],
        )
        # default mission, vehicle clock (trial records of loss-free runs): upload on the ideal
        # vehicle rests 0-20.1 s, trial 0 flies 20.2-45.3 s, rest until 67.3 s, trial 1 flies
        # 67.4-92.4 s; stream on px4 takes off until ~8 s, trial 0 flies 27.8-52.8 s, rest
        # until 75 s, trial 1 flies 75.1-100.1 s
        rest_s = 50 if transport == "upload" else 62
        trial1_s = 75 if transport == "upload" else 85
        # an outage on a slow link: the step budgets and retries sized from the measured round
        # trip must still wait the outage out (the lockstep clock positions are as above)
        lat200 = ["--latency-ms", "200", "--jitter-ms", "50"]
        add(
            "outage 5 s mid-trial at latency 200 ms + jitter 50 ms",
            transport,
            [*lat200, "--outage", "32,5"],
            full_only=True,
        )
        add(
            "outage 20 s during rest at latency 200 ms + jitter 50 ms",
            transport,
            [*lat200, "--outage", f"{rest_s},20"],
            full_only=True,
        )
        if transport == "upload":
            add(
                "outage 5 s during upload at latency 200 ms + jitter 50 ms",
                transport,
                [*lat200, "--outage", "20.1,5"],
                full_only=True,
            )
        for dur in (0.5, 5, 20):
            add(
                f"outage {dur} s mid-trial",
                transport,
                ["--outage", f"32,{dur}"],
                full_only=dur != 5,
            )
            add(
                f"outage {dur} s during rest",
                transport,
                ["--outage", f"{rest_s},{dur}"],
                full_only=dur != 20,
            )
            if transport == "upload":  # the clock stands at 20.1 s while trial 0 is uploaded
                add(
                    f"outage {dur} s during upload",
                    transport,
                    ["--outage", f"20.1,{dur}"],
                    full_only=dur != 5,
                )
        add("pilot takeover", transport, ["--takeover-at-s", str(trial1_s)])
        add("vehicle reboot (time_boot_ms reset)", transport, ["--reboot-at-s", str(trial1_s)])
        add("mock killed and restarted", transport, restart_mock_after_trial=0)
    add("mavsdk: loss-free", "upload", backend="mavsdk")
    add("mavsdk: loss 5%", "upload", ["--loss", "0.05"], backend="mavsdk", full_only=True)
    add("mavsdk: outage 5 s mid-trial", "upload", ["--outage", "32,5"], backend="mavsdk")
    add(
        "mavsdk: vehicle reboot (time_boot_ms reset)",
        "upload",
        ["--reboot-at-s", "75"],
        backend="mavsdk",
    )
    takeoff = ["--set", "vehicle.start=takeoff", "--set", "vehicle.takeoff_altitude_m=3"]
    for ap in ("px4", "ardupilot"):
        add(f"{ap}: loss-free", "stream", ["--autopilot", ap], takeoff)
        add(f"{ap}: loss 20%", "stream", ["--autopilot", ap, "--loss", "0.2"], takeoff)
        add(f"{ap}: loss 40%", "stream", ["--autopilot", ap, "--loss", "0.4"], takeoff)
        add(
            f"{ap}: latency 200 ms + jitter 50 ms + loss 5%",
            "stream",
            ["--autopilot", ap, "--latency-ms", "200", "--jitter-ms", "50", "--loss", "0.05"],
            takeoff,
        )
        add(
            f"{ap}: outage 5 s",
            "stream",
            ["--autopilot", ap, "--outage", "32,5"],
            takeoff,
            full_only=True,
        )
    return cells


def part_matrix(opts) -> dict:
    work = Path(tempfile.mkdtemp(prefix="gcs-ilc-matrix-"))
    cells = matrix_cells(opts.quick, opts.every_value)
    if opts.only:
        cells = [c for c in cells if any(o in c["name"] for o in opts.only)]
    if opts.skip:
        cells = [c for c in cells if not any(o in c["name"] for o in opts.skip)]
    results = []
    stored = (_load("matrix") or {}).get("cells", [])
    if opts.resume:  # the cells a run cut short did not get to
        done = {c["name"] for c in stored}
        cells = [c for c in cells if c["name"] not in done]

    def kept() -> list[dict]:
        """The stored cells this run has not rerun (yet): --only adds to them, and a run cut
        short keeps the stored results of the cells it did not get to. Read again at each
        write, so that two runs of other cells side by side keep each other's."""
        if not (opts.only or opts.resume):
            return []
        now = (_load("matrix") or {}).get("cells", [])
        rerun = {r["name"] for r in results}
        return [c for c in now if c["name"] not in rerun]

    with cf.ThreadPoolExecutor(opts.jobs) as ex:
        for r in ex.map(lambda c: _fly_cell(c, work), cells):
            print(
                f"{r['name']:60s} rc={r['rc']} {r['wall_s']:7.1f} s "
                f"flown={r.get('flown', 0)} invalid={r.get('invalid', 0)} {r['reason'][:80]} "
                f"{r.get('time_split_s', '')}",
                flush=True,
            )
            results.append(r)
            # every finished cell is kept, so a run cut short still reports what it measured
            partial = dict(
                cells=kept() + results,
                machine=machine(),
                quick=opts.quick,
                partial=True,
                command=_matrix_command(opts),
            )
            (RESULTS / "reliability-matrix.json").write_text(json.dumps(partial, indent=1))
    shutil.rmtree(work, ignore_errors=True)
    results = kept() + results
    return dict(
        cells=results,
        machine=machine(),
        quick=opts.quick,
        command=_matrix_command(opts),
    )


def _matrix_command(opts) -> str:
    return (
        "python benchmarks/reliability.py matrix"
        + (" --quick" if opts.quick else "")
        + (" --every-value" if opts.every_value else "")
    )


# ------------------------------------------------------------------------- mission transfer A/B
def part_transfer(opts) -> dict:
    """The quick matrix's upload cell at ``--loss`` (ideal vehicle, 3 trials, the default
    mission), flown with another copy of the repository's gcs_ilc (``--against``, with a
    ``COMMIT`` file naming its commit) and with this one side by side, ``--repeat`` times per
    seed: each trial's mission upload and verify time, items sent again and restarts."""
    work = Path(tempfile.mkdtemp(prefix="gcs-ilc-transfer-"))
    other = opts.against.resolve()
    name = "loss-free [upload" if opts.loss == 0 else f"loss {opts.loss:.0%} [upload"
    cells = [c for c in matrix_cells(True, True) if c["name"].startswith(name)]
    if not cells:
        raise SystemExit(f"no quick matrix cell named {name!r}")
    runs = []
    with cf.ThreadPoolExecutor(2) as ex:
        for k in range(opts.repeat):
            for seed in opts.seeds:
                cell = dict(
                    cells[0], seed=seed, name=cells[0]["name"].replace("seed 1", f"seed {seed}")
                )
                pair = (
                    [("old", other), ("new", None)]
                    if k % 2 == 0
                    else [("new", None), ("old", other)]
                )
                futures = [
                    (side, ex.submit(_fly_cell, cell, work, tree, f"-{side}-{k}"))
                    for side, tree in pair
                ]
                for side, f in futures:
                    r = dict(f.result(), side=side, repeat=k)
                    up = [t.get("upload_s", 0.0) for t in r.get("transfer", [])]
                    print(
                        f"{side} {r['code']} seed {seed}: rc={r['rc']} {r['wall_s']:.0f} s, "
                        f"uploads {[round(u, 1) for u in up]} s",
                        flush=True,
                    )
                    runs.append(r)
    shutil.rmtree(work, ignore_errors=True)
    seeds = ",".join(map(str, opts.seeds))
    return dict(
        runs=runs,
        loss=opts.loss,
        machine=machine(),
        command=f"python benchmarks/reliability.py transfer --against OLD_TREE --loss {opts.loss} "
        f"--repeat {opts.repeat} --seeds {seeds}",
    )


# ------------------------------------------------------------------------- soak
def part_soak(opts) -> dict:
    """``opts.trials`` lockstep trials in one campaign (short mission, upload): wall time per
    trial and the gcs-ilc process's resident memory, sampled from /proc while it flies."""
    work = Path(tempfile.mkdtemp(prefix="gcs-ilc-soak-"))
    out = work / "soak"
    events = work / "events.jsonl"
    cmd = GCS + [
        "fly",
        str(SHORT),
        "--trials",
        str(opts.trials),
        "--out",
        str(out),
        "--quiet",
        "--events",
        str(events),
        "--set",
        "ilc.compensator=none",
    ]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    rss = []  # (events written so far, resident kB) every 2 s
    while proc.poll() is None:
        try:
            status = Path(f"/proc/{proc.pid}/status").read_text()
            kb = int(next(x for x in status.splitlines() if x.startswith("VmRSS")).split()[1])
            n = sum(1 for _ in open(events)) if events.exists() else 0
            rss.append((n, kb))
        except (OSError, StopIteration, ValueError):
            pass
        time.sleep(2.0)
    err = proc.communicate()[1]
    ends = [
        json.loads(x)["elapsed_s"]
        for x in events.read_text().splitlines()
        if json.loads(x)["event"] == "trial"
    ]
    per = np.diff(ends)
    tenth = max(1, len(per) // 10)
    du = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    res = dict(
        trials=opts.trials,
        rc=proc.returncode,
        reason=err.strip()[-200:],
        trials_done=len(ends),
        per_trial_first_tenth_s=round(float(np.median(per[:tenth])), 4) if per.size else None,
        per_trial_last_tenth_s=round(float(np.median(per[-tenth:])), 4) if per.size else None,
        # after a tenth of the trials (the imports and first allocations are done)
        rss_first_kb=next((kb for n, kb in rss if n >= 6 * len(ends) // 10), None),
        rss_series=rss[:: max(1, len(rss) // 50)],
        rss_last_kb=rss[-1][1] if rss else None,
        rss_max_kb=max(k for _, k in rss) if rss else None,
        run_folder_mb=round(du / 1e6, 1),
        machine=machine(),
        command=f"python benchmarks/reliability.py soak --trials {opts.trials}",
    )
    shutil.rmtree(work, ignore_errors=True)
    return res


# ------------------------------------------------------------------------- RELIABILITY.md
def _load(part: str):
    p = RESULTS / f"reliability-{part}.json"
    return json.loads(p.read_text()) if p.exists() else None


def render() -> str:
    from benchmarks.reliability_md import render_markdown

    parts = {p: _load(p) for p in ("matrix", "matrix-before", "kill", "soak", "transfer")}
    order = {c["name"]: i for i, c in enumerate(matrix_cells(False) + matrix_cells(True, True))}
    for name in ("matrix", "matrix-before"):
        if parts[name]:  # in the matrix's order, whatever order --only and --resume ran them in
            parts[name]["cells"].sort(key=lambda c: order.get(c["name"], len(order)))
    return render_markdown(parts)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    sub = ap.add_subparsers(dest="part", required=True)
    k = sub.add_parser("kill")
    k.add_argument("--points", type=int, default=50)
    k.add_argument("--seed", type=int, default=1)
    k.add_argument("--trials", type=int, default=4)
    k.add_argument("--jobs", type=int, default=2)
    m = sub.add_parser("matrix")
    m.add_argument("--quick", action="store_true", help="one seed, 4 trials per cell")
    m.add_argument(
        "--every-value",
        action="store_true",
        help="with --quick: every value of each fault (one seed, 3 trials a cell)",
    )
    m.add_argument("--only", action="append", help="cells whose name contains this (repeat)")
    m.add_argument("--skip", action="append", help="not the cells whose name contains this")
    m.add_argument(
        "--resume", action="store_true", help="only the cells not in the stored results yet"
    )
    m.add_argument("--jobs", type=int, default=2)
    s = sub.add_parser("soak")
    s.add_argument("--trials", type=int, default=1000)
    t = sub.add_parser("transfer")
    t.add_argument("--against", type=Path, required=True, help="another copy of the repository")
    t.add_argument("--loss", type=float, default=0.2)
    t.add_argument("--repeat", type=int, default=2)
    t.add_argument("--seeds", type=lambda v: [int(x) for x in v.split(",")], default=[1, 2])
    sub.add_parser("render")
    opts = ap.parse_args()
    RESULTS.mkdir(parents=True, exist_ok=True)
    if opts.part != "render":
        parts = {"kill": part_kill, "matrix": part_matrix, "soak": part_soak}
        res = {**parts, "transfer": part_transfer}[opts.part](opts)
        (RESULTS / f"reliability-{opts.part}.json").write_text(json.dumps(res, indent=1) + "\n")
    (ROOT / "RELIABILITY.md").write_text(render())
    print(f"wrote {ROOT / 'RELIABILITY.md'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
