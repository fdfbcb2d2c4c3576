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
      trials/NNNN.tlog    raw MAVLink traffic of that trial, both directions (fly only);
                      NNNN.tlog.partial while the trial is flown
      identified_model.json   with ``model: identify``: the fitted P̂, its fit and uncertainty
      auto_compensator.json   with ``compensator: auto``: the chosen (k, m, n) and why
      identification/     the flights the fit used (reference, excitation)

Every file is written to a temporary name, flushed and renamed, and the folder itself is made
the same way (built under a hidden temporary name, then renamed into place), so it either does
not exist or holds ``run.json`` and ``mission.yaml``. ``state.npz`` is the commit point: its
``next_trial`` says how many trials are complete. Trial files numbered at or past it belong to a
trial that was interrupted; ``resume`` sets them aside as ``trials/NNNN.interrupted-K.EXT``
(the raw traffic of the interrupted flight is kept beside the retry) and flies that trial again.

While a gcs-ilc process writes the folder it holds a POSIX lock on ``.lock`` (released by the
kernel however the process ends, ``kill -9`` included): ``run.json`` saying ``running`` with
nobody holding the lock is a campaign that was killed (:attr:`RunFolder.interrupted`), and
``resume`` refuses a folder another process is still flying.
"""

from __future__ import annotations

import csv
import datetime as _dt
import fcntl
import hashlib
import io
import json
import math
import os
import re
import secrets
import shutil
import tempfile
import weakref
import zipfile
from dataclasses import asdict, dataclass, field, replace
from json.encoder import encode_basestring_ascii as _json_string
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from gcs_ilc.errors import MissionError, RunFolderError
from gcs_ilc.mission import FrozenMap, Mission, load_mission, mission_to_yaml

if TYPE_CHECKING:  # the learning core imports scipy.signal: not needed to make or read a folder
    from gcs_ilc.core.learning import LearningState

FORMAT = "gcs-ilc-run/1"
LOCK_FILE = ".lock"
_TRIAL_FILE = re.compile(r"^(\d{4,})\.(npz|json|tlog)(?:\.partial)?$")
#: run.json statuses of a campaign that has not ended (one still "running" nobody holds was killed)
LIVE_STATUSES = ("running",)
IDENTIFIED_MODEL = "identified_model.json"
AUTO_COMPENSATOR = "auto_compensator.json"
SAMPLE_COLUMNS = ("time_s", "reference_deg", "command_deg", "response_deg", "error_deg")
TRIAL_COLUMNS = ("trial", "valid", "error_norm", "law_terms", "converged")
#: Export schema (README "Run folder and export"): SPEC's columns first, then these.
EXPORT_TRIAL_COLUMNS = TRIAL_COLUMNS + (
    "iteration",
    "rms_error_deg",
    "max_error_deg",
    "rule_converged",
    "law_updated",
    "reason",
    "notes",
    "duration_s",
)
EXPORT_SAMPLE_COLUMNS = SAMPLE_COLUMNS + ("vehicle_time_ms",)
EXPORT_RUN_FIELDS = (
    "name",
    "command",
    "status",
    "backend",
    "transport",
    "autopilot",
    "connection",
    "sample_time_s",
    "n_samples",
    "convergence_rule",
    "created_utc",
    "updated_utc",
)
UNITS = {
    "trial": "count from 0",
    "valid": "1/0",
    "error_norm": "deg (2-norm over the trial's samples)",
    "law_terms": "count",
    "converged": "1/0, eq. (6)",
    "iteration": "learning index j",
    "rms_error_deg": "deg (error_norm / sqrt(N))",
    "max_error_deg": "deg (max |e| over the trial)",
    "rule_converged": "1/0, the mission's ilc.convergence rule",
    "law_updated": "1/0, a Δ term was added after this trial",
    "reason": "text (why invalid)",
    "notes": "text",
    "duration_s": "s of wall time (rest + trial)",
    "sample": "index from 0",
    "time_s": "s from the trial's start",
    "reference_deg": "deg (continuous)",
    "command_deg": "deg (continuous, what was sent)",
    "response_deg": "deg (continuous, unwrapped against the reference)",
    "error_deg": "deg (reference - response)",
    "vehicle_time_ms": "ms, the vehicle's time_boot_ms (-1: missing)",
    "sample_time_s": "s",
}
#: Unreadable-file errors of np.load on a truncated or corrupt .npz.
_NPZ_ERRORS = (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile)
#: Bytes on disk per trial, measured on the default mission (`gcs-ilc fly`, 251 samples, 200 rest
#: samples): 13.6 kB .npz (54 B a sample), 0.5 kB .json, 119 kB .tlog (265 B per rest or trial
#: sample). The estimate rounds each up.
_NPZ_BYTES_PER_SAMPLE = 64
_TLOG_BYTES_PER_SAMPLE = 320
_TRIAL_OVERHEAD_BYTES = 4096
_FREE_RESERVE_BYTES = 16 * 2**20  # never plan to fill a disk to the last byte


def estimated_campaign_bytes(mission: Mission, trials: int, flown: bool) -> int:
    """What ``trials`` trials of ``mission`` take on disk (upper estimate)."""
    n = mission.n_samples
    per_trial = _TRIAL_OVERHEAD_BYTES + n * _NPZ_BYTES_PER_SAMPLE
    if flown:
        per_trial += (n + mission.vehicle.rest_samples) * _TLOG_BYTES_PER_SAMPLE
    return int(trials) * per_trial


def _existing_ancestor(path: Path) -> Path:
    p = Path(os.path.abspath(path))
    while not p.exists():
        p = p.parent
    return p


def check_run_path(path, mission: Mission, trials: int, flown: bool, flag: str = "--out") -> None:
    """Bad input, said before anything is made: ``path`` must be a folder gcs-ilc can create
    (or an empty one), on a disk with room for the campaign's estimated size."""
    path = Path(path)
    where = f"{flag}: {path}" if flag else str(path)
    if path.exists():
        if not path.is_dir():
            raise RunFolderError(f"{where}: expected a folder, got a file")
        if any(path.iterdir()):
            raise RunFolderError(f"{path}: run folder exists and is not empty")
    base = _existing_ancestor(path)
    if not base.is_dir():
        raise RunFolderError(f"{where}: expected a folder path, got {base} which is a file")
    try:
        fd, probe = tempfile.mkstemp(prefix=".gcs-ilc-probe.", dir=base)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise RunFolderError(
            f"{where}: expected a writable place for the run folder, got {base}: "
            f"{exc.strerror or exc}"
        ) from None
    check_free_space(base, mission, trials, flown, where)


