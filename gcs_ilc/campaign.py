"""Campaign orchestration: rest, fly, validate, learn, persist, decide whether to go on.

The same loop serves ``simulate`` (a :class:`SimulatedVehicle`) and ``fly`` (a MAVLink link):
they differ only in the :class:`VehicleLink` they are given.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from gcs_ilc.core.heading import unwrap_against
from gcs_ilc.core.learning import LearningLaw, LearningState, initial_state, learn
from gcs_ilc.errors import LinkError, PilotTookOver, SafetyAbort
from gcs_ilc.link.base import VehicleLink
from gcs_ilc.mission import Mission
from gcs_ilc.runs import CampaignProgress, RunFolder, TrialResult


@dataclass(frozen=True)
class CampaignOutcome:
    run: RunFolder
    state: LearningState
    completed: bool
    reason: str = ""


@dataclass(frozen=True)
class FlownTrial:
    """One trial as flown: the link's record, the response unwrapped against ``against``
    (the reference unless told), and the wall time it took, rest included."""

    record: object  # link.base.TrialRecord
    response_deg: np.ndarray
    duration_s: float


def fly_one(
    link: VehicleLink,
    mission: Mission,
    command_deg: np.ndarray,
    tlog_path,
    trial: int | None = None,
    on_phase: Callable | None = None,
    on_progress: Callable[..., None] | None = None,
    against: np.ndarray | None = None,
) -> FlownTrial:
    """The trial convention: bring the vehicle to rest at r[0], then fly ``command_deg`` once,
    its raw traffic recorded to ``tlog_path``."""
    v, r = mission.vehicle, mission.reference
    phase = on_phase or (lambda name, **fields: None)
    started = time.monotonic()
    link.set_tlog(tlog_path)
    try:
        phase("resting", trial=trial, heading_deg=float(r[0]))
        link.rest_at(float(r[0]), v.rest_tolerance_deg, v.rest_samples, v.rest_timeout_s)
        phase("flying", trial=trial, samples=int(r.size))
        record = link.fly_trial(
            command_deg,
            mission.sample_time_s,
            None if on_progress is None else _live(on_progress, trial, r),
        )
    finally:
        # closes the .tlog, fsynced: on disk, whole, before commit_trial renames it (the one
        # fsync of its records; the link's flush only hands them to the file)
        link.set_tlog(None)
    y = unwrap_against(record.heading_deg, r if against is None else against)
    return FlownTrial(record, y, time.monotonic() - started)


def _live(on_progress: Callable, trial, r: np.ndarray) -> Callable:
    """The link's ``progress(done, total[, heading_deg])`` -> ``on_progress(trial, done, total,
    heading_deg, error_deg)``: the latest reported heading, continuous next to the reference
    at the sample being flown, and its error r - y there (both None before a report)."""

    def report(done, total, heading_deg=None):
        if heading_deg is None or done < 1:
            return on_progress(trial, done, total)
        ref = float(r[min(done, r.size) - 1])
        y = ref + (float(heading_deg) - ref + 180.0) % 360.0 - 180.0
        return on_progress(trial, done, total, heading_deg=y, error_deg=ref - y)

    return report


def _error_norm(e: np.ndarray) -> float:
    return float(np.linalg.norm(e)) if np.all(np.isfinite(e)) else math.nan


def _begin(run: RunFolder, target: int, size: int, on_phase: Callable[..., None] | None):
    """Start or resume a campaign (learning or replay) on ``run``: its committed state and
    progress (fresh ones for a new run) with a fresh retry budget, the run marked running
    towards ``target`` valid trials, and the phase callback, told "start"."""
    loaded = run.load_state()
    state, progress = loaded if loaded else (initial_state(size), CampaignProgress())
    run.set_aside_uncommitted()  # an interrupted flight's files stay, beside the retry
    progress = replace(progress, retries=0)  # a new start gets a fresh retry budget
    run.meta["target_trials"] = target
    run.set_status("running")
    phase = on_phase or (lambda name, **fields: None)
    phase("start", target=target, learned=state.iteration, trial=progress.next_trial)
    return state, progress, phase


def run_campaign(
    run: RunFolder,
    link: VehicleLink,
    law: LearningLaw,
    trials: int | None = None,
    on_trial: Callable[[TrialResult], None] | None = None,
    on_progress: Callable[..., None] | None = None,
    on_phase: Callable[..., None] | None = None,
) -> CampaignOutcome:
    """Fly until ``trials`` valid trials (default: the mission's ``ilc.trials``) have been
    learned from, committing every trial to ``run`` before the next one starts. Continues from
    the run's committed state, so the same call resumes an interrupted campaign.

    Raises SafetyAbort, PilotTookOver or LinkError after committing what was flown; the caller
    leaves the vehicle holding. ``on_phase(name, **fields)`` is told when the campaign starts
    ("start": target, learned, trial) and before each rest ("resting") and flight ("flying").
    """
    mission: Mission = run.mission
    target = mission.ilc.trials if trials is None else int(trials)
    r = mission.reference
    t = np.asarray(mission.time_s)
    state, progress, phase = _begin(run, target, r.size, on_phase)
    vehicle, safety = mission.vehicle, mission.safety

    while state.iteration < target:
        k = progress.next_trial
        command = r + state.s
        flown = fly_one(
            link, mission, command, run.tlog_path(k, partial=True), k, phase, on_progress
        )
        record, y = flown.record, flown.response_deg
        e = r - y
        valid = bool(record.valid) and bool(np.all(np.isfinite(e)))
        reason = record.reason if not record.valid else ("" if valid else "samples missing")
        extra = {"duration_s": round(flown.duration_s, 6)}
        if record.stats:
            extra["link"] = {key: v for key, v in record.stats.items() if _jsonable(v)}

        common = dict(
            trial=k,
            iteration=state.iteration,
            law_terms=state.n_terms,
            time_s=t,
            reference_deg=r,
            command_deg=command,
            response_deg=y,
            error_deg=e,
            vehicle_time_ms=np.asarray(record.vehicle_time_ms),
            extra=extra,
        )
        best_before = progress.best_norm
        if valid:
            update = learn(law, state, e)
            result = TrialResult(
                valid=True,
                reason="",
                error_norm=update.error_norm,
                converged=update.converged,
                law_updated=update.law_updated,
                notes=update.notes,
                **{**common, "extra": {**extra, "eq6": update.eq6}},
            )
            state = update.state
            progress = replace(
                progress,
                next_trial=k + 1,
                retries=0,
                best_norm=min(progress.best_norm, update.error_norm),
            )
        else:
            result = TrialResult(
                valid=False,
                reason=reason or "invalid",
                error_norm=_error_norm(e),
                converged=False,
                law_updated=False,
                **common,
            )
            progress = replace(progress, next_trial=k + 1, retries=progress.retries + 1)
        run.commit_trial(result, state, progress)
        if on_trial:
            on_trial(result)
        growth = safety.abort_error_growth
        if valid and math.isfinite(best_before) and result.error_norm > growth * best_before:
            raise SafetyAbort(
                f"trial {k}: error norm {result.error_norm:.4g} grew past "
                f"{growth:g} x the best so far ({best_before:.4g})"
            )
        if not valid and record.stats.get("pilot_took_over"):  # never take control back
            raise PilotTookOver(f"trial {k}: {result.reason}")
        if progress.retries > vehicle.trial_retries:  # only invalid trials count
            raise LinkError(
                f"trial {k}: {progress.retries} invalid trial"
                f"{'' if progress.retries == 1 else 's'} in a row "
                f"(last: {result.reason}); giving up"
            )
    run.set_status("done")
    return CampaignOutcome(run, state, True)


def _jsonable(v) -> bool:
    return isinstance(v, bool | int | float | str) or v is None


@dataclass(frozen=True)
class ReplayOutcome:
    run: RunFolder
    norms: tuple  # ||e|| of each valid replayed trial


def replay_campaign(
    run: RunFolder,
    link: VehicleLink,
    replay: tuple,
    trials: int | None = None,
    on_trial: Callable[[TrialResult], None] | None = None,
    on_progress: Callable[..., None] | None = None,
    on_phase: Callable[..., None] | None = None,
) -> ReplayOutcome:
    """Fly the fixed command ``replay = (source_run_path, command_deg)`` ``trials`` times
    (valid ones; default 1) and record them like a campaign, without learning: ``s`` stays the
    learned ``command - r`` of the source run. Resumable like a campaign."""
    mission: Mission = run.mission
    target = 1 if trials is None else int(trials)
    r = mission.reference
    t = np.asarray(mission.time_s)
    command = np.asarray(replay[1], dtype=float)
    state, progress, phase = _begin(run, target, r.size, on_phase)
    state = replace(state, s=command - r)
    vehicle = mission.vehicle
    while state.iteration < target:
        k = progress.next_trial
        flown = fly_one(
            link, mission, command, run.tlog_path(k, partial=True), k, phase, on_progress
        )
        record, y = flown.record, flown.response_deg
        e = r - y
        valid = bool(record.valid) and bool(np.all(np.isfinite(e)))
        norm = _error_norm(e)
        result = TrialResult(
            trial=k,
            iteration=state.iteration,
            valid=valid,
            reason="" if valid else (record.reason or "samples missing"),
            error_norm=norm,
            law_terms=state.n_terms,
            converged=False,
            law_updated=False,
            time_s=t,
            reference_deg=r,
            command_deg=command,
            response_deg=y,
            error_deg=e,
            vehicle_time_ms=np.asarray(record.vehicle_time_ms),
            notes=("replay: no learning",),
            extra={"duration_s": round(flown.duration_s, 6), "eq6": False},
        )
        if valid:
            state = replace(
                state,
                norms=state.norms + (norm,),
                converged=state.converged + (False,),
                law_terms=state.law_terms + (state.n_terms,),
            )
            progress = replace(progress, next_trial=k + 1, retries=0)
        else:
            progress = replace(progress, next_trial=k + 1, retries=progress.retries + 1)
        best_before = progress.best_norm
        if valid:
            progress = replace(progress, best_norm=min(progress.best_norm, norm))
        run.commit_trial(result, state, progress)
        if on_trial:
            on_trial(result)
        growth = mission.safety.abort_error_growth
        if valid and math.isfinite(best_before) and norm > growth * best_before:
            raise SafetyAbort(
                f"trial {k}: error norm {norm:.4g} grew past {growth:g} x the best replay so far"
                f" ({best_before:.4g})"
            )
        if not valid and record.stats.get("pilot_took_over"):
            raise PilotTookOver(f"trial {k}: {result.reason}")
        if progress.retries > vehicle.trial_retries:
            raise LinkError(
                f"trial {k}: {progress.retries} invalid trial"
                f"{'' if progress.retries == 1 else 's'} in a row; giving up"
            )
    run.set_status("done")
    return ReplayOutcome(run, state.norms)
