"""The lockstep timeouts and give-up budgets, kept between steps: after every new round trip
or loss figure they are what computing them from scratch gives (the formulas as they were
before anything was kept), so caching them changes no timing decision."""

import math
import threading
import time
from collections import deque
from unittest import mock

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gcs_ilc.link.commands import (
    GIVE_UP_ODDS,
    MAX_TRIES,
    CommandService,
    LinkQuality,
    SortedDeque,
    VersionedDeque,
)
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


def _window(link):
    if link.lockstep_window is not None:
        return max(1, int(link.lockstep_window))
    rtt = _p90(link._step_rtt_s)
    if rtt is None:
        return link.LOCKSTEP_WINDOW_MIN
    cover = 1 + math.ceil(rtt / link.LOCKSTEP_STEP_WALL_S)
    return int(min(link.LOCKSTEP_WINDOW_MAX, max(link.LOCKSTEP_WINDOW_MIN, cover)))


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
    rtt = _p90(link._step_rtt_s)
    wait = (
        _step_timeout(link)
        if rtt is None
        else max(link.MIN_STEP_TIMEOUT_S, min(_step_timeout(link), 1.5 * rtt))
    )
    assert link._window_probe_timeout() == wait
    assert link._lockstep_window() == _window(link)
    assert link._lockstep_step_figures() == (_budget(link), wait, _window(link))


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


# ---------------------------------------------------------------- kept between steps, never stale

_beat = st.floats(0.5, 3.5, allow_nan=False)
_step_event = st.one_of(
    st.tuples(st.just("rtt"), _rtt),
    st.tuples(st.just("rtts: extend"), st.lists(_rtt, max_size=5)),
    st.tuples(st.just("rtts: +="), st.lists(_rtt, max_size=3)),
    st.tuples(st.just("rtts: *="), st.integers(0, 2)),
    st.tuples(st.just("rtts: popleft")),
    st.tuples(st.just("rtts: pop")),
    st.tuples(st.just("rtts: appendleft"), _rtt),
    st.tuples(st.just("rtts: set first"), _rtt),
    st.tuples(st.just("rtts: clear")),
    st.tuples(st.just("rtts: a new deque"), st.lists(_rtt, max_size=20), st.booleans()),
    st.tuples(st.just("heartbeat"), _beat),
    st.tuples(st.just("heartbeats: popleft")),
    st.tuples(st.just("heartbeats: clear, extend"), st.lists(_beat, max_size=70)),
    st.tuples(st.just("heartbeats: a new deque"), st.lists(_beat, max_size=70), st.booleans()),
    st.tuples(st.just("request"), st.integers(1, 6), st.booleans()),
    st.tuples(st.just("quality: set"), st.integers(0, 300), st.integers(0, 300)),
    st.tuples(st.just("timeout"), st.sampled_from([3.0, 12.0, 60.0])),
    st.tuples(st.just("step timeout floor"), st.sampled_from([0.001, 0.01, 0.05])),
    st.tuples(st.just("window"), st.sampled_from([None, 1, 4])),
    st.tuples(
        st.just("window setting"),
        st.just("LOCKSTEP_STEP_WALL_S"),
        st.sampled_from([1e-4, 1e-3, 1e-2]),
    ),
    st.tuples(st.just("window setting"), st.just("LOCKSTEP_WINDOW_MIN"), st.integers(1, 4)),
    st.tuples(st.just("window setting"), st.just("LOCKSTEP_WINDOW_MAX"), st.integers(4, 64)),
    st.tuples(st.just("p90 replaced"), st.sampled_from([None, 0.002, 0.3, "back"])),
    st.tuples(st.just("clock advance"), st.floats(0.0, 5.0, allow_nan=False)),
)