def check_free_space(folder, mission: Mission, trials: int, flown: bool, where=None) -> None:
    """Bad input when ``trials`` more trials of ``mission`` do not fit on ``folder``'s disk."""
    base = _existing_ancestor(Path(folder))
    where = where or str(folder)
    need = estimated_campaign_bytes(mission, trials, flown)
    free = shutil.disk_usage(base).free
    if free < need + _FREE_RESERVE_BYTES:
        raise RunFolderError(
            f"{where}: expected at least {(need + _FREE_RESERVE_BYTES) / 1e6:.1f} MB free for "
            f"{trials} trial{'s' if trials != 1 else ''} of {mission.n_samples} samples "
            f"(estimated {need / 1e6:.1f} MB), got {free / 1e6:.1f} MB free on {base}"
        )


DECISIONS = (
    "trial",
    "iteration",
    "valid",
    "reason",
    "error_norm",
    "law_terms",
    "converged",
    "law_updated",
    "notes",
    "eq6",
)
"""What a trial's JSON says was decided (validity, the norm, convergence, the law's update, the
notes, eq. (6)): the fields two lockstep runs of one mission must agree on."""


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

    @property
    def rms_error_deg(self) -> float:
        """RMS error over the trial, ||e||_2 / sqrt(N) (NaN when samples are missing)."""
        e = np.asarray(self.error_deg, dtype=float)
        return float(np.sqrt(np.mean(e**2))) if e.size and np.all(np.isfinite(e)) else math.nan

    @property
    def max_error_deg(self) -> float:
        """max |e| over the trial (NaN when samples are missing)."""
        e = np.asarray(self.error_deg, dtype=float)
        return float(np.max(np.abs(e))) if e.size and np.all(np.isfinite(e)) else math.nan

    @property
    def eq6(self) -> bool:
        """Whether eq. (6) held at this trial (``converged`` is the mission's rule)."""
        return bool(self.extra.get("eq6", self.converged))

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


