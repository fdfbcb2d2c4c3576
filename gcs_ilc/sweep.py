"""``gcs-ilc sweep``: the same mission simulated over a grid of ``--set`` overrides, in
parallel over the machine's cores.

``--grid key=v1,v2,...`` or ``--grid key=a..b`` (integers, inclusive) gives one key's values;
the grid is the product of all of them, in the order given (the last key varies fastest).
Each point is a ``gcs-ilc simulate`` with those overrides, run in a worker process
(concurrent.futures.ProcessPoolExecutor). Its trials stay in memory (a run folder's durable,
fsync'd commit per trial is what a vehicle needs, not a sweep: on a shared disk it took most
of the wall time); ``--keep-runs`` writes each point's full run folder under ``DIR/runs/``
instead. Results
are collected in grid order, whatever order the workers finish in, and every simulation is
seeded by its mission alone: the tables and figure are the same for a grid at any ``--jobs``.

Written to DIR: ``sweep.csv`` (one row per simulation), ``summary.csv`` (one row per value of
the keys other than seeds: runs, median / mean / std / min / max of the final error, median
trial of first convergence), ``error-norms-overlay.png`` (median error norm per trial of each
group with its min-max band).
"""

from __future__ import annotations

import csv
import datetime as _dt
import itertools
import math
import os
import re
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gcs_ilc.errors import GcsIlcError, LinkError, MissionError, SafetyAbort
from gcs_ilc.runs import RunFolder

_KEY = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*$")
_RANGE = re.compile(r"^\s*(-?\d+)\s*\.\.\s*(-?\d+)\s*$")
MAX_POINTS = 10_000


@dataclass(frozen=True)
class Point:
    index: int
    values: tuple  # ((key, value text), ...)

    @property
    def overrides(self) -> list[str]:
        return [f"{k}={v}" for k, v in self.values]

    @property
    def name(self) -> str:
        body = "-".join(f"{k.split('.')[-1]}={v}" for k, v in self.values)
        return f"{self.index:04d}-" + re.sub(r"[^A-Za-z0-9=._-]", "_", body)[:80]


@dataclass(frozen=True)
class Outcome:
    point: Point
    status: str  # done / stopped: ...
    norms: tuple  # error norm of every valid trial
    first_convergence: int | None  # trial whose convergence first updated the law
    run_dir: str  # relative to the sweep folder

    @property
    def final_error(self) -> float:
        return self.norms[-1] if self.norms else math.nan


def parse_grid(items) -> list[tuple[str, list[str]]]:
    """``["a.b=1,2", "c=1..3"]`` -> [("a.b", ["1", "2"]), ("c", ["1", "2", "3"])]; a bad
    item is a ValueError saying what was expected."""
    grid = []
    for item in items:
        key, sep, raw = item.partition("=")
        key = key.strip()
        if not sep or not _KEY.match(key) or not raw.strip():
            raise ValueError(f"--grid: expected dotted.key=v1,v2 or dotted.key=a..b, got {item!r}")
        m = _RANGE.match(raw)
        if m:
            lo, hi = int(m.group(1)), int(m.group(2))
            if hi < lo:
                raise ValueError(f"--grid: expected an increasing range a..b, got {raw!r}")
            values = [str(v) for v in range(lo, hi + 1)]
        else:
            values = [v.strip() for v in raw.split(",")]
            if any(not v for v in values):
                raise ValueError(f"--grid: expected values separated by commas, got {raw!r}")
        if key in (k for k, _ in grid):
            raise ValueError(f"--grid: expected each key once, got {key!r} twice")
        grid.append((key, values))
    n = math.prod(len(v) for _, v in grid)
    if n > MAX_POINTS:
        raise ValueError(f"--grid: expected at most {MAX_POINTS} simulations, got {n}")
    return grid


def grid_points(grid) -> list[Point]:
    keys = [k for k, _ in grid]
    combos = itertools.product(*(v for _, v in grid))
    return [Point(i, tuple(zip(keys, c, strict=True))) for i, c in enumerate(combos)]


