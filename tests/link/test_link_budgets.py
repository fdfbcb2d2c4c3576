"""The lockstep timeouts and give-up budgets, kept between steps: after every new round trip
or loss figure they are what computing them from scratch gives (the formulas as they were
before anything was kept), so caching them changes no timing decision."""

import math
from collections import deque

from hypothesis import given, settings
from hypothesis import strategies as st

from gcs_ilc.link.commands import GIVE_UP_ODDS, MAX_TRIES, SortedDeque
from gcs_ilc.link.mav import COMMAND_RETRY_S, COMMAND_TRIES_HEARD, LINK_TIMEOUT_S
from gcs_ilc.link.pymavlink_link import PymavlinkLink

# ---------------------------------------------------------------- computed from scratch


def _p90(rtts):
    if not rtts:
        return None
    s = sorted(rtts)
    return s[int(0.9 * (len(s) - 1))]


def _heartbeat_loss(times):
    times = list(times)
    if len(times) < 5:
        return 0.0
    expected = (times[-1] - times[0]) / 1.0 + 1
    return min(0.95, max(0.0, 1.0 - len(times) / expected))


def _try_failure_p(link):
    p_hb = _heartbeat_loss(link._state.heartbeat_times)
    return min(0.98, max(link._quality.unanswered_p(), 1.0 - (1.0 - p_hb) ** 2))


def _tries_to_give_up(link, at_least):
    q = _try_failure_p(link)
    n = math.ceil(math.log(GIVE_UP_ODDS) / math.log(q)) if q > 0 else 1
    return max(at_least, min(MAX_TRIES, n))


def _probe_tries(link):
    q2 = _try_failure_p(link)
    per_msg = 1.0 - math.sqrt(max(0.0, 1.0 - q2))
    q = 1.0 - (1.0 - per_msg) ** link.PROBE_MESSAGES
    n = math.ceil(math.log(GIVE_UP_ODDS) / math.log(q)) if 0 < q < 1 else 1
    return max(COMMAND_TRIES_HEARD, min(MAX_TRIES, n))


def _step_timeout(link):
    rtt = _p90(link._step_rtt_s)
    floor = link.MIN_STEP_TIMEOUT_S
    return max(floor, 0.05) if rtt is None else max(floor, 4.0 * rtt)


def _budget(link):
    rtt = _p90(link._step_rtt_s) or 0.0
    per_try_s = _step_timeout(link) + 2.0 * rtt
    budget_s = max(LINK_TIMEOUT_S, _probe_tries(link) * per_try_s)
    return min(budget_s, max(LINK_TIMEOUT_S, float(link.link_timeout_s)))


def _retry_s(link):
    rtt = _p90(link._step_rtt_s)
    return COMMAND_RETRY_S if rtt is None else min(2.0, max(0.1, 4.0 * rtt))


def _assert_as_from_scratch(link):
    assert link._rtt_p90() == _p90(link._step_rtt_s)
    assert link._heartbeat_loss() == _heartbeat_loss(link._state.heartbeat_times)
    assert link._try_failure_p() == _try_failure_p(link)
    assert link._step_timeout() == _step_timeout(link)
    assert link._lockstep_step_budget_s() == _budget(link)
    assert link._probe_tries_to_give_up() == _probe_tries(link)
    for at_least in (COMMAND_TRIES_HEARD, 5, 8):
        assert link._tries_to_give_up(at_least) == _tries_to_give_up(link, at_least)
    assert link._retry_s() == _retry_s(link)
    assert link._window_probe_timeout() == (
        _step_timeout(link)
        if _p90(link._step_rtt_s) is None
        else max(link.MIN_STEP_TIMEOUT_S, min(_step_timeout(link), 1.5 * _p90(link._step_rtt_s)))
    )


# ---------------------------------------------------------------- what happens to a link

_rtt = st.one_of(
    st.floats(0.0, 0.5, allow_nan=False),
    st.sampled_from([0.0, 0.001, 0.002, 0.25]),  # repeats: ties in the sorted copy
)
_event = st.one_of(
    st.tuples(st.just("rtt"), _rtt),
    st.tuples(st.just("heartbeat"), st.floats(0.5, 3.5, allow_nan=False)),
    st.tuples(st.just("request"), st.integers(1, 6), st.booleans()),
    st.tuples(st.just("extend"), st.lists(_rtt, max_size=5)),
    st.tuples(st.just("clear")),
    st.tuples(st.just("popleft")),
    st.tuples(st.just("timeout"), st.sampled_from([3.0, 12.0, 60.0])),
)