# --- indented JSON without reference cycles -------------------------------------------------
# ``json.dumps(doc, indent=2)`` runs CPython's pure-Python encoder (its C encoder takes no
# indent before 3.13), whose nested closures refer to each other: every call leaves a cycle of
# about 33 objects (cells, functions, the encoder) that only the garbage collector frees, and
# the oldest generation is collected seldom, so a campaign's per-trial summaries piled up as
# garbage (BENCHMARKS.md, Soak). The functions below write the same bytes (same separators,
# ASCII escapes, float repr, NaN/Infinity, key conversions) from plain module-level recursion:
# what they allocate is freed by reference counting alone.
_INDENT = "  "


def _json_float_text(x: float) -> str:
    if x != x:
        return "NaN"
    if x == math.inf:
        return "Infinity"
    if x == -math.inf:
        return "-Infinity"
    return float.__repr__(x)


def _json_key(k) -> str:
    if isinstance(k, str):
        return k
    if isinstance(k, float):
        return _json_float_text(k)
    if k is True:
        return "true"
    if k is False:
        return "false"
    if k is None:
        return "null"
    if isinstance(k, int):
        return int.__repr__(k)
    raise TypeError(f"keys must be str, int, float, bool or None, not {k.__class__.__name__}")


def _json_chunks(o, level: int, out: list) -> None:
    """Append the indented JSON text of ``o`` (nested ``level`` deep) to ``out``."""
    if isinstance(o, str):
        out.append(_json_string(o))
    elif o is None:
        out.append("null")
    elif o is True:
        out.append("true")
    elif o is False:
        out.append("false")
    elif isinstance(o, int):
        out.append(int.__repr__(o))
    elif isinstance(o, float):
        out.append(_json_float_text(o))
    elif isinstance(o, (list, tuple)):
        if not o:
            out.append("[]")
            return
        inner = "\n" + _INDENT * (level + 1)
        out.append("[" + inner)
        for i, v in enumerate(o):
            if i:
                out.append("," + inner)
            _json_chunks(v, level + 1, out)
        out.append("\n" + _INDENT * level + "]")
    elif isinstance(o, dict):
        if not o:
            out.append("{}")
            return
        inner = "\n" + _INDENT * (level + 1)
        out.append("{" + inner)
        for i, (k, v) in enumerate(o.items()):
            out.append(("," + inner if i else "") + _json_string(_json_key(k)) + ": ")
            _json_chunks(v, level + 1, out)
        out.append("\n" + _INDENT * level + "}")
    else:
        raise TypeError(f"Object of type {o.__class__.__name__} is not JSON serializable")


def json_text(doc) -> str:
    """``json.dumps(doc, indent=2)``, byte for byte, without leaving garbage behind."""
    out: list[str] = []
    _json_chunks(doc, 0, out)
    return "".join(out)


