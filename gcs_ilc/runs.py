"""The run folder: written trial by trial, read back for resume, export and plots.

Layout (format ``gcs-ilc-run/1``)::

    RUN_DIR/
      mission.yaml        the resolved mission (overrides applied)
      run.json            what ran: command, source mission, overrides, backend, status
      state.npz           learning + campaign state after the last committed trial
      trials/NNNN.npz     samples of trial NNNN: time_s, reference_deg, command_deg,
                          response_deg, error_deg, vehicle_time_ms
      trials/NNNN.json    trial summary: trial, iteration, valid, reason, error_norm,
                          law_terms, converged, law_updated, notes, ...
      trials/NNNN.tlog    raw MAVLink traffic of that trial, both directions (fly only)

Every file is written to a temporary name, flushed and renamed. ``state.npz`` is the commit
point: its ``next_trial`` says how many trials are complete. Trial files numbered at or past
it belong to a trial that was interrupted; resume flies that trial again and overwrites them.
"""

from __future__ import annotations

import csv
import datetime as _dt
import io
import json
import os
import tempfile
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from gcs_ilc.core.learning import LearningState
from gcs_ilc.errors import MissionError, RunFolderError
from gcs_ilc.mission import FrozenMap, Mission, load_mission, mission_to_yaml

FORMAT = "gcs-ilc-run/1"
SAMPLE_COLUMNS = ("time_s", "reference_deg", "command_deg", "response_deg", "error_deg")
TRIAL_COLUMNS = ("trial", "valid", "error_norm", "law_terms", "converged")


@dataclass(frozen=True)
class TrialResult:
    """One flown trial as kept on disk."""

    trial: int  # flight number, from 0, counting invalid trials too
    iteration: int  # learning index j of the state that produced it
    valid: bool
    reason: str
    error_norm: float  # ||e||_2 over the trial (NaN when samples are missing)
    law_terms: int  # Δ terms in the law that produced this trial
    converged: bool  # eq. (6) / plateau held at this trial
    law_updated: bool  # a Δ term was added after this trial
    time_s: np.ndarray
    reference_deg: np.ndarray
    command_deg: np.ndarray
    response_deg: np.ndarray
    error_deg: np.ndarray
    vehicle_time_ms: np.ndarray
    notes: tuple = ()
    extra: dict = field(default_factory=dict)

    def summary(self) -> dict:
        out = {
            "trial": self.trial,
            "iteration": self.iteration,
            "valid": self.valid,
            "reason": self.reason,
            "error_norm": _json_float(self.error_norm),
            "law_terms": self.law_terms,
            "converged": self.converged,
            "law_updated": self.law_updated,
            "notes": list(self.notes),
        }
        out.update(self.extra)
        return out


@dataclass
class CampaignProgress:
    """Campaign counters that live beside the learning state."""

    next_trial: int = 0
    retries: int = 0  # invalid flights in a row for the current iteration
    best_norm: float = float("inf")
    status: str = "running"


def _json_float(x: float):
    x = float(x)
    return x if np.isfinite(x) else None


def _atomic_write(path: Path, data: bytes) -> None:
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def _npz_bytes(**arrays) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def _utc_now() -> str:
    return _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ")