@settings(max_examples=200, deadline=None)
@given(st.lists(_step_event, max_size=300), st.integers(1, 30))
def test_figures_kept_between_steps_equal_the_uncached_computation_after_every_event(
    events, maxlen
):
    """The budget, the window's probe timeout and its size are kept from one lockstep step to
    the next and computed again only when what they depend on changed: after any sequence of
    round trips, heartbeats (the reader's append, or a test's clear and extend of the times, as
    tests/reliability/test_upload_stall.py does), requests, containers replaced, methods
    replaced on the link, settings changed and the clock moving, asked twice after each event
    (the second time from what was kept), each is what the formulas give from scratch."""
    link = PymavlinkLink("udpin:127.0.0.1:0")
    link._step_rtt_s = SortedDeque(maxlen=maxlen)
    clock = [1000.0]
    with mock.patch.object(time, "monotonic", lambda: clock[0]):
        _fly_events(link, events, maxlen, clock)


def _fly_events(link, events, maxlen, clock):
    t = 0.0
    for ev in events:
        kind, rtts = ev[0], link._step_rtt_s
        beats = link._state.heartbeat_times
        if kind == "rtt":
            rtts.append(ev[1])
        elif kind == "rtts: extend":
            rtts.extend(ev[1])
        elif kind == "rtts: +=":
            link._step_rtt_s += ev[1]
        elif kind == "rtts: *=":
            link._step_rtt_s *= ev[1]
        elif kind in ("rtts: popleft", "rtts: pop") and rtts:
            getattr(rtts, kind.split()[-1])()
        elif kind == "rtts: appendleft" and len(rtts) != rtts.maxlen:
            rtts.appendleft(ev[1])
        elif kind == "rtts: set first" and rtts:
            rtts[0] = ev[1]
        elif kind == "rtts: clear":
            rtts.clear()
        elif kind == "rtts: a new deque":
            link._step_rtt_s = (SortedDeque if ev[2] else deque)(ev[1], maxlen=maxlen)
        elif kind == "heartbeat":
            t += ev[1]
            with link._state_lock:  # as the reader thread appends them
                beats.append(t)
        elif kind == "heartbeats: popleft" and beats:
            beats.popleft()
        elif kind == "heartbeats: clear, extend":
            beats.clear()
            beats.extend(t + sum(ev[1][: i + 1]) for i in range(len(ev[1])))
            t += sum(ev[1])
        elif kind == "heartbeats: a new deque":
            times = [t + sum(ev[1][: i + 1]) for i in range(len(ev[1]))]
            t += sum(ev[1])
            link._state.heartbeat_times = (VersionedDeque if ev[2] else deque)(times, maxlen=64)
        elif kind == "request":
            link._quality.note(ev[1], ev[2])
        elif kind == "quality: set":
            link._quality.tries, link._quality.answered = ev[1] + ev[2], ev[1]
        elif kind == "timeout":
            link.link_timeout_s = ev[1]
        elif kind == "step timeout floor":
            link.MIN_STEP_TIMEOUT_S = ev[1]
        elif kind == "window":
            link.lockstep_window = ev[1]
        elif kind == "window setting":  # one at a time: each must be in the key by itself
            setattr(link, ev[1], ev[2])
        elif kind == "p90 replaced":
            if ev[1] == "back":
                link.__dict__.pop("_rtt_p90", None)
            else:
                link._rtt_p90 = lambda v=ev[1]: v
        elif kind == "clock advance":
            clock[0] += ev[1]  # none of the figures reads the clock: nothing may move
        for _ in range(2):
            _assert_kept_as_from_scratch(link)


def _assert_kept_as_from_scratch(link):
    """The kept figures against the formulas, with the link's ``_rtt_p90`` when replaced."""
    if "_rtt_p90" not in link.__dict__:
        _assert_as_from_scratch(link)
        return
    rtt = link._rtt_p90()
    floor = link.MIN_STEP_TIMEOUT_S
    timeout = max(floor, 0.05) if rtt is None else max(floor, 4.0 * rtt)
    budget = min(
        max(LINK_TIMEOUT_S, _probe_tries(link) * (timeout + 2.0 * (rtt or 0.0))),
        max(LINK_TIMEOUT_S, float(link.link_timeout_s)),
    )
    assert link._lockstep_step_budget_s() == budget
    wait = timeout if rtt is None else max(floor, min(timeout, 1.5 * rtt))
    assert link._window_probe_timeout() == wait
    window = link._lockstep_window()
    if link.lockstep_window is None:
        cover = 1 if rtt is None else 1 + math.ceil(rtt / link.LOCKSTEP_STEP_WALL_S)
        lo, hi = link.LOCKSTEP_WINDOW_MIN, link.LOCKSTEP_WINDOW_MAX
        assert window == (lo if rtt is None else int(min(hi, max(lo, cover))))
    assert link._lockstep_step_figures() == (budget, wait, window)


