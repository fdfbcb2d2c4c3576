"""Live status of a campaign: a status line for the operator and the same as JSON-lines events.

:class:`Status` is told what happens (a phase starts, samples fly, a trial ends, the campaign
ends) and shows it twice:

- on a terminal, one line on stderr rewritten in place: a progress bar over the campaign's
  trials, the phase (connecting, arming, resting, flying sample k/N), the last trial's error and
  an ETA; where stderr is not a terminal, the same as plain lines, one per phase (and at most one
  sample line every ``plain_interval_s``);
- with ``events``, one JSON object per line (flushed at once, so ``tail -f`` follows it):
  ``{"event": "phase"|"samples"|"trial"|"end", "time_utc": ..., "elapsed_s": ..., ...}``; the
  fields are listed in the README ("Live status").

The ETA is the mean wall time of the trials flown so far in this process times the valid trials
still to learn from, minus what the current trial has already taken; none before one trial ends.
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import sys
import time
from typing import IO

PHASES = ("connecting", "connected", "arming", "resting", "flying")
BAR_WIDTH = 20


def _clock() -> float:
    return time.monotonic()


def _fmt_duration(seconds: float | None) -> str:
    if seconds is None or not math.isfinite(seconds):
        return "?"
    seconds = max(0, round(seconds))
    h, rest = divmod(seconds, 3600)
    m, s = divmod(rest, 60)
    return f"{h}h{m:02d}m" if h else (f"{m}m{s:02d}s" if m else f"{s}s")


def _num(x) -> float | None:
    return float(x) if x is not None and math.isfinite(float(x)) else None


class Status:
    """See the module docstring. ``show=False`` (``--quiet``) keeps the events, drops the line."""

    def __init__(
        self,
        stream: IO | None = None,
        events: IO | None = None,
        show: bool = True,
        tty: bool | None = None,
        plain_interval_s: float = 5.0,
        sample_event_interval_s: float = 0.25,
        tty_interval_s: float = 0.1,
    ):
        self.arms = True  # a flown vehicle arms at the first rest; simulate sets False
        self.stream = sys.stderr if stream is None else stream
        self.events = events
        self.show = show
        self.tty = self.stream.isatty() if tty is None else tty
        self.plain_interval_s = plain_interval_s
        self.sample_event_interval_s = sample_event_interval_s
        self.tty_interval_s = tty_interval_s
        self.started = _clock()
        self.target: int | None = None  # valid trials to learn from
        self.learned = 0  # valid trials learned from so far
        self.trial: int | None = None
        self.phase_name = ""
        self.phase_started = self.started
        self.trial_started: float | None = None
        # wall time of the trials flown so far, as a total and a count: the ETA's mean in O(1)
        # memory and time however long the campaign (a soak flies 1000 trials)
        self.timed_trials = 0
        self.timed_s = 0.0
        self.last: dict = {}
        self._line_len = 0
        self._last_plain = -math.inf
        self._last_tty = -math.inf
        self._last_sample_event = -math.inf
        self._armed_once = False
        self.ended = False

    # --- what the campaign says ------------------------------------------------------------
    def campaign(self, target: int, learned: int, next_trial: int) -> None:
        self.target, self.learned, self.trial = int(target), int(learned), int(next_trial)

    def phase(self, name: str, **fields) -> None:
        now = _clock()
        if name == "start":
            self.campaign(fields["target"], fields["learned"], fields["trial"])
            self._emit({"event": "phase", "phase": "start", **self._where()})
            return
        if name in ("arming", "resting"):
            if name == "resting" and self.arms and not self._armed_once:
                name = "arming"  # the first rest of a session arms and takes control
            self._armed_once = True
            self.trial_started = now
            self.trial = fields.get("trial", self.trial)
        if name == "flying":
            self.done, self.total = 0, int(fields.get("samples", 0))
            self.live = {}
        self.phase_name, self.phase_started = name, now
        self._emit({"event": "phase", "phase": name, **self._where(), **fields})
        self._draw(force_plain=True, extra=fields)

    def samples(
        self,
        trial: int,
        done: int,
        total: int,
        heading_deg: float | None = None,
        error_deg: float | None = None,
    ) -> None:
        """``done`` of ``total`` samples flown; over MAVLink also the latest reported heading
        and its error against the reference at the sample being flown (deg)."""
        now = _clock()
        if self.phase_name != "flying":
            self.phase_name, self.phase_started = "flying", now
        self.trial = trial
        self.done, self.total = int(done), int(total)
        self.live = {"heading_deg": _num(heading_deg), "error_deg": _num(error_deg)}
        if done in (1, total) or now - self._last_sample_event >= self.sample_event_interval_s:
            self._last_sample_event = now
            self._emit(
                {
                    "event": "samples",
                    **self._where(),
                    "done": int(done),
                    "total": int(total),
                    **{k: None if v is None else round(v, 6) for k, v in self.live.items()},
                }
            )
        self._draw()

    def trial_done(self, result) -> None:
        now = _clock()
        if self.trial_started is not None:
            self.timed_trials += 1
            self.timed_s += now - self.trial_started
            self.trial_started = None
        if result.valid:
            self.learned += 1
        self.last = {
            "trial": result.trial,
            "valid": bool(result.valid),
            "reason": result.reason,
            "error_norm": _num(result.error_norm),
            "rms_error_deg": _num(result.rms_error_deg),
            "max_error_deg": _num(result.max_error_deg),
            "law_terms": int(result.law_terms),
            "converged": bool(result.eq6),
            "rule_converged": bool(result.converged),
            "law_updated": bool(result.law_updated),
        }
        self.trial = result.trial + 1
        self.phase_name = "trial done"
        self._emit({"event": "trial", **self.last, "learned": self.learned, "eta_s": self.eta_s()})
        self.clear()

    def end(self, status: str, exit_code: int) -> None:
        self.ended = True
        self.clear()
        self._emit(
            {"event": "end", "status": status, "exit_code": int(exit_code), "learned": self.learned}
        )

    # --- derived ---------------------------------------------------------------------------
    def eta_s(self) -> float | None:
        if not self.timed_trials or self.target is None:
            return None
        mean = self.timed_s / self.timed_trials
        left = max(0, self.target - self.learned) * mean
        if self.trial_started is not None:
            left -= min(mean, _clock() - self.trial_started)
        return round(max(0.0, left), 1)

    def _where(self) -> dict:
        out = {}
        if self.trial is not None:
            out["trial"] = self.trial
        if self.target is not None:
            out["learned"], out["target"] = self.learned, self.target
        eta = self.eta_s()
        out["eta_s"] = eta
        return out

    # --- output ----------------------------------------------------------------------------
    def _emit(self, event: dict) -> None:
        if self.events is None:
            return
        now = _dt.datetime.now(_dt.UTC)
        head = {
            "time_utc": now.strftime("%Y-%m-%dT%H:%M:%S.") + f"{now.microsecond // 1000:03d}Z",
            "elapsed_s": round(_clock() - self.started, 3),
        }
        self.events.write(json.dumps({**head, **event}) + "\n")
        self.events.flush()

    def text(self) -> str:
        """The status line as it stands (without the bar)."""
        parts = []
        if self.trial is not None and self.target is not None:
            parts.append(f"trial {self.trial} ({self.learned}/{self.target} learned)")
        phase = self.phase_name
        if phase == "flying" and getattr(self, "total", 0):
            phase = f"flying sample {self.done}/{self.total}"
            live = getattr(self, "live", {})
            if live.get("heading_deg") is not None:
                phase += (
                    f"  heading {live['heading_deg']:.2f} deg, error {live['error_deg']:+.3f} deg"
                )
        if phase:
            parts.append(phase)
        if self.last.get("rms_error_deg") is not None:
            parts.append(
                f"last error rms {self.last['rms_error_deg']:.3g} deg,"
                f" max {self.last['max_error_deg']:.3g} deg"
            )
        if self.target is not None:
            parts.append(f"ETA {_fmt_duration(self.eta_s())}")
        return "  ".join(parts)

    def _bar(self) -> str:
        if not self.target:
            return ""
        frac = self.learned / self.target
        if self.phase_name == "flying" and getattr(self, "total", 0):
            frac += (self.done / self.total) / self.target
        filled = min(BAR_WIDTH, int(round(frac * BAR_WIDTH)))
        return "[" + "#" * filled + "-" * (BAR_WIDTH - filled) + "] "

    def _write(self, text: str) -> None:
        try:
            self.stream.write(text)
            self.stream.flush()
        except (BrokenPipeError, ValueError):  # stderr gone or closed: the campaign goes on
            self.show = False

    def _draw(self, force_plain: bool = False, extra: dict | None = None) -> None:
        if not self.show:
            return
        now = _clock()
        if self.tty:  # redraw on every phase, and at most every tty_interval_s while flying
            if not force_plain and now - self._last_tty < self.tty_interval_s:
                return
            self._last_tty = now
            line = self._bar() + self._text(extra)
            pad = max(0, self._line_len - len(line))
            if self.phase_name == "connecting":  # a line of its own: what follows may be an error
                self._line_len = 0
                self._write("\r" + line + " " * pad + "\n")
                return
            self._line_len = len(line)
            self._write("\r" + line + " " * pad)
            return
        # plain lines: each new phase once the last line is a second old (a fast simulate
        # stays quiet), the slow phases always, and a progress line every plain_interval_s
        slow = self.phase_name in ("connecting", "connected", "arming")
        due = now - self._last_plain >= (1.0 if force_plain else self.plain_interval_s)
        if due or (force_plain and slow):
            self._last_plain = now
            self._write(f"status: {self._text(extra)}\n")

    def _text(self, extra: dict | None) -> str:
        text = self.text()
        if self.phase_name in ("connecting", "connected") and extra:
            text += "  " + " ".join(f"{k}={v}" for k, v in extra.items())
        return text

    def clear(self) -> None:
        if self.show and self.tty and self._line_len:
            self._write("\r" + " " * self._line_len + "\r")
            self._line_len = 0