class RunFolder:
    """A campaign's folder on disk. Create with :meth:`create`, reopen with :meth:`open`."""

    def __init__(self, path: Path, mission: Mission, meta: dict):
        self.path = Path(path)
        self.mission = mission
        self.meta = meta

    # --- creating and opening ----------------------------------------------------------
    @classmethod
    def create(cls, path, mission: Mission, meta: dict) -> RunFolder:
        path = Path(path)
        if path.exists() and any(path.iterdir()):
            raise RunFolderError(f"{path}: run folder exists and is not empty")
        (path / "trials").mkdir(parents=True, exist_ok=True)
        if "csv" in mission.reference_spec:
            # the run keeps its own reference: resume, export and plots never depend on a file
            # outside the run folder that may have changed or gone
            pairs = zip(mission.time_s, mission.reference_deg, strict=True)
            rows = "".join(f"{float(t)!r},{float(h)!r}\n" for t, h in pairs)
            _atomic_write(path / "reference.csv", ("time_s,heading_deg\n" + rows).encode())
            mission = replace(mission, reference_spec=FrozenMap({"csv": "reference.csv"}))
        _atomic_write(path / "mission.yaml", mission_to_yaml(mission).encode())
        meta = {"format": FORMAT, "created_utc": _utc_now(), "status": "running", **meta}
        run = cls(path, mission, meta)
        run.write_meta()
        return run

    @classmethod
    def open(cls, path) -> RunFolder:
        path = Path(path)
        meta_path = path / "run.json"
        if not meta_path.is_file():
            raise RunFolderError(f"{path}: not a gcs-ilc run folder (no run.json)")
        try:
            meta = json.loads(meta_path.read_text())
        except (OSError, ValueError) as exc:
            raise RunFolderError(f"{meta_path}: unreadable: {exc}") from exc
        if meta.get("format") != FORMAT:
            raise RunFolderError(
                f"{meta_path}: format: expected {FORMAT}, got {meta.get('format')!r}"
            )
        try:
            mission = load_mission(path / "mission.yaml")
        except MissionError as exc:
            raise RunFolderError(f"{path}: its mission.yaml does not load: {exc}") from exc
        return cls(path, mission, meta)

    @staticmethod
    def default_path(mission: Mission, root="runs") -> Path:
        stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
        base = Path(root) / f"{stamp}-{mission.name}"
        path, k = base, 1
        while path.exists():
            k += 1
            path = Path(f"{base}-{k}")
        return path

    @property
    def name(self) -> str:
        return self.meta.get("name") or self.path.name

    def write_meta(self) -> None:
        _atomic_write(self.path / "run.json", (json.dumps(self.meta, indent=2) + "\n").encode())

    def set_status(self, status: str) -> None:
        self.meta["status"] = status
        self.meta["updated_utc"] = _utc_now()
        self.write_meta()

    # --- trials ----------------------------------------------------------------------------
    def trial_stem(self, trial: int) -> Path:
        return self.path / "trials" / f"{trial:04d}"

    def tlog_path(self, trial: int) -> Path:
        return self.trial_stem(trial).with_suffix(".tlog")

    def commit_trial(
        self, result: TrialResult, state: LearningState, progress: CampaignProgress
    ) -> None:
        """Write the trial's samples and summary, then the state that follows it (the commit
        point). Nothing of the trial counts until ``state.npz`` says so."""
        stem = self.trial_stem(result.trial)
        _atomic_write(
            stem.with_suffix(".npz"),
            _npz_bytes(
                time_s=result.time_s,
                reference_deg=result.reference_deg,
                command_deg=result.command_deg,
                response_deg=result.response_deg,
                error_deg=result.error_deg,
                vehicle_time_ms=result.vehicle_time_ms,
            ),
        )
        _atomic_write(
            stem.with_suffix(".json"), (json.dumps(result.summary(), indent=2) + "\n").encode()
        )
        self.save_state(state, progress)

    def save_state(self, state: LearningState, progress: CampaignProgress) -> None:
        n = state.s.size
        final = np.array(state.final_errors) if state.final_errors else np.zeros((0, n))
        _atomic_write(
            self.path / "state.npz",
            _npz_bytes(
                s=state.s,
                compensation=state.compensation,
                final_errors=final,
                norms=np.array(state.norms, dtype=float),
                converged=np.array(state.converged, dtype=bool),
                law_terms=np.array(state.law_terms, dtype=int),
                term_gains=np.array(state.term_gains, dtype=float),
                recent_errors=np.array(state.recent_errors).reshape(-1, n),
                meta=np.array(
                    json.dumps(
                        {
                            "frozen": state.frozen,
                            "withdrawn": state.withdrawn,
                            "clamped_samples": state.clamped_samples,
                            "judge_norm": _json_float(state.judge_norm),
                            "noise_std_est": state.noise_std_est,
                            "progress": asdict(progress),
                        }
                    )
                ),
            ),
        )

    def load_state(self) -> tuple[LearningState, CampaignProgress] | None:
        """The committed state, or None when no trial was committed yet."""
        p = self.path / "state.npz"
        if not p.exists():
            return None
        try:
            with np.load(p, allow_pickle=False) as z:
                meta = json.loads(str(z["meta"]))
                state = LearningState(
                    s=z["s"].copy(),
                    final_errors=tuple(row.copy() for row in z["final_errors"]),
                    compensation=z["compensation"].copy(),
                    norms=tuple(float(v) for v in z["norms"]),
                    converged=tuple(bool(v) for v in z["converged"]),
                    law_terms=tuple(int(v) for v in z["law_terms"]),
                    frozen=bool(meta["frozen"]),
                    withdrawn=int(meta["withdrawn"]),
                    clamped_samples=int(meta["clamped_samples"]),
                    term_gains=tuple(float(v) for v in z["term_gains"])
                    if "term_gains" in z.files
                    else (),
                    judge_norm=np.inf
                    if meta.get("judge_norm") is None
                    else float(meta["judge_norm"]),
                    noise_std_est=float(meta.get("noise_std_est", 0.0)),
                    recent_errors=tuple(row.copy() for row in z["recent_errors"])
                    if "recent_errors" in z.files
                    else (),
                )
        except (OSError, ValueError, KeyError) as exc:
            raise RunFolderError(f"{p}: unreadable learning state: {exc}") from exc
        n = self.mission.n_samples
        shapes = [state.s.shape, state.compensation.shape, *(e.shape for e in state.final_errors)]
        if any(shape != (n,) for shape in shapes):
            raise RunFolderError(
                f"{p}: learning state: expected arrays of {n} samples (the run's mission), "
                f"got shapes {sorted(set(shapes))}"
            )
        return state, CampaignProgress(**meta["progress"])

    def committed_trials(self) -> int:
        loaded = self.load_state()
        return 0 if loaded is None else loaded[1].next_trial

    def trials(self) -> list[TrialResult]:
        """Every committed trial, in order."""
        return [self.load_trial(k) for k in range(self.committed_trials())]

    def load_trial(self, trial: int) -> TrialResult:
        stem = self.trial_stem(trial)
        try:
            summary = json.loads(stem.with_suffix(".json").read_text())
            with np.load(stem.with_suffix(".npz"), allow_pickle=False) as z:
                arrays = {k: z[k].copy() for k in z.files}
        except (OSError, ValueError) as exc:
            raise RunFolderError(f"{stem}: trial {trial} is missing or unreadable: {exc}") from exc
        known = {
            "trial",
            "iteration",
            "valid",
            "reason",
            "error_norm",
            "law_terms",
            "converged",
            "law_updated",
            "notes",
        }
        norm = summary.get("error_norm")
        return TrialResult(
            trial=int(summary["trial"]),
            iteration=int(summary["iteration"]),
            valid=bool(summary["valid"]),
            reason=summary.get("reason", ""),
            error_norm=float("nan") if norm is None else float(norm),
            law_terms=int(summary["law_terms"]),
            converged=bool(summary["converged"]),
            law_updated=bool(summary["law_updated"]),
            notes=tuple(summary.get("notes", ())),
            extra={k: v for k, v in summary.items() if k not in known},
            **arrays,
        )