def test_the_figures_are_computed_again_only_when_an_input_changed(monkeypatch):
    """Asked at every step, the budget is computed once while nothing it depends on moves,
    and again after a round trip, a heartbeat or a request."""
    link = PymavlinkLink("udpin:127.0.0.1:0")
    computed = []
    real = CommandService._step_budget_s
    monkeypatch.setattr(
        CommandService, "_step_budget_s", lambda self: computed.append(1) or real(self)
    )
    for _ in range(5):
        link._lockstep_step_budget_s()
    assert len(computed) == 1
    for change in (
        lambda: link._step_rtt_s.append(0.001),
        lambda: link._state.heartbeat_times.append(1.0),
        lambda: link._quality.note(1, True),
    ):
        change()
        link._lockstep_step_budget_s()
        link._lockstep_step_budget_s()
    assert len(computed) == 4


def test_a_versioned_deque_moves_its_version_at_every_change():
    """Every method that changes the deque gives it a new version (also one that raised part
    way through, an extend whose iterable failed); reading leaves it."""
    d = VersionedDeque([1.0, 2.0], maxlen=4)
    seen = {d.version}

    def bad():
        yield 9.0
        raise RuntimeError

    for change in (
        lambda: d.append(3.0),
        lambda: d.appendleft(0.0),
        lambda: d.extend([4.0]),
        lambda: d.extendleft([5.0]),
        lambda: d.pop(),
        lambda: d.popleft(),
        lambda: d.insert(0, 7.0),
        lambda: d.remove(7.0),
        lambda: d.rotate(1),
        lambda: d.reverse(),
        lambda: d.__setitem__(0, 8.0),
        lambda: d.__delitem__(0),
        lambda: d.__iadd__([6.0]),
        lambda: d.__imul__(1),
        lambda: d.clear(),
    ):
        change()
        assert d.version not in seen
        seen.add(d.version)
    try:
        d.extend(bad())
    except RuntimeError:
        pass
    assert list(d) == [9.0] and d.version not in seen
    v = d.version
    assert (len(d), d[0], list(d), d.copy().maxlen) == (1, 9.0, [9.0], 4) and d.version == v
    assert SortedDeque([0.2], maxlen=2).version != SortedDeque([0.2], maxlen=2).version


@pytest.mark.parametrize(
    "setting, value",
    [("LOCKSTEP_STEP_WALL_S", 1e-4), ("LOCKSTEP_WINDOW_MIN", 20), ("LOCKSTEP_WINDOW_MAX", 10)],
)
def test_each_window_setting_changed_alone_moves_the_kept_window(setting, value):
    """The window is kept under its settings too: each changed by itself after a kept window
    (1 + ceil(2 ms / 0.12 ms) = 18 here) gives the window the formula gives."""
    link = PymavlinkLink("udpin:127.0.0.1:0")
    link._step_rtt_s.append(0.002)
    assert link._lockstep_step_figures()[2] == link._lockstep_window() == _window(link) == 18
    setattr(link, setting, value)
    assert link._lockstep_window() == _window(link) != 18
    assert link._lockstep_step_figures()[2] == _window(link)


@pytest.mark.parametrize("container", ["heartbeats", "round trips"])
def test_a_figure_asked_for_in_the_middle_of_a_change_is_not_kept_past_it(container):
    """The version moves after the change, and a sorted copy made during it is dropped: a
    budget computed while an extend is still under way (from its iterable, as another thread
    would between the change and the version) is computed again once the extend is done.
    Moving the version before the change, or keeping that sorted copy, fails this."""
    link = PymavlinkLink("udpin:127.0.0.1:0")
    if container == "heartbeats":
        target = link._state.heartbeat_times
        target.extend([0.0, 1.0, 2.0])
        more = [3.0, 6.5, 9.0]
    else:
        target = link._step_rtt_s
        target.extend([0.001, 0.002])
        more = [0.2, 5.0]  # p90 0.002 of the part, 0.2 of the whole
    link._lockstep_step_budget_s()

    def arriving():
        yield from more[:-1]
        link._quality.note(1, True)  # a request answered meanwhile: the figure is computed
        link._lockstep_step_budget_s()  # from part of the change, before the version moves
        yield more[-1]

    target.extend(arriving())
    assert link._lockstep_step_budget_s() == _budget(link)


