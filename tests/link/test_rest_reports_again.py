"""The ideal vehicle's lockstep rest asks for a step's lost report again
(``OffboardStream._rest_reports_again``): on a lossy link each try goes out in several copies
at once, so that a lost request or answer is made up for within the try, not a retry interval
later (at 20 % loss a third of the rest's steps lose a report and a third of the tries went
unanswered, each waiting 0.1 s or more: most of the rest's wall time)."""

from collections import Counter, deque

from gcs_ilc.link import wire
from gcs_ilc.link.mav import mavlink
from gcs_ilc.link.offboard import (
    REQUEST_COPIES_MAX,
    REQUEST_COPIES_MISS_ODDS,
    OffboardStream,
    _request_copies,
)
from gcs_ilc.link.telemetry import _Steps

T_MS = 12300  # the step whose report was lost
YAW_DEG = 17.5


class _Vehicle(OffboardStream):
    """Just what ``_rest_reports_again`` uses: each REQUEST_MESSAGE(id, p2 = t) is answered
    with that step's report, unless its number (1, 2, ... in the order sent) is in ``lost``."""

    def __init__(self, try_failure_p: float, lost=()):
        self.p = try_failure_p
        self.lost = set(lost)
        self.sent: list[tuple[int, int, float]] = []  # (confirmation, message id, p2)
        self.waits: list[int] = []  # requests sent when each read began
        self.answers: deque = deque()
        self._step_counts = Counter()
        self._history_asked = set()

    def _try_failure_p(self):
        return self.p

    def _tries_to_give_up(self, at_least=3):
        return 6

    def _retry_s(self):
        return 0.0  # a try's wait ends at once when nothing is queued

    def _link_gone(self):
        return None

    def _send_command(self, command, confirmation, msg_id, t_ms):
        assert command == mavlink.MAV_CMD_REQUEST_MESSAGE
        self.sent.append((confirmation, int(msg_id), t_ms))
        if len(self.sent) in self.lost:
            return
        yaw = wire.heading_to_yaw_rad(YAW_DEG)
        if msg_id == mavlink.MAVLINK_MSG_ID_ATTITUDE:
            msg = mavlink.MAVLink_attitude_message(int(t_ms), 0.0, 0.0, yaw, 0.0, 0.0, 0.0)
        else:
            msg = mavlink.MAVLink_position_target_local_ned_message(
                int(t_ms), 1, 0x9FF, 0, 0, 0, 0, 0, 0, 0, 0, 0, yaw, 0.0
            )
        self.answers.append(msg)

    def _get(self, q, timeout_s):
        self.waits.append(len(self.sent))
        return self.answers.popleft() if self.answers else None


def _steps_missing(*which: str) -> _Steps:
    steps = _Steps()
    if "heading" not in which:
        steps.heading[T_MS] = YAW_DEG
    if "target" not in which:
        steps.target[T_MS] = YAW_DEG
    return steps


def test_a_lost_report_is_asked_for_in_copies_sent_at_once_on_a_lossy_link():
    # 20 % loss each way: a try (request out, answer back) goes unanswered 36 % of the time
    v = _Vehicle(0.36)
    steps = _steps_missing("heading")
    v._rest_reports_again(None, steps, T_MS)
    assert T_MS in steps.heading
    copies = _request_copies(0.36)
    assert copies == 3  # 0.36 ** 3 = 4.7 % of tries lost altogether
    first = v.sent[: v.waits[0]]  # what went out before the first read
    assert len(first) == copies
    assert {(m, t) for _, m, t in first} == {(mavlink.MAVLINK_MSG_ID_ATTITUDE, float(T_MS))}
    assert len({c for c, _, _ in first}) == copies  # each copy its own confirmation


def test_a_lost_request_costs_no_second_try_when_a_copy_got_through():
    # the first copy's request (or its answer) lost: the report still comes in the first try.
    # One request a try, this took a second try after a retry interval (4 round trips)
    v = _Vehicle(0.36, lost={1})
    steps = _steps_missing("heading", "target")
    v._rest_reports_again(None, steps, T_MS)
    assert T_MS in steps.heading and T_MS in steps.target
    assert len(v.sent) == 2 * _request_copies(0.36)  # one try: both reports, 3 copies each
    assert v.waits[0] == len(v.sent)  # nothing was sent after the first read began
    assert v._step_counts["rest_reports_requested_again"] == 1


def test_a_clean_link_asks_once():
    v = _Vehicle(0.01)
    steps = _steps_missing("target")
    v._rest_reports_again(None, steps, T_MS)
    assert T_MS in steps.target
    assert v.sent == [(0, mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED, float(T_MS))]


def test_a_step_with_all_its_reports_asks_nothing():
    v = _Vehicle(0.36)
    v._rest_reports_again(None, _steps_missing(), T_MS)
    assert v.sent == [] and v._step_counts["rest_reports_requested_again"] == 0


def test_the_copies_make_a_lost_try_as_rare_as_the_odds_say_up_to_the_cap():
    for p in (0.02, 0.0975, 0.2, 0.36, 0.5, 0.64, 0.9):
        n = _request_copies(p)
        assert 1 <= n <= REQUEST_COPIES_MAX
        if n < REQUEST_COPIES_MAX:
            assert p**n <= REQUEST_COPIES_MISS_ODDS  # enough copies
        if n > 1:
            assert p ** (n - 1) > REQUEST_COPIES_MISS_ODDS  # and no more
    assert _request_copies(0.0) == 1 and _request_copies(1.0) == 1


class _Window(OffboardStream):
    """Just what ``_window_lockstep_step`` uses; every step comes at once."""

    sample_time_s = 0.1

    def __init__(self, try_failure_p: float):
        self.p = try_failure_p
        self.setpoints: list[int] = []  # the step each setpoint sent names
        self._step_rtt_s = deque(maxlen=50)

    def _try_failure_p(self):
        return self.p

    def _send_setpoint(self, heading_deg, for_step_ms=0):
        self.setpoints.append(for_step_ms)

    def _step_timeout(self):
        return 0.05

    def _window_probe_timeout(self):
        return 0.05

    def _await_lockstep_step(self, q, done, feed, before_ms, give_up_s, *rest):
        self.win["latest"] = before_ms + 1.0  # the step was made
        return True

    def _await_step_reports(self, q, steps, t):
        pass


def _rest_window(v: _Window, copies: bool = True):
    v.win = {"t0": 1000, "sent": 1, "k": 1, "size": 4, "latest": 1000, "stats": {}}
    for k in (1, 2, 3):
        v._window_lockstep_step(None, _Steps(), v.win, [5.0] * 10, k, 1.0, copies)
    return v.setpoints


def test_the_rests_setpoints_go_twice_on_a_link_that_loses_a_try_in_three():
    # 20 % loss each way: each of the rest's windowed setpoints is sent twice at once (the
    # vehicle drops the copy), so one lost rarely holds up the window for a probe timeout
    sent = _rest_window(_Window(0.36))
    assert sent == [1000, 1000, 1100, 1100, 1200, 1200, 1300, 1300, 1400, 1400, 1500, 1500]


def test_the_rests_setpoints_go_once_on_a_cleaner_link_and_a_trials_always():
    assert _rest_window(_Window(0.0975)) == [1000, 1100, 1200, 1300, 1400, 1500]
    assert _rest_window(_Window(0.36), copies=False) == [1000, 1100, 1200, 1300, 1400, 1500]
