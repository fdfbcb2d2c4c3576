"""The answer times a link's mission exchanges keep: scripted sequences of sends and answers
(no vehicle, no clock), where an upload's answer may be the vehicle's own timed re-request."""

from gcs_ilc.link.mission_transfer import VEHICLE_REQUEST_RETRY_S, MissionExchanges

R = VEHICLE_REQUEST_RETRY_S


def _fast(ex: MissionExchanges, n: int = 20) -> None:
    for k in range(n):  # answers of about a millisecond, first tries
        ex.answered(k, [10.0 * k], 10.0 * k + 0.001, R)


def test_a_vehicle_re_request_after_our_retry_is_not_a_duplicate_answer():
    """Our item at 0, our retry at 0.5 (the vehicle's retry interval, as the mock's), the
    request for the next item at 0.501 (the answer to the retry), then that item lost and
    the vehicle asking for it again on its own 0.5 s later: not the answer to our first send
    (the old rule kept 0.501)."""
    ex = MissionExchanges()
    _fast(ex)
    ex.answered(99, [1000.0, 1000.5], 1000.501, R)
    ex.duplicate(99, 1001.001)
    assert len(ex.answer_s) == 20 and max(ex.answer_s) < 0.01
    assert list(ex.resent)[-1] is True  # the exchange still counts as resent


def test_a_first_try_answered_by_the_vehicles_re_request_is_not_measured():
    """Our item at 0 taken, the vehicle's request for the next one lost, and its own
    re-request 0.5 s later arriving before our retry: no answer of 0.5 s."""
    ex = MissionExchanges()
    _fast(ex)
    ex.answered(99, [1000.0], 1000.5, R)
    assert max(ex.answer_s) < 0.01 and len(ex.answer_s) == 20


def test_a_retry_sent_early_is_still_confirmed_by_its_duplicate():
    """Sent at 0 and again at 3 ms; answered at 4 ms and again at 7 ms: the first answer was
    to the first send (4 ms), as before."""
    ex = MissionExchanges()
    _fast(ex)
    ex.answered(99, [1000.0, 1000.003], 1000.004, R)
    ex.duplicate(99, 1000.007)
    assert len(ex.answer_s) == 21 and abs(ex.answer_s[-1] - 0.004) < 1e-9


def test_a_slower_first_try_answer_is_kept_within_half_a_vehicle_retry():
    ex = MissionExchanges()
    _fast(ex)
    ex.answered(99, [1000.0], 1000.0 + 0.4 * R, R)
    assert len(ex.answer_s) == 21


def test_a_download_duplicate_needs_no_bound():
    """A download: the vehicle sends nothing on its own, so a second copy of an item is the
    answer to our second request, however far apart."""
    ex = MissionExchanges()
    ex.answered("req", [0.0, 0.5], 0.9)
    ex.duplicate("req")
    assert list(ex.answer_s) == [0.9]


def test_a_link_slower_than_the_retry_is_measured_from_its_duplicates():
    """No answer measured yet, sent at 0 and again at 0.5, answered at 0.6 and at 1.1 (300 ms
    each way): the first answer was to the first send. Measured 0.6 s answers later, the
    same: an answer 0.15 s after our retry cannot be the answer to it."""
    ex = MissionExchanges()
    ex.answered(0, [0.0, 0.5], 0.6, R)
    ex.duplicate(0, 1.1)
    assert len(ex.answer_s) == 1 and abs(ex.answer_s[0] - 0.6) < 1e-9
    ex.answered(1, [10.0, 10.5], 10.65, R)
    ex.duplicate(1, 11.15)
    assert len(ex.answer_s) == 2 and abs(ex.answer_s[1] - 0.65) < 1e-9


def test_a_second_answer_a_vehicle_retry_later_is_not_a_duplicate():
    """Sent at 0 and at 0.5 on a link of 0.6 s answers, answered at 0.6, and again 1 s later
    (ArduPilot's retry), not 0.5 s later as the answer to our second send would be."""
    ex = MissionExchanges()
    ex.answered(0, [0.0], 0.6, 4 * R)
    ex.answered(1, [10.0, 10.5], 10.6, 4 * R)
    ex.duplicate(1, 11.6)
    assert list(ex.answer_s) == [0.6]
