"""Lockstep waits on a lossy link that cost wall time without buying anything: a past report's
ask kept reading for 20-30 ms after the report came (``_request_past_reports``), the stream
rest asked for a lost report one copy a try, and a clock probe, 5 messages that all have to
get through (1 in 3 at 20 % loss), went one per round."""

from collections import Counter, deque

import pytest

from gcs_ilc.link import wire
from gcs_ilc.link.clock import VehicleClock
from gcs_ilc.link.mav import mavlink
from gcs_ilc.link.real_stream import RealStream, _Reports
from gcs_ilc.link.telemetry import TelemetryService

T_MS = 4200
YAW_DEG = -12.5


class _Vehicle(RealStream, TelemetryService):
    """Just what the rest's ask for a past report uses: each REQUEST_MESSAGE(ATTITUDE, p2 = t)
    answered with that report, unless its number (1, 2, ... in the order sent) is in ``lost``;
    every read after the report came is counted."""

    step_ms = 100.0
    _vehicle_next_ms = T_MS + 100.0

    def __init__(self, try_failure_p: float, lost=()):
        self.p = try_failure_p
        self.lost = set(lost)
        self.sent: list[tuple[int, float]] = []
        self.answers: deque = deque()
        self.reports = _Reports()
        self.reads_after = 0
        self.sent_at_first_read = None
        self._step_counts = Counter()
        self._history_asked = set()
        self._rest_grid_hits = (10, 10)  # the vehicle reports on the step grid

    def _try_failure_p(self):
        return self.p

    def _tries_to_give_up(self, at_least=3):
        return 6

    def _rtt_p90(self):
        return 0.001

    def _link_gone(self):
        return None

    def _send_command(self, command, confirmation, msg_id, t_ms):
        assert command == mavlink.MAV_CMD_REQUEST_MESSAGE
        self.sent.append((confirmation, t_ms))
        if len(self.sent) in self.lost:
            return
        yaw = wire.heading_to_yaw_rad(YAW_DEG)
        self.answers.append(
            mavlink.MAVLink_attitude_message(int(t_ms), 0.0, 0.0, yaw, 0.0, 0.0, 0.0)
        )

    def _get(self, q, timeout_s):
        if self.sent_at_first_read is None:
            self.sent_at_first_read = len(self.sent)
        if T_MS in self.reports.attitude:
            self.reads_after += 1
        return self.answers.popleft() if self.answers else None


def test_an_ask_for_a_past_report_stops_reading_once_the_report_is_in():
    v = _Vehicle(0.0)  # a clean link: one copy
    v._rest_step_heading(None, v.reports, None)
    assert v.reports.attitude[T_MS] == pytest.approx(YAW_DEG, abs=1e-6)
    assert len(v.sent) == 1
    # the old wait read on until 4 round trips of quiet after the answer
    assert v.reads_after == 0


def test_the_stream_rest_asks_for_a_lost_report_in_copies_on_a_lossy_link():
    # 20 % loss each way: a try goes unanswered 36 % of the time; 3 copies at once
    v = _Vehicle(0.36, lost={1, 2})
    h = v._rest_step_heading(None, v.reports, None)
    assert h == pytest.approx(YAW_DEG, abs=1e-6)
    assert v.sent_at_first_read == 3  # three copies at once, before any answer is read
    assert [c for c, _ in v.sent] == [0, 1, 2]  # one try: the third copy answered
    assert all(t == float(T_MS) for _, t in v.sent)
    # the other copies' answers are read too (none left here), then nothing more
    assert v.reads_after <= 1


class _Clock(VehicleClock):
    PROBE_MESSAGES = 5

    def __init__(self, try_failure_p):
        self.p = try_failure_p

    def _try_failure_p(self):
        return self.p


def test_a_clock_probe_goes_in_copies_only_on_a_lossy_link():
    assert _Clock(0.0)._probe_copies() == 1
    # 20 % each way: a probe's 5 messages all through 1 time in 3; 4 copies (the cap)
    assert _Clock(0.36)._probe_copies() == 4
    assert _Clock(0.1)._probe_copies() == 3  # 10 % loss a try: 1 probe in 4 lost