# --- export -------------------------------------------------------------------------------
def _trial_row(t: TrialResult) -> dict:
    """The trials.csv row. ``converged`` is whether eq. (6) held (SPEC.md), also when the
    mission's plateau rule decides the law updates (``law_updated`` says when it did)."""
    return {
        "trial": t.trial,
        "valid": t.valid,
        "error_norm": t.error_norm,
        "law_terms": t.law_terms,
        "converged": bool(t.extra.get("eq6", t.converged)),
    }


def export_run(run: RunFolder, fmt: str, out: Path | None = None) -> list[Path]:
    """Write the campaign as csv (trials.csv + samples.csv), json or mat; return the paths."""
    trials = run.trials()
    if fmt == "csv":
        out_dir = Path(out) if out else run.path / "export"
        out_dir.mkdir(parents=True, exist_ok=True)
        tpath, spath = out_dir / "trials.csv", out_dir / "samples.csv"
        with open(tpath, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(TRIAL_COLUMNS)
            for t in trials:
                row = _trial_row(t)
                w.writerow(
                    [
                        row["trial"],
                        int(row["valid"]),
                        repr(float(row["error_norm"])),
                        row["law_terms"],
                        int(row["converged"]),
                    ]
                )
        with open(spath, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(("trial", "sample") + SAMPLE_COLUMNS)
            for t in trials:
                cols = [getattr(t, c) for c in SAMPLE_COLUMNS]
                for k in range(t.time_s.size):
                    w.writerow([t.trial, k] + [repr(float(c[k])) for c in cols])
        return [tpath, spath]
    if fmt == "json":
        path = Path(out) if out else run.path / "export" / "campaign.json"
        path.parent.mkdir(parents=True, exist_ok=True)
        doc = {"mission": _mission_doc(run), "trials": []}
        for t in trials:
            row = _trial_row(t)
            row["error_norm"] = _json_float(row["error_norm"])
            row["samples"] = {"sample": list(range(t.time_s.size))}
            row["samples"].update(
                {c: [_json_float(v) for v in getattr(t, c)] for c in SAMPLE_COLUMNS}
            )
            doc["trials"].append(row)
        path.write_text(json.dumps(doc) + "\n")
        return [path]
    if fmt == "mat":
        from scipy.io import savemat

        path = Path(out) if out else run.path / "export" / "campaign.mat"
        path.parent.mkdir(parents=True, exist_ok=True)
        n = len(trials)
        width = max((t.time_s.size for t in trials), default=0)
        data = {
            "mission_yaml": mission_to_yaml(run.mission),
            "trial": np.array([t.trial for t in trials], dtype=float),
            "valid": np.array([t.valid for t in trials], dtype=float),
            "error_norm": np.array([t.error_norm for t in trials], dtype=float),
            "law_terms": np.array([t.law_terms for t in trials], dtype=float),
            "converged": np.array([t.converged for t in trials], dtype=float),
        }
        for c in SAMPLE_COLUMNS:
            m = np.full((n, width), np.nan)
            for i, t in enumerate(trials):
                m[i, : t.time_s.size] = getattr(t, c)
            data[c] = m  # one row per trial
        savemat(path, data, do_compression=True)
        return [path]
    raise RunFolderError(f"--format: expected csv, mat or json, got {fmt!r}")


def _mission_doc(run: RunFolder):
    import yaml

    return yaml.safe_load(mission_to_yaml(run.mission))