@settings(max_examples=150, deadline=None)
@given(st.lists(_event, max_size=400), st.integers(1, 30))
def test_budgets_equal_the_uncached_computation_after_every_sample(events, maxlen):
    """Round trips (more than the window keeps, so values are pushed out), heartbeats (the
    loss figure), requests answered or not, and the other changes the window may see: after
    each, every budget is what the formulas give from the link's samples as they are."""
    link = PymavlinkLink("udpin:127.0.0.1:0")
    link._step_rtt_s = SortedDeque(maxlen=maxlen)
    hb = link._state.heartbeat_times
    t = 0.0
    _assert_as_from_scratch(link)
    for ev in events:
        kind = ev[0]
        if kind == "rtt":
            link._step_rtt_s.append(ev[1])
        elif kind == "heartbeat":
            t += ev[1]
            hb.append(t)
        elif kind == "request":
            link._quality.note(ev[1], ev[2])
        elif kind == "extend":
            link._step_rtt_s.extend(ev[1])
        elif kind == "clear":
            link._step_rtt_s.clear()
        elif kind == "popleft" and link._step_rtt_s:
            link._step_rtt_s.popleft()
        elif kind == "timeout":
            link.link_timeout_s = ev[1]
        _assert_as_from_scratch(link)


@settings(max_examples=200, deadline=None)
@given(
    st.lists(st.one_of(_rtt, st.just(-0.0), st.just(math.nan)), max_size=300),
    st.integers(0, 40),
)
def test_sorted_copy_is_sorted_of_the_deque_element_for_element(values, maxlen):
    """What ``sorted`` makes of the deque, the same objects in the same order (NaN and -0.0
    included), after every append, and the deque itself as a plain one keeps it."""
    d, plain = SortedDeque(maxlen=maxlen), deque(maxlen=maxlen)
    for i, x in enumerate(values):
        d.append(x)
        plain.append(x)
        assert list(d) == list(plain)
        if i % 3 == 0:  # read now and then: the copy is then moved on in place
            got, want = d.sorted_view(), sorted(plain)
            assert len(got) == len(want)
            assert all(a is b for a, b in zip(got, want, strict=True))
    assert d.p90() is _p90(plain)


def test_every_change_of_the_deque_is_seen():
    """Changes other than ``append`` make the sorted copy again."""
    d = SortedDeque([0.3, 0.1, 0.2], maxlen=5)
    assert d.sorted_view() == [0.1, 0.2, 0.3]
    for change, want in (
        (lambda: d.appendleft(0.05), [0.05, 0.1, 0.2, 0.3]),
        (lambda: d.remove(0.2), [0.05, 0.1, 0.3]),
        (lambda: d.extend([0.4, 0.0]), [0.0, 0.05, 0.1, 0.3, 0.4]),
        (lambda: d.pop(), [0.05, 0.1, 0.3, 0.4]),
        (lambda: d.popleft(), [0.1, 0.3, 0.4]),
        (lambda: d.insert(0, 0.9), [0.1, 0.3, 0.4, 0.9]),
        (lambda: d.__setitem__(0, 0.01), [0.01, 0.1, 0.3, 0.4]),
        (lambda: d.__delitem__(1), [0.01, 0.1, 0.4]),
        (lambda: d.extendleft([0.7]), [0.01, 0.1, 0.4, 0.7]),
        (lambda: d.__iadd__([0.2]), [0.01, 0.1, 0.2, 0.4, 0.7]),
        (lambda: d.rotate(2), [0.01, 0.1, 0.2, 0.4, 0.7]),
        (lambda: d.clear(), []),
    ):
        change()
        assert d.sorted_view() == want == sorted(d)
    assert d.p90() is None
    copy = SortedDeque([0.2, 0.1], maxlen=3).copy()
    assert type(copy) is SortedDeque and copy.maxlen == 3 and copy.p90() == 0.1


def test_a_plain_deque_is_still_sorted_each_time():
    """A link whose round trips are a plain deque (tests build such links) gets the p90 the
    sort gives, as before."""
    link = PymavlinkLink("udpin:127.0.0.1:0")
    link._step_rtt_s = deque([0.3, 0.1, 0.2, 0.5], maxlen=200)
    assert link._rtt_p90() == 0.3
    link._step_rtt_s.append(0.0)
    assert link._rtt_p90() == 0.3
    link._step_rtt_s.clear()
    assert link._rtt_p90() is None
    assert type(PymavlinkLink("udpin:127.0.0.1:0")._step_rtt_s) is SortedDeque