class InMemoryRun(RunFolder):
    """A run whose trials and learning state stay in memory; only the files written before
    learning (identified_model.json, auto_compensator.json, identification/) go to ``path``."""

    def __init__(self, path, mission, meta):
        super().__init__(path, mission, meta)
        Path(path).mkdir(parents=True, exist_ok=True)
        self._trials: list = []
        self._state = None

    def write_meta(self) -> None:
        pass

    def tlog_path(self, trial: int, partial: bool = False):
        return None

    def set_aside_uncommitted(self) -> list:
        return []  # no trial files: nothing an interrupted flight could have left

    def commit_trial(self, result, state, progress) -> None:
        self._trials.append(result)
        self._state = (state, progress)

    def save_state(self, state, progress) -> None:
        self._state = (state, progress)

    def load_state(self):
        return self._state

    def trials(self):
        return list(self._trials)


def design_key(mission) -> tuple:
    """Everything ``laws.build_design`` reads from a mission (model, sitl.plant, ilc,
    sample_time_s, the reference's length), so that the points of a grid that differ only in
    what the design does not read (a seed, the noise) share one design: with
    ``ilc.noise_robust`` the design's edge-rule choice costs more than a simulation."""
    r = np.asarray(mission.reference, dtype=float)
    return (
        mission.model,
        mission.sitl.plant,
        mission.ilc,
        mission.sample_time_s,
        mission.n_samples,
        r.tobytes(),
    )


_DESIGNS: dict = {}  # per process: design_key -> Design (a forked worker starts empty)


def cached_design(mission):
    from gcs_ilc.laws import build_design

    key = design_key(mission)
    if key not in _DESIGNS:
        _DESIGNS[key] = build_design(mission)
    return _DESIGNS[key]


def simulate_point(
    mission_path: str, base_overrides, point: Point, root: str, trials, keep_runs: bool = False
):
    """One simulation, as ``gcs-ilc simulate`` runs it, quietly (a worker's job)."""
    from gcs_ilc.campaign import run_campaign
    from gcs_ilc.cli import _simulated_link
    from gcs_ilc.identification import prepare_campaign
    from gcs_ilc.laws import learning_law
    from gcs_ilc.mission import load_mission

    mission = load_mission(mission_path, [*base_overrides, *point.overrides])
    rel = Path("runs") / point.name
    meta = {
        "command": "simulate",
        "name": mission.name,
        "mission_source": str(mission_path),
        "overrides": [*base_overrides, *point.overrides],
        "sweep_point": point.index,
    }
    if keep_runs:
        run = RunFolder.create(Path(root) / rel, mission, meta)
    else:
        run = InMemoryRun(Path(root) / rel, mission, meta)
    link = _simulated_link(mission)
    status = "done"
    try:
        prepare_campaign(run, link, None, None)
        law = learning_law(run.mission, cached_design(run.mission))
        run_campaign(run, link, law, trials=trials)
    except (SafetyAbort, LinkError, GcsIlcError) as exc:
        status = f"stopped: {exc}"
        run.set_status(status)
    valid = [t for t in run.trials() if t.valid]
    first = next((t.trial for t in valid if t.law_updated), None)
    if first is None:
        first = next((t.trial for t in valid if t.converged), None)
    shown = str(rel) if keep_runs else ""
    return Outcome(point, status, tuple(t.error_norm for t in valid), first, shown)