def test_copies_of_a_versioned_deque_are_new_and_whole():
    """copy and deepcopy make a deque of the same items with its own version (a deep copy
    gave a SortedDeque's sorted list its items twice)."""
    import copy as copying
    import pickle

    d = SortedDeque([0.3, 0.1], maxlen=4)
    assert d.p90() == 0.1  # the sorted list made
    for twin in (copying.copy(d), copying.deepcopy(d), pickle.loads(pickle.dumps(d))):
        assert type(twin) is SortedDeque and list(twin) == [0.3, 0.1] and twin.maxlen == 4
        assert twin.sorted_view() == [0.1, 0.3] and twin.version != d.version
    empty = VersionedDeque()
    assert copying.deepcopy(empty).version != empty.version


def test_the_reader_appending_heartbeats_never_leaves_a_stale_budget():
    """The reader thread appends heartbeats (under the state lock) while the flying thread
    asks for the budget without it: once the reader is done, the budget is the one its
    heartbeats give."""
    link = PymavlinkLink("udpin:127.0.0.1:0")
    beats = link._state.heartbeat_times
    done = threading.Event()

    def reader():
        for i in range(3000):
            with link._state_lock:
                beats.append(i * (1.0 if i % 3 else 2.7))  # a lossy stretch now and then
        done.set()

    th = threading.Thread(target=reader)
    th.start()
    while not done.is_set():
        link._lockstep_step_budget_s()
    th.join()
    assert link._lockstep_step_budget_s() == _budget(link)
    assert type(link._quality) is LinkQuality


def test_a_method_replaced_on_the_class_after_a_figure_was_kept_is_followed(monkeypatch):
    """A figure kept from the link's own methods is not served once one of them is replaced
    on the class (as a test's monkeypatch does): the replacement's answer counts at once."""
    link = PymavlinkLink("udpin:127.0.0.1:0")
    link._step_rtt_s.extend([0.001] * 5)
    before = (link._lockstep_step_budget_s(), link._window_probe_timeout())
    assert before == (_budget(link), max(link.MIN_STEP_TIMEOUT_S, min(0.01, 0.0015)))
    monkeypatch.setattr(PymavlinkLink, "_rtt_p90", lambda self: 0.25)
    assert link._window_probe_timeout() == 0.375  # 1.5 round trips of 0.25 s
    assert link._lockstep_step_budget_s() > before[0]
    monkeypatch.setattr(PymavlinkLink, "_try_failure_p", lambda self: 0.5)
    assert link._lockstep_step_budget_s() == link._step_budget_s()
    monkeypatch.undo()
    assert (link._lockstep_step_budget_s(), link._window_probe_timeout()) == before


def test_the_step_figures_follow_any_of_the_three_replaced(monkeypatch):
    """The figures a lockstep step asks for at once are each link method's answer: one
    replaced on the instance or the class after they were kept is followed at once."""
    link = PymavlinkLink("udpin:127.0.0.1:0")
    kept = link._lockstep_step_figures()
    assert kept == (
        link._lockstep_step_budget_s(),
        link._window_probe_timeout(),
        link._lockstep_window(),
    )
    for i, name in enumerate(
        ("_lockstep_step_budget_s", "_window_probe_timeout", "_lockstep_window")
    ):
        want = list(kept)
        want[i] = 123
        setattr(link, name, lambda: 123)
        assert link._lockstep_step_figures() == tuple(want)
        delattr(link, name)
        assert link._lockstep_step_figures() == kept
        monkeypatch.setattr(PymavlinkLink, name, lambda self: 123)
        assert link._lockstep_step_figures() == tuple(want)
        monkeypatch.undo()
        assert link._lockstep_step_figures() == kept
