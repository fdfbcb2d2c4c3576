"""The lockstep window's top-up: once half the window or less is in flight it is topped up
even with reports still queued, so the vehicle steps the next setpoints while the ground reads
the last ones; the setpoints sent, their order, tags and the window's bound are unchanged."""

from collections import Counter

from hypothesis import given, settings
from hypothesis import strategies as st

from gcs_ilc.link.mav import mavlink
from gcs_ilc.link.real_stream import RealStream, _Reports, _top_up_due

T0_MS = 4200.0


class _Queue:
    """Whether reports wait to be read, by a drawn pattern (the reader's timing)."""

    def __init__(self, empties):
        self.empties = empties or [False]
        self.i = 0

    def empty(self):
        self.i += 1
        return self.empties[self.i % len(self.empties)]


class _Vehicle(RealStream):
    """Steps the setpoints it received strictly in order, one per read, as sitl-mock's
    lockstep does; records what was in flight at every read."""

    step_ms = 100.0

    def __init__(self):
        self.sent: list[tuple[float, int]] = []
        self.pending: list[int] = []  # tags received, not stepped yet
        self.in_flight: list[tuple[int, int]] = []  # (tag of the step waited for, unstepped)
        self.most_ahead: list[int] = []  # at each send: its last tag's steps past the wait
        self._step_counts = Counter()
        self.waiting_ms = None

    def _send_setpoints(self, items):
        for heading, tag in items:
            self.sent.append((heading, tag))
            self.pending.append(tag)
            self.most_ahead.append(round((tag - self.waiting_ms) / self.step_ms))

    def _send_hover_setpoint(self, heading_deg, for_step_ms=0):
        raise AssertionError("nothing is lost here: no setpoint is sent again")

    def _send_probe(self):
        raise AssertionError("every step comes at once here: no probe")

    def _get(self, q, timeout_s):
        assert self.pending, "the vehicle has no setpoint to step"
        self.in_flight.append((self.pending[0], len(self.pending)))
        tag = self.pending.pop(0)
        return mavlink.MAVLink_attitude_message(tag, 0.0, 0.0, 0.1, 0.0, 0.0, 0.0)


def _fly(n, size, empties):
    v = _Vehicle()
    q = _Queue(empties)
    reports = _Reports()
    win = {"t0": T0_MS, "sent": 0, "size": size}
    commands = [float(j % 7) for j in range(n)]
    for k in range(n):
        v.waiting_ms = T0_MS + k * v.step_ms
        assert v._window_step(q, reports, win, commands, k, 5.0, 1.0)
    return v, commands


@settings(max_examples=300, deadline=None)
@given(
    n=st.integers(1, 80),
    size=st.integers(1, 32),
    empties=st.lists(st.booleans(), max_size=12),
)
def test_the_window_sends_the_same_setpoints_and_keeps_half_of_it_in_flight(n, size, empties):
    v, commands = _fly(n, size, empties)
    # every setpoint once, in order, with its step's tag; none past the window
    assert v.sent == [(commands[j], int(T0_MS + j * 100.0)) for j in range(n)]
    assert max(v.most_ahead) < size
    assert len(v.in_flight) == n
    for k, (tag, unstepped) in enumerate(v.in_flight):
        assert tag == int(T0_MS + k * 100.0)
        assert unstepped <= size
        # more than half the window out at every wait (or all that is left of the trial):
        # with reports always queued, a window refilled only when used up fell to 1
        assert unstepped >= min(n - k, size // 2 + 1)


def test_with_reports_always_queued_the_window_is_refilled_at_half():
    v, _ = _fly(40, 8, [False])
    assert [u for _, u in v.in_flight[:12]] == [8, 7, 6, 5, 8, 7, 6, 5, 8, 7, 6, 5]


def test_the_rule():
    assert _top_up_due(sent=3, k=3, size=8)  # setpoint k not out
    assert _top_up_due(sent=7, k=3, size=8)  # 4 in flight: half
    assert not _top_up_due(sent=8, k=3, size=8)
    assert not _top_up_due(sent=4, k=3, size=1)  # a window of one: only once k is not out
    assert _top_up_due(sent=3, k=3, size=1)