def run_points(mission_path, base_overrides, points, root, trials, jobs: int, keep_runs=False):
    """Every point's Outcome, in grid order."""
    args = [
        (str(mission_path), list(base_overrides), p, str(root), trials, keep_runs) for p in points
    ]
    # imported before the workers fork, so that they start with them loaded
    import gcs_ilc.campaign  # noqa: F401
    import gcs_ilc.cli  # noqa: F401
    import gcs_ilc.link.simulated  # noqa: F401

    if jobs <= 1:
        return [simulate_point(*a) for a in args]
    with worker_pool(jobs) as pool:
        chunk = max(1, len(args) // (4 * jobs))
        return list(pool.map(simulate_point, *zip(*args, strict=True), chunksize=chunk))


THREAD_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
"""Each worker's BLAS and OpenMP pools get one thread: N workers on N cores, not N x N threads
(validating 80 points took 41 s of CPU with the default pools, 15 s with one thread each)."""


def _limit_threads() -> None:
    """Worker initialiser: one BLAS/OpenMP thread (threadpoolctl acts on the libraries already
    loaded; the variables cover any loaded later)."""
    from threadpoolctl import threadpool_limits

    for var in THREAD_VARS:
        os.environ[var] = "1"
    threadpool_limits(limits=1)


def worker_pool(jobs: int) -> ProcessPoolExecutor:
    """The sweep's worker processes, one BLAS thread each: forked (starting with the parent's
    imports) and limited in the initialiser, every worker started at once."""
    import multiprocessing

    ctx = multiprocessing.get_context("fork")
    pool = ProcessPoolExecutor(max_workers=jobs, mp_context=ctx, initializer=_limit_threads)
    list(pool.map(_noop, range(jobs)))
    return pool


def _noop(_):
    return None


def worker_threads() -> dict:
    """A worker's view of its thread limits (for the tests): the variables and the
    threadpoolctl report."""
    from threadpoolctl import threadpool_info

    out = {var: os.environ.get(var) for var in THREAD_VARS}
    out["pools"] = [p.get("num_threads") for p in threadpool_info()]
    return out


def _group_key(point: Point) -> tuple:
    return tuple((k, v) for k, v in point.values if not k.split(".")[-1].endswith("seed"))


def summarise(outcomes) -> list[dict]:
    """One row per group (the non-seed keys' values), in grid order."""
    groups: dict[tuple, list[Outcome]] = {}
    for o in outcomes:
        groups.setdefault(_group_key(o.point), []).append(o)
    rows = []
    for key, members in groups.items():
        final = np.array([o.final_error for o in members], dtype=float)
        ok = final[np.isfinite(final)]
        firsts = [o.first_convergence for o in members if o.first_convergence is not None]
        rows.append(
            {
                "group": key,
                "runs": len(members),
                "stopped": sum(o.status != "done" for o in members),
                "median": float(np.median(ok)) if ok.size else math.nan,
                "mean": float(np.mean(ok)) if ok.size else math.nan,
                "std": float(np.std(ok, ddof=1)) if ok.size > 1 else 0.0,
                "min": float(np.min(ok)) if ok.size else math.nan,
                "max": float(np.max(ok)) if ok.size else math.nan,
                "first_convergence": float(np.median(firsts)) if firsts else math.nan,
                "members": members,
            }
        )
    return rows


def format_table(rows) -> list[str]:
    keys = [k for k, _ in rows[0]["group"]] if rows and rows[0]["group"] else ["(all)"]
    head = "  ".join(f"{k:>24s}" for k in keys)
    lines = [
        f"{head}  runs  final |e|: median       mean        std        min        max"
        "  first conv. (median trial)"
    ]
    for r in rows:
        vals = [v for _, v in r["group"]] or ["all"]
        cells = "  ".join(f"{v:>24s}" for v in vals)
        stopped = f" ({r['stopped']} stopped)" if r["stopped"] else ""
        lines.append(
            f"{cells}  {r['runs']:4d}  {r['median']:17.6g} {r['mean']:10.4g} {r['std']:10.3g}"
            f" {r['min']:10.4g} {r['max']:10.4g}  {r['first_convergence']:10.3g}{stopped}"
        )
    return lines


def overlay_figure(rows, title: str):
    """Median error norm per trial of each group, with its min-max band, log scale."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(8.0, 4.8), dpi=110, layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    for r in rows:
        series = [np.array(o.norms, dtype=float) for o in r["members"] if o.norms]
        if not series:
            continue
        n = min(s.size for s in series)
        stack = np.vstack([s[:n] for s in series])
        label = ", ".join(f"{k.split('.')[-1]}={v}" for k, v in r["group"]) or "all"
        x = np.arange(n)
        (ln,) = ax.plot(x, np.median(stack, axis=0), marker="o", ms=3, label=label)
        ln.set_gid(f"group-{label}")
        ax.fill_between(x, stack.min(axis=0), stack.max(axis=0), alpha=0.2, color=ln.get_color())
    ax.set_yscale("log")
    ax.set_xlabel("trial (valid trials)")
    ax.set_ylabel("tracking error ||e_j||_2 (deg)")
    ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8, loc="upper right")
    return fig


def write_outputs(root: Path, outcomes, rows, title: str) -> list[Path]:
    keys = [k for k, _ in outcomes[0].point.values] if outcomes else []
    p1 = root / "sweep.csv"
    with open(p1, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["index", *keys, "final_error", "first_convergence", "trials", "status", "run"])
        for o in outcomes:
            w.writerow(
                [
                    o.point.index,
                    *(v for _, v in o.point.values),
                    repr(o.final_error),
                    "" if o.first_convergence is None else o.first_convergence,
                    len(o.norms),
                    o.status,
                    o.run_dir,
                ]
            )
    p2 = root / "summary.csv"
    gkeys = [k for k, _ in rows[0]["group"]] if rows else []
    cols = ["runs", "stopped", "median", "mean", "std", "min", "max", "first_convergence"]
    with open(p2, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow([*gkeys, *cols])
        for r in rows:
            w.writerow([*(v for _, v in r["group"]), *(repr(r[c]) for c in cols)])
    p3 = root / "error-norms-overlay.png"
    overlay_figure(rows, title).savefig(p3, format="png", dpi=110)
    return [p1, p2, p3]


def run_sweep(args) -> int:
    """The ``gcs-ilc sweep`` command: validate every point first (bad input, exit 2), then
    simulate them all and print the table."""
    from gcs_ilc.identification import validate_design
    from gcs_ilc.mission import load_mission

    try:
        grid = parse_grid(args.grid)
    except ValueError as exc:
        print(f"gcs-ilc: {exc}", file=sys.stderr)
        return 2
    points = grid_points(grid)
    problems: list[str] = []
    mission = None
    validated: set = set()  # design_key of the designs already validated
    for p in points:
        try:
            mission = load_mission(args.mission, [*args.overrides, *p.overrides])
            key = design_key(mission)
            if key not in validated:
                validate_design(mission)
                validated.add(key)
        except MissionError as exc:
            base = len(args.overrides)
            for line in exc.problems:
                for k, text in enumerate(p.overrides, start=base + 1):
                    line = line.replace(f"--set:{k}:", f"--grid {text}:")
                if line not in problems:
                    problems.append(line)
    if problems:
        for line in problems:
            print(line, file=sys.stderr)
        return 2
    if args.output is None:
        stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
        root = Path("runs") / f"sweep-{stamp}-{mission.name}"
    else:
        root = Path(args.output)
    if root.exists() and any(root.iterdir()):
        print(
            f"gcs-ilc: -o: expected a new or empty folder, got {root} (not empty)", file=sys.stderr
        )
        return 2
    try:
        (root / "runs").mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        print(f"gcs-ilc: -o: expected a writable path, got {root}: {exc.strerror}", file=sys.stderr)
        return 2
    jobs = args.jobs or os.cpu_count() or 1
    shape = " x ".join(str(len(v)) for _, v in grid)
    print(f"sweep {mission.name}: {len(points)} simulations ({shape}) on {jobs} process(es)")
    started = time.perf_counter()
    outcomes = run_points(
        args.mission, args.overrides, points, root, args.trials, jobs, args.keep_runs
    )
    wall = time.perf_counter() - started
    rows = summarise(outcomes)
    for line in format_table(rows):
        print(line)
    title = f"mission {mission.name}: sweep of {len(points)} simulations ({shape})"
    for path in write_outputs(root, outcomes, rows, title):
        print(f"wrote {path}")
    print(f"wall time {wall:.2f} s")
    stopped = sum(o.status != "done" for o in outcomes)
    return 1 if stopped else 0


__all__ = [
    "Outcome",
    "Point",
    "format_table",
    "grid_points",
    "overlay_figure",
    "parse_grid",
    "run_points",
    "run_sweep",
    "simulate_point",
    "summarise",
]