def _atomic_write(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file and a rename: the old content stays
    whole until the new one is. A failure (a full disk) raises OSError naming ``path``."""
    path = Path(path)
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    except OSError as exc:
        raise OSError(exc.errno, exc.strerror, str(path)) from exc
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as exc:
        if os.path.exists(tmp):
            os.unlink(tmp)
        if isinstance(exc, OSError) and exc.filename is None:
            raise OSError(exc.errno, exc.strerror, str(path)) from exc
        raise
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def _fsync_dir(path: Path) -> None:
    dir_fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def _lock(folder: Path) -> int:
    """A POSIX write lock on ``folder/.lock`` (kept until the fd closes or the process ends)."""
    fd = os.open(folder / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o600)
    try:
        fcntl.lockf(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        os.close(fd)
        raise RunFolderError(
            f"{folder}: another gcs-ilc process is writing this run folder (it holds "
            f"{LOCK_FILE}); let it finish or stop it first"
        ) from None
    return fd


def _locked_elsewhere(folder: Path) -> bool:
    """Whether another process holds ``folder``'s lock (asked without taking it)."""
    try:
        fd = os.open(folder / LOCK_FILE, os.O_RDONLY)
    except OSError:
        return False
    try:
        # F_GETLK through lockf is not exposed; a shared lock attempt fails iff a writer holds it
        fcntl.lockf(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except OSError:
        return True
    finally:
        os.close(fd)
    return False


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
    def create(
        cls, path, mission: Mission, meta: dict, mission_yaml: str | None = None
    ) -> RunFolder:
        """Make the run folder whole or not at all: built under a hidden name beside ``path``
        (``mission.yaml``, ``run.json``, ``trials/``), locked, then renamed into place (a rename
        may replace an empty folder). A kill -9 at any moment leaves either no folder at
        ``path`` or one that ``resume`` opens. ``mission_yaml``: ``mission_to_yaml(mission)``,
        when the caller has it already (a CSV reference is re-written all the same)."""
        path = Path(path)
        if path.exists() and (not path.is_dir() or any(path.iterdir())):
            raise RunFolderError(f"{path}: run folder exists and is not empty")
        tmp = path.parent / f".{path.name}.creating-{secrets.token_hex(4)}"
        for stale in path.parent.glob(f".{path.name}.creating-*"):  # left by a kill -9
            if stale.is_dir() and not _locked_elsewhere(stale):
                shutil.rmtree(stale, ignore_errors=True)
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            (tmp / "trials").mkdir(parents=True)
        except OSError as exc:
            raise RunFolderError(
                f"{path}: expected a run folder gcs-ilc can create, got {exc.strerror or exc}"
            ) from None
        try:
            lock_fd = _lock(tmp)
            if "csv" in mission.reference_spec:
                # the run keeps its own reference: resume, export and plots never depend on a
                # file outside the run folder that may have changed or gone
                pairs = zip(mission.time_s, mission.reference_deg, strict=True)
                rows = "".join(f"{float(t)!r},{float(h)!r}\n" for t, h in pairs)
                _atomic_write(tmp / "reference.csv", ("time_s,heading_deg\n" + rows).encode())
                mission = replace(mission, reference_spec=FrozenMap({"csv": "reference.csv"}))
                mission_yaml = None
            if mission_yaml is None:
                mission_yaml = mission_to_yaml(mission)
            _atomic_write(tmp / "mission.yaml", mission_yaml.encode())
            meta = {"format": FORMAT, "created_utc": _utc_now(), "status": "running", **meta}
            run = cls(tmp, mission, meta)
            run.write_meta()
            try:
                os.rename(tmp, path)
            except OSError as exc:
                raise RunFolderError(
                    f"{path}: expected a run folder gcs-ilc can create, got {exc.strerror or exc}"
                ) from None
            _fsync_dir(path.parent)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        run.path = path
        run._hold(lock_fd)
        return run

    def created(self, **meta) -> RunFolder:
        """This folder (it exists); ``meta`` is added to run.json."""
        if meta:
            self.meta.update(meta)
            self.write_meta()
        return self

    def mission_file(self) -> Path:
        return self.path / "mission.yaml"

    # --- who is writing it --------------------------------------------------------------
    _lock_fd: int | None = None

    def _hold(self, fd: int) -> None:
        self._lock_fd = fd
        weakref.finalize(self, os.close, fd)

    def lock(self) -> None:
        """Hold the folder's lock for as long as this process lives (``resume``): RunFolderError
        when another process holds it (that campaign is still flying)."""
        if self._lock_fd is None:
            self._hold(_lock(self.path))

    @property
    def interrupted(self) -> bool:
        """run.json says the campaign is running, but no process holds the folder: it was
        killed (kill -9, power loss) before it could record how it ended."""
        if self.meta.get("status") not in LIVE_STATUSES or self._lock_fd is not None:
            return False
        return not _locked_elsewhere(self.path)

    @property
    def status(self) -> str:
        """run.json's status, or ``interrupted`` for a campaign killed while running."""
        return "interrupted" if self.interrupted else str(self.meta.get("status", ""))

    @classmethod
    def open(cls, path) -> RunFolder:
        path = Path(path)
        meta_path = path / "run.json"
        if not path.exists() or (path.is_dir() and not any(path.iterdir())):
            raise RunFolderError(
                f"{path}: not a gcs-ilc run folder (nothing there): fly makes it once the "
                "vehicle has answered, so a fly stopped or killed before that flew nothing; "
                "run `gcs-ilc fly` again"
            )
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
        return cls(path, resolved_mission(path, mission), meta)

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
        _atomic_write(self.path / "run.json", (json_text(self.meta) + "\n").encode())

    def set_status(self, status: str) -> None:
        self.meta["status"] = status
        self.meta["updated_utc"] = _utc_now()
        self.write_meta()

    # --- trials ----------------------------------------------------------------------------
    def trial_stem(self, trial: int) -> Path:
        return self.path / "trials" / f"{trial:04d}"

    def tlog_path(self, trial: int, partial: bool = False) -> Path:
        """The trial's raw traffic; ``partial``: the name it has while the trial is flown
        (``NNNN.tlog.partial``), renamed to ``NNNN.tlog`` when the trial is committed."""
        path = self.trial_stem(trial).with_suffix(".tlog")
        return path.with_name(path.name + ".partial") if partial else path

    def set_aside_uncommitted(self) -> list[Path]:
        """Rename the files of trials at or past the commit point (an interrupted flight: a
        partial ``.tlog``, or a trial killed between its files and ``state.npz``) to
        ``NNNN.interrupted-K.EXT``, so the trial flown again never overwrites them and no
        reader takes them for committed. Returns the new names."""
        first = self.committed_trials()
        moved = []
        for p in sorted((self.path / "trials").iterdir()):
            m = _TRIAL_FILE.match(p.name)
            if m is None or int(m.group(1)) < first:
                continue
            stem, ext = m.group(1), m.group(2)
            k = 1
            while (p.parent / f"{stem}.interrupted-{k}.{ext}").exists():
                k += 1
            target = p.parent / f"{stem}.interrupted-{k}.{ext}"
            os.rename(p, target)
            moved.append(target)
        if moved:
            _fsync_dir(self.path / "trials")
        return moved

    def commit_trial(
        self, result: TrialResult, state: LearningState, progress: CampaignProgress
    ) -> None:
        """Write the trial's samples and summary, then the state that follows it (the commit
        point). Nothing of the trial counts until ``state.npz`` says so."""
        stem = self.trial_stem(result.trial)
        partial = self.tlog_path(result.trial, partial=True)
        if partial.exists():
            os.replace(partial, self.tlog_path(result.trial))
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
        _atomic_write(stem.with_suffix(".json"), (json_text(result.summary()) + "\n").encode())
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
        from gcs_ilc.core.learning import LearningState

        p = self.path / "state.npz"
        if not p.exists():
            return None
        try:
            with open(p, "rb") as f, np.load(f, allow_pickle=False) as z:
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
        except _NPZ_ERRORS as exc:
            raise RunFolderError(
                f"{p}: unreadable learning state ({type(exc).__name__}: {exc}); a truncated"
                " state.npz is not a committed trial"
            ) from exc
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
            with (
                open(stem.with_suffix(".npz"), "rb") as f,
                np.load(f, allow_pickle=False) as z,
            ):
                arrays = {k: z[k].copy() for k in z.files}
        except (*_NPZ_ERRORS, json.JSONDecodeError) as exc:
            raise RunFolderError(f"{stem}: trial {trial} is missing or unreadable: {exc}") from exc
        known = set(DECISIONS) - {"eq6"}  # eq. (6)'s flag is kept in extra (TrialResult.eq6)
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


def pending_mission_file(path) -> Path:
    """Where :class:`PendingRun` keeps the mission of the run folder ``path`` until it exists:
    a private folder in the temporary directory named after the folder's absolute path, so
    that the embedded sitl-mock started with it can be recognised (tests look for it)."""
    digest = hashlib.sha256(os.path.abspath(path).encode()).hexdigest()[:16]
    return Path(tempfile.gettempdir()) / f"gcs-ilc-pending-{digest}" / "mission.yaml"


PENDING_OWNER = "owner.pid"


def _process_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # alive, another user's
        return True
    return True


def remove_abandoned_pending(tmp_dir=None) -> list[Path]:
    """Remove the pending-mission folders (:class:`PendingRun`) that a killed gcs-ilc left in
    the temporary directory: those whose ``owner.pid`` names a process that no longer runs.
    A folder without a readable owner is left alone (a gcs-ilc of another version, or one
    between making the folder and writing its owner). Returns the folders removed."""
    removed = []
    for folder in Path(tmp_dir or tempfile.gettempdir()).glob("gcs-ilc-pending-*"):
        try:
            pid = int((folder / PENDING_OWNER).read_text().strip())
        except (OSError, ValueError):
            continue
        if pid != os.getpid() and not _process_alive(pid):
            shutil.rmtree(folder, ignore_errors=True)
            removed.append(folder)
    return removed


class PendingRun:
    """A run folder not made yet: ``fly`` makes it (:meth:`created`) once the vehicle has
    answered, so a failed connection leaves nothing behind. Until then :meth:`mission_file` is
    a temporary copy of the resolved mission (for the embedded sitl-mock)."""

    def __init__(self, path, mission: Mission, meta: dict):
        self.path = Path(path)
        self.mission = mission
        self.meta = dict(meta)
        self._tmp: Path | None = None
        self._yaml: tuple[Mission, str] | None = None
        self._cleanup = None

    def mission_file(self) -> Path:
        if self._tmp is None:
            remove_abandoned_pending()
            file = pending_mission_file(self.path)
            try:
                os.mkdir(file.parent, 0o700)
            except FileExistsError:  # a live gcs-ilc's, or one without owner: use a fresh one
                file = Path(tempfile.mkdtemp(prefix="gcs-ilc-pending-")) / "mission.yaml"
            (file.parent / PENDING_OWNER).write_text(f"{os.getpid()}\n")
            self._yaml = (self.mission, mission_to_yaml(self.mission))
            file.write_text(self._yaml[1])
            self._tmp = file.parent
            self._cleanup = weakref.finalize(self, shutil.rmtree, str(file.parent), True)
        return self._tmp / "mission.yaml"

    def created(self, **meta) -> RunFolder:
        # the YAML the mock was started from is the run's (written once, 30 ms of YAML)
        text = self._yaml[1] if self._yaml and self._yaml[0] is self.mission else None
        run = RunFolder.create(self.path, self.mission, {**self.meta, **meta}, text)
        if self._cleanup is not None:
            self._cleanup()
            self._tmp = self._cleanup = None
        return run

    def set_status(self, status: str) -> None:  # nothing on disk yet: nothing to record
        self.meta["status"] = status

    def committed_trials(self) -> int:
        return 0


def resolved_mission(path, mission: Mission) -> Mission:
    """The mission as the campaign flies it: ``model: identify`` and ``compensator: auto``
    replaced by what ``identified_model.json`` and ``auto_compensator.json`` hold, when the
    run has them (a resumed campaign uses the same model and design, never a refit)."""
    from gcs_ilc.mission import TABLE1_DESIGNS, CompensatorSpec, FilterSpec

    path = Path(path)
    try:
        p = path / IDENTIFIED_MODEL
        if p.is_file():
            doc = json.loads(p.read_text())
            mission = replace(mission, model=FilterSpec(tuple(doc["num"]), tuple(doc["den"])))
        p = path / AUTO_COMPENSATOR
        if p.is_file():
            kmn = tuple(int(v) for v in json.loads(p.read_text())["kmn"])
            number = next((d for d, t in TABLE1_DESIGNS.items() if t == kmn), None)
            ilc = replace(mission.ilc, compensator=CompensatorSpec(*kmn, design=number))
            mission = replace(mission, ilc=ilc)
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise RunFolderError(f"{p}: unreadable: {exc}") from exc
    return mission


def write_json(path, doc) -> None:
    """Write a JSON document atomically (the run folder's rule for every file)."""
    _atomic_write(Path(path), (json_text(doc) + "\n").encode())


# --- export -------------------------------------------------------------------------------
EXPORT_FORMATS = ("csv", "json", "mat", "command")


def _trial_row(t: TrialResult) -> dict:
    """One trial in the export schema (EXPORT_TRIAL_COLUMNS). ``converged`` is whether eq. (6)
    held (SPEC.md) in every format, also when the mission's plateau rule decides the law
    updates; ``rule_converged`` is that rule's decision, ``law_updated`` when a term was added."""
    return {
        "trial": t.trial,
        "valid": t.valid,
        "error_norm": t.error_norm,
        "law_terms": t.law_terms,
        "converged": t.eq6,
        "iteration": t.iteration,
        "rms_error_deg": t.rms_error_deg,
        "max_error_deg": t.max_error_deg,
        "rule_converged": bool(t.converged),
        "law_updated": bool(t.law_updated),
        "reason": t.reason,
        "notes": "; ".join(t.notes),
        "duration_s": t.extra.get("duration_s", math.nan),
    }


def run_fields(run: RunFolder) -> dict:
    """The run-level fields of every export (EXPORT_RUN_FIELDS); missing ones are ''."""
    m = run.mission
    values = {
        "name": m.name,
        "command": run.meta.get("command", ""),
        "status": run.status,
        "backend": run.meta.get("backend", "" if run.meta.get("command") == "fly" else "none"),
        "transport": run.meta.get("transport", m.vehicle.transport),
        "autopilot": run.meta.get("autopilot", ""),
        "connection": run.meta.get("connection", ""),
        "sample_time_s": m.sample_time_s,
        "n_samples": m.n_samples,
        "convergence_rule": m.ilc.convergence,
        "created_utc": run.meta.get("created_utc", ""),
        "updated_utc": run.meta.get("updated_utc", ""),
    }
    return {k: values[k] for k in EXPORT_RUN_FIELDS}


def _cell(v) -> str:
    if isinstance(v, bool):
        return str(int(v))
    if isinstance(v, float):
        return repr(v)
    return str(v)


def learned_command(run: RunFolder) -> np.ndarray:
    """The command the next trial would fly, u = r + s, from the committed learning state."""
    loaded = run.load_state()
    if loaded is None:
        raise RunFolderError(f"{run.path}: no committed trial: nothing learned to export")
    return np.asarray(run.mission.reference) + loaded[0].s


def export_run(run: RunFolder, fmt: str, out: Path | None = None) -> list[Path]:
    """Write the campaign as csv (run.csv, trials.csv, samples.csv), json, mat, or the learned
    command sequence (command.csv); return the paths written."""
    if fmt not in EXPORT_FORMATS:
        raise RunFolderError(f"--format: expected one of {', '.join(EXPORT_FORMATS)}, got {fmt!r}")
    if fmt == "command":
        u = learned_command(run)
        path = Path(out) if out else run.path / "export" / "command.csv"
        path.parent.mkdir(parents=True, exist_ok=True)
        rows = "".join(
            f"{float(t)!r},{float(v)!r}\n" for t, v in zip(run.mission.time_s, u, strict=True)
        )
        path.write_text("time_s,command_deg\n" + rows)
        return [path]
    trials = run.trials()
    meta = run_fields(run)
    if fmt == "csv":
        out_dir = Path(out) if out else run.path / "export"
        out_dir.mkdir(parents=True, exist_ok=True)
        rpath, tpath, spath = out_dir / "run.csv", out_dir / "trials.csv", out_dir / "samples.csv"
        with open(rpath, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(("key", "value"))
            for k, v in meta.items():
                w.writerow((k, _cell(v)))
        with open(tpath, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(EXPORT_TRIAL_COLUMNS)
            for t in trials:
                row = _trial_row(t)
                w.writerow([_cell(row[c]) for c in EXPORT_TRIAL_COLUMNS])
        with open(spath, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(("trial", "sample") + EXPORT_SAMPLE_COLUMNS)
            for t in trials:
                cols = [getattr(t, c) for c in SAMPLE_COLUMNS]
                vt = np.asarray(t.vehicle_time_ms)
                for k in range(t.time_s.size):
                    vtk = int(vt[k]) if k < vt.size else -1
                    w.writerow([t.trial, k] + [repr(float(c[k])) for c in cols] + [vtk])
        return [rpath, tpath, spath]
    if fmt == "json":
        path = Path(out) if out else run.path / "export" / "campaign.json"
        path.parent.mkdir(parents=True, exist_ok=True)
        doc = {
            "run": meta,
            "units": UNITS,
            "mission": _mission_doc(run),
            "trials": [],
        }
        for t in trials:
            row = _trial_row(t)
            for c in ("error_norm", "rms_error_deg", "max_error_deg", "duration_s"):
                row[c] = _json_float(row[c])
            row["samples"] = {"sample": list(range(t.time_s.size))}
            row["samples"].update(
                {c: [_json_float(v) for v in getattr(t, c)] for c in SAMPLE_COLUMNS}
            )
            row["samples"]["vehicle_time_ms"] = [int(v) for v in np.asarray(t.vehicle_time_ms)]
            doc["trials"].append(row)
        path.write_text(json.dumps(doc) + "\n")
        return [path]
    from scipy.io import savemat

    path = Path(out) if out else run.path / "export" / "campaign.mat"
    path.parent.mkdir(parents=True, exist_ok=True)
    n = len(trials)
    width = max((t.time_s.size for t in trials), default=0)
    rows = [_trial_row(t) for t in trials]
    data = {
        "mission_yaml": mission_to_yaml(run.mission),
        "run": meta,
        "units": UNITS,
    }
    for c in EXPORT_TRIAL_COLUMNS:
        if c in ("reason", "notes"):
            data[c] = np.array([r[c] for r in rows] or [""], dtype=object)[:n].reshape(n, 1)
        else:
            data[c] = np.array([float(r[c]) for r in rows], dtype=float)
    for c in EXPORT_SAMPLE_COLUMNS:
        m = np.full((n, width), np.nan)
        for i, t in enumerate(trials):
            v = np.asarray(getattr(t, c), dtype=float)
            m[i, : v.size] = v
        data[c] = m  # one row per trial
    savemat(path, data, do_compression=True)
    return [path]


def _mission_doc(run: RunFolder):
    import yaml

    return yaml.safe_load(mission_to_yaml(run.mission))
