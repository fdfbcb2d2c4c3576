"""The companion's routing, mission protocol and schedule, pure (fake links, a given clock)."""

from __future__ import annotations

import math

from pymavlink.dialects.v20 import common as mavlink

from gcs_ilc.onboard.companion import (
    PX4_AUTO_LOITER,
    PX4_OFFBOARD,
    TYPE_MASK_POSITION_YAW,
    Companion,
)
from gcs_ilc.onboard.protocol import encode_trial


class FakeLink:
    """pymavlink-connection-shaped: ``mav`` encodes into ``out``, ``recv_msg`` pops ``inbox``."""

    def __init__(self):
        self.out_raw: list[bytes] = []
        self.mav = mavlink.MAVLink(self, srcSystem=255, srcComponent=191)
        self.inbox: list = []

    def write(self, buf):
        self.out_raw.append(bytes(buf))

    def recv_msg(self):
        return self.inbox.pop(0) if self.inbox else None

    def sent(self):
        rx = mavlink.MAVLink(None)
        msgs = []
        for raw in self.out_raw:
            msgs.extend(rx.parse_buffer(raw) or [])
        return msgs


def frame(sysid, compid, encode):
    """A message as received: encoded by (sysid, compid), parsed back (raw bytes kept)."""
    tx = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    raw = encode(tx).pack(tx)
    (msg,) = mavlink.MAVLink(None).parse_buffer(raw)
    return msg


def autopilot(encode):
    return frame(1, 1, encode)


def ground(encode):
    return frame(255, 190, encode)


def vehicle_state(mode=PX4_AUTO_LOITER, armed=True, landed=2):
    base = 128 if armed else 0
    return [
        autopilot(lambda m: m.heartbeat_encode(2, 12, base | 1, mode, 4)),
        autopilot(lambda m: m.extended_sys_state_encode(0, landed)),
        autopilot(lambda m: m.local_position_ned_encode(0, 1.0, 2.0, -5.0, 0, 0, 0)),
        autopilot(lambda m: m.attitude_encode(0, 0, 0, 0.25, 0, 0, 0)),
    ]


def is_named(m, name):
    return m.get_type() == "NAMED_VALUE_FLOAT" and m.name == name


def make():
    ap, gcs = FakeLink(), FakeLink()
    return Companion(ap, gcs, autopilot_timeout_s=1.0), ap, gcs


def upload(comp, gcs, items, now):
    gcs.inbox.append(ground(lambda m: m.mission_count_encode(1, 191, len(items), 0)))
    comp.poll(now)
    for seq, it in enumerate(items):
        gcs.inbox.append(
            ground(
                lambda m, seq=seq, it=it: m.mission_item_int_encode(
                    1, 191, seq, 2, it["command"], 0, 1, it["param1"], it["param2"],
                    it["param3"], it["param4"], 0, 0, 0.0, 0,
                )
            )
        )  # fmt: skip
        comp.poll(now)


def test_routes_other_traffic_byte_for_byte_and_keeps_its_own():
    comp, ap, gcs = make()
    hb = autopilot(lambda m: m.heartbeat_encode(2, 12, 1, PX4_AUTO_LOITER, 3))
    ap.inbox.append(hb)
    comp.poll(0.0)
    assert hb.get_msgbuf() in gcs.out_raw  # forwarded unchanged
    to_autopilot = ground(lambda m: m.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))
    to_us = ground(lambda m: m.mission_request_list_encode(1, 191, 0))
    gcs.inbox += [to_autopilot, to_us]
    comp.poll(0.1)
    assert to_autopilot.get_msgbuf() in ap.out_raw
    assert to_us.get_msgbuf() not in ap.out_raw
    (count,) = [m for m in gcs.sent() if m.get_type() == "MISSION_COUNT"]
    assert count.count == 0 and count.get_srcComponent() == 191 and count.get_srcSystem() == 1


def test_upload_decodes_the_trial_and_answers_errors():
    comp, ap, gcs = make()
    ap.inbox += vehicle_state()
    comp.poll(0.0)
    upload(comp, gcs, encode_trial([1.0, 2.0, 3.0, 4.0], 0.05, 9), 0.1)
    acks = [m.type for m in gcs.sent() if m.get_type() == "MISSION_ACK"]
    assert acks == [0] and comp.trial.headings_deg == (1.0, 2.0, 3.0, 4.0)
    bad = encode_trial([1.0, 2.0, 3.0, 4.0], 0.05, 9)
    bad[1]["param1"] = 5.0
    upload(comp, gcs, bad, 0.2)
    acks = [m.type for m in gcs.sent() if m.get_type() == "MISSION_ACK"]
    assert acks == [0, 1] and comp.trial.trial_id == 9  # the good one is kept


def test_flies_on_absolute_deadlines_and_stops_when_late():
    comp, ap, gcs = make()
    ap.inbox += vehicle_state()
    comp.poll(0.0)
    comp.offset_ns = 5e9  # autopilot clock = local + 5 s
    upload(comp, gcs, encode_trial([10.0, 20.0, 30.0, 40.0, 50.0], 0.1, 4), 0.0)
    gcs.inbox.append(ground(lambda m: m.command_long_encode(1, 191, 31010, 0, 4, 0, 0, 0, 0, 0, 0)))
    comp.poll(1.0)
    ack = [m for m in gcs.sent() if m.get_type() == "COMMAND_ACK"][-1]
    assert (ack.command, ack.result) == (31010, 0)
    ap.inbox += vehicle_state(mode=PX4_OFFBOARD)
    comp.poll(1.05)  # OFFBOARD seen: t0 = 1.05
    for now in (1.05, 1.10, 1.149, 1.1501, 1.2503):
        ap.inbox += vehicle_state(mode=PX4_OFFBOARD)
        comp.poll(now)
    sps = [m for m in ap.sent() if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]
    trial = [m for m in sps if m.type_mask == TYPE_MASK_POSITION_YAW and m.time_boot_ms >= 6050]
    assert [round(math.degrees(m.yaw), 4) for m in trial] == [10.0, 20.0, 30.0]
    assert {(m.x, m.y, m.z) for m in sps} == {(1.0, 2.0, -5.0)}  # the hover point
    stamps = [m.time_boot_ms for m in gcs.sent() if is_named(m, "ilc_k")]
    assert stamps == [6050, 6150, 6250]  # t0 + k * Ts on the autopilot clock
    ap.inbox += vehicle_state(mode=PX4_OFFBOARD)
    comp.poll(1.46)  # sample 3 was due at 1.35: more than half a sample ago
    stops = [m.value for m in gcs.sent() if is_named(m, "ilc_stop")]
    assert stops == [8.0] and comp.state == "idle"
    modes = [m for m in ap.sent() if m.get_type() == "COMMAND_LONG" and m.command == 176]
    assert (modes[-1].param2, modes[-1].param3) == (4, 3)  # back to Hold


def test_a_silent_autopilot_stops_the_trial_a_silent_ground_does_not():
    comp, ap, gcs = make()
    ap.inbox += vehicle_state()
    comp.poll(0.0)
    upload(comp, gcs, encode_trial([0.0] * 50, 0.1, 2), 0.0)
    gcs.inbox.append(ground(lambda m: m.command_long_encode(1, 191, 31010, 0, 2, 0, 0, 0, 0, 0, 0)))
    comp.poll(0.1)
    now = 0.1
    # 1.6 s of autopilot traffic, nothing from the ground; polled every 40 ms, not on the
    # 50 ms grid of the deadlines: there a poll a float's 4e-17 s before one sent the sample at
    # the next, exactly half a sample late (stamped 50 ms late: a stop, as the ground judges it)
    for _ in range(40):
        now += 0.04
        ap.inbox += vehicle_state(mode=PX4_OFFBOARD)
        comp.poll(now)
    assert comp.state == "running" and comp.k > 10
    comp.poll(now + 1.2)  # the autopilot silent for more than 1 s
    stops = [m.value for m in gcs.sent() if is_named(m, "ilc_stop")]
    assert stops == [10.0] and comp.state == "idle"


def test_refusals_name_the_reason():
    comp, ap, gcs = make()
    ap.inbox += vehicle_state(armed=False, landed=1)
    comp.poll(0.0)
    gcs.inbox.append(ground(lambda m: m.command_long_encode(1, 191, 31010, 0, 2, 0, 0, 0, 0, 0, 0)))
    comp.poll(0.1)
    upload(comp, gcs, encode_trial([0.0], 0.1, 2), 0.2)
    for trial_id in (3, 2):
        gcs.inbox.append(
            ground(
                lambda m, t=trial_id: m.command_long_encode(1, 191, 31010, 0, t, 0, 0, 0, 0, 0, 0)
            )
        )
        comp.poll(0.3)
    acks = [(m.result, m.result_param2) for m in gcs.sent() if m.get_type() == "COMMAND_ACK"]
    assert acks == [(2, 5), (2, 6), (2, 2)]  # no upload, wrong id, disarmed


def test_a_lost_item_is_asked_for_again_and_the_upload_completes():
    comp, ap, gcs = make()
    ap.inbox += vehicle_state()
    comp.poll(0.0)
    items = encode_trial([1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0], 0.1, 8)
    gcs.inbox.append(ground(lambda m: m.mission_count_encode(1, 191, len(items), 0)))
    comp.poll(0.0)
    now, lost = 0.0, {1}  # item 1 is lost the first time
    while comp.trial is None and now < 5.0:
        now += 0.1
        requests = [m for m in gcs.sent() if m.get_type() == "MISSION_REQUEST_INT"]
        gcs.out_raw.clear()
        for r in requests:
            if r.seq in lost:
                lost.discard(r.seq)
                continue
            it = items[r.seq]
            gcs.inbox.append(
                ground(
                    lambda m, s=r.seq, it=it: m.mission_item_int_encode(
                        1, 191, s, 2, it["command"], 0, 1, it["param1"], it["param2"],
                        it["param3"], it["param4"], 0, 0, 0.0, 0,
                    )
                )
            )  # fmt: skip
        comp.poll(now)
    assert comp.trial is not None and comp.trial.headings_deg[:7] == tuple(range(1, 8))
    assert 0.5 <= now < 1.5  # one re-request after MISSION_RETRY_S


def _flying(headings, trial_id=4):
    """A companion that started ``headings`` at Ts = 0.1 s; OFFBOARD seen at 1.05 (t0)."""
    comp, ap, gcs = make()
    ap.inbox += vehicle_state()
    comp.poll(0.0)
    comp.offset_ns = 5e9  # autopilot clock = local + 5 s
    upload(comp, gcs, encode_trial(headings, 0.1, trial_id), 0.0)
    gcs.inbox.append(
        ground(lambda m: m.command_long_encode(1, 191, 31010, 0, trial_id, 0, 0, 0, 0, 0, 0))
    )
    comp.poll(1.0)
    ap.inbox += vehicle_state(mode=PX4_OFFBOARD)
    comp.poll(1.05)
    return comp, ap, gcs


def test_a_late_setpoint_goes_out_stamped_when_sent_and_the_last_is_flown_its_whole_sample():
    comp, ap, gcs = _flying([10.0, 20.0, 30.0])
    for now in (1.199, 1.2501, 1.34):  # sample 1 due at 1.15 goes 49 ms late: under half a sample
        ap.inbox += vehicle_state(mode=PX4_OFFBOARD)
        comp.poll(now)
    stamps = [m.time_boot_ms for m in gcs.sent() if is_named(m, "ilc_k")]
    assert stamps == [6050, 6199, 6250]  # the real send times
    assert comp.state == "running"  # sample 2 (sent at 1.2501) is flown until 1.35
    assert not [m for m in ap.sent() if m.get_type() == "COMMAND_LONG" and m.param2 == 4]
    ap.inbox += vehicle_state(mode=PX4_OFFBOARD)
    comp.poll(1.3502)
    assert [m.value for m in gcs.sent() if is_named(m, "ilc_done")] == [4.0]
    modes = [m for m in ap.sent() if m.get_type() == "COMMAND_LONG" and m.command == 176]
    assert (modes[-1].param2, modes[-1].param3) == (4, 3)  # then Hold


def test_half_a_sample_late_stops_the_trial():
    comp, ap, gcs = _flying([10.0, 20.0, 30.0])
    ap.inbox += vehicle_state(mode=PX4_OFFBOARD)
    comp.poll(1.2001)  # sample 1 was due at 1.15
    assert [m.value for m in gcs.sent() if is_named(m, "ilc_stop")] == [8.0]
    assert [m.time_boot_ms for m in gcs.sent() if is_named(m, "ilc_k")] == [6050]


def test_the_record_is_sent_again_window_by_window_until_the_next_trial():
    comp, ap, gcs = _flying([10.0, 20.0, 30.0])
    for now in (1.1501, 1.2501, 1.3502):
        ap.inbox += vehicle_state(mode=PX4_OFFBOARD)
        comp.poll(now)
    gcs.out_raw.clear()
    gcs.inbox.append(  # samples sent 100 ms to 201 ms after t0
        ground(lambda m: m.command_long_encode(1, 191, 31011, 0, 4, 100, 201, 0, 0, 0, 0))
    )
    comp.poll(2.0)
    got = [(m.name, m.value) for m in gcs.sent() if m.get_type() == "NAMED_VALUE_FLOAT"]
    assert [v for name, v in got if name == "ilc_k"] == [1.0, 2.0]
    assert ("ilc_start", 4.0) in got and ("ilc_n", 3.0) in got and ("ilc_rse", 4.0) in got
    gcs.out_raw.clear()
    gcs.inbox.append(ground(lambda m: m.command_long_encode(1, 191, 31011, 0, 4, 0, 0, 0, 0, 0, 0)))
    comp.poll(2.1)  # a window 0..0: all of it
    assert [m.value for m in gcs.sent() if is_named(m, "ilc_k")] == [0.0, 1.0, 2.0]


def test_normal_scheduling_when_no_priority_is_asked():
    from gcs_ilc.onboard.companion import real_time_priority

    assert real_time_priority(0) == "normal scheduling (--rt-priority 0)"


def test_a_hold_between_two_turns_stops_the_trial_though_offboard_is_back_when_judged():
    """Two heartbeats read in one turn, Hold then OFFBOARD: the setpoints sent in Hold were
    dropped by PX4, so the trial is stopped (reason 1), not flown on with a sample missing."""
    comp, ap, gcs = _flying([10.0, 20.0, 30.0, 40.0])
    ap.inbox += vehicle_state(mode=PX4_OFFBOARD)
    comp.poll(1.1501)
    ap.inbox += vehicle_state(mode=PX4_AUTO_LOITER) + vehicle_state(mode=PX4_OFFBOARD)
    comp.poll(1.2501)
    assert [m.value for m in gcs.sent() if is_named(m, "ilc_stop")] == [1.0]
    assert comp.state == "idle" and comp.last_end == (3, 1)  # sample 2 left first
    assert not [m for m in gcs.sent() if is_named(m, "ilc_done")]


def test_after_its_own_hold_a_start_waits_for_a_newer_heartbeat_showing_offboard():
    """The last heartbeat still says OFFBOARD after a Hold (the companion's at a trial's end,
    or the ground station's before an upload; PX4 sends HEARTBEAT at 1 Hz): the next trial
    asks for OFFBOARD and for a heartbeat, and starts only on one received after its start,
    not at once into a Hold that drops its setpoints."""
    comp, ap, gcs = _flying([10.0, 20.0])
    for now in (1.1501, 1.2502):
        ap.inbox += vehicle_state(mode=PX4_OFFBOARD)
        comp.poll(now)
    assert [m.value for m in gcs.sent() if is_named(m, "ilc_done")] == [4.0]
    upload(comp, gcs, encode_trial([30.0, 40.0], 0.1, 5), 1.3)
    ap.out_raw.clear()
    gcs.inbox.append(ground(lambda m: m.command_long_encode(1, 191, 31010, 0, 5, 0, 0, 0, 0, 0, 0)))
    comp.poll(1.31)  # no heartbeat since the Hold: its OFFBOARD is stale
    assert comp.state == "preroll"
    modes = [m for m in ap.sent() if m.get_type() == "COMMAND_LONG" and m.command == 176]
    assert modes and modes[0].param2 == 6  # OFFBOARD asked for again
    asked = [m for m in ap.sent() if m.get_type() == "COMMAND_LONG" and m.command == 512]
    assert asked and asked[0].param1 == 0  # and a HEARTBEAT now
    assert [m.value for m in gcs.sent() if is_named(m, "ilc_start")] == [4.0]
    ap.inbox += vehicle_state(mode=PX4_OFFBOARD)
    comp.poll(1.4)
    assert comp.state == "running" and comp.t0 == 1.4


def test_a_sample_is_stamped_with_its_send_time_after_the_turns_other_work():
    """A sample that falls due while a turn routes frames goes out after the turn's heartbeat
    and TIMESYNC; if that work took time, its stamp is when it left, not when the turn's
    duties began (a stamp earlier than the send under-reports the lateness)."""
    comp, ap, gcs = _flying([10.0, 20.0, 30.0])
    t = [1.149]  # sample 1 is due at 1.15: not yet when the turn starts
    ap_write, gcs_write = ap.write, gcs.write
    setpoint_at = []

    def to_ground(buf):  # each frame to the ground takes 10 ms of the clock
        t[0] += 0.010
        gcs_write(buf)

    def to_autopilot(buf):
        if mavlink.MAVLink(None).parse_buffer(bytes(buf))[0].get_type().startswith("SET_POS"):
            setpoint_at.append(t[0])
        ap_write(buf)

    gcs.write, ap.write = to_ground, to_autopilot
    comp.next_heartbeat = 0.0  # a heartbeat is due this turn
    ap.inbox += vehicle_state(mode=PX4_OFFBOARD)  # 4 frames routed to the ground: 40 ms
    comp.poll(clock=lambda: t[0])
    (k1,) = [m for m in gcs.sent() if is_named(m, "ilc_k") and m.value == 1.0]
    (sp,) = setpoint_at
    assert sp > 1.19  # it left after the routing and the heartbeat
    assert k1.time_boot_ms == comp.vehicle_ms(sp)
    assert abs(comp.late_max_s - (sp - 1.15)) < 1e-9  # its lateness too


def _start_cmd(trial_id, confirmation):
    return ground(
        lambda m: m.command_long_encode(1, 191, 31010, confirmation, trial_id, 0, 0, 0, 0, 0, 0)
    )


def _acks(gcs):
    return [m.result for m in gcs.sent() if m.get_type() == "COMMAND_ACK" and m.command == 31010]


def test_a_retransmitted_start_is_acknowledged_and_does_not_fly_the_trial_again():
    """The ground station sends MAV_CMD_USER_1 again (confirmation 1, 2, ...) when neither its
    ACK nor the trial's start reached it in time. While the trial flies, and after it ended,
    that retransmission is the start already made: ACCEPTED, and the vehicle is not taken into
    OFFBOARD for a second flight. A new command (confirmation 0) starts it again."""
    comp, ap, gcs = _flying([10.0, 20.0])
    gcs.inbox.append(_start_cmd(4, 1))  # while it flies
    ap.inbox += vehicle_state(mode=PX4_OFFBOARD)
    comp.poll(1.1501)
    assert _acks(gcs) == [0, 0] and comp.state == "running"
    ap.inbox += vehicle_state(mode=PX4_OFFBOARD)
    comp.poll(1.2502)
    assert [m.value for m in gcs.sent() if is_named(m, "ilc_done")] == [4.0]
    ap.out_raw.clear()
    for confirmation in (1, 2):  # after its end
        gcs.inbox.append(_start_cmd(4, confirmation))
        ap.inbox += vehicle_state(mode=PX4_AUTO_LOITER)
        comp.poll(1.3 + 0.01 * confirmation)
    assert _acks(gcs) == [0, 0, 0, 0] and comp.state == "idle"
    sent = [m.get_type() for m in ap.sent()]
    assert "SET_POSITION_TARGET_LOCAL_NED" not in sent and "COMMAND_LONG" not in sent
    assert [m.value for m in gcs.sent() if is_named(m, "ilc_start")] == [4.0]
    gcs.inbox.append(_start_cmd(4, 0))  # asked for anew
    comp.poll(1.4)
    assert comp.state == "preroll" and _acks(gcs)[-1] == 0


def test_a_refused_start_sent_again_is_judged_again():
    comp, ap, gcs = make()
    ap.inbox += vehicle_state(landed=1)  # on the ground: refused (reason 3)
    comp.poll(0.0)
    upload(comp, gcs, encode_trial([10.0, 20.0], 0.1, 4), 0.0)
    gcs.inbox.append(_start_cmd(4, 0))
    comp.poll(0.1)
    ap.inbox += vehicle_state()  # in the air now
    gcs.inbox.append(_start_cmd(4, 1))
    comp.poll(0.2)
    assert _acks(gcs) == [2, 0] and comp.state == "preroll"


def _timesync_answer(ts1_s, tc1_s):
    return autopilot(lambda m: m.timesync_encode(round(tc1_s * 1e9), round(ts1_s * 1e9)))


def test_the_clock_offset_comes_from_answers_to_its_own_timesync_requests_only():
    """The ground station's TIMESYNC requests pass through the companion to the autopilot and
    their answers back through it to the ground. Their ts1 is the ground's clock: from another
    computer, 0.3 s behind ours here, such an answer read as our own gave an offset 150 ms
    wrong; from this computer, its round trip includes the ground -> companion leg, and the
    midpoint is not when the autopilot stamped it. Neither moves the offset; both are routed."""
    comp, ap, gcs = make()
    ap.inbox += vehicle_state()
    comp.poll(10.0)  # the autopilot known: our first TIMESYNC request, ts1 = 10.0 s
    (ours,) = [m for m in ap.sent() if m.get_type() == "TIMESYNC"]
    assert (ours.tc1, ours.ts1) == (0, 10_000_000_000)
    # autopilot clock = ours + 5 s; each leg to or from it takes 0.1 ms
    foreign = _timesync_answer(9.6999, 15.0)  # from a ground 0.3 s behind, asked at our 9.9999
    ap.inbox.append(foreign)
    comp.poll(10.0001)
    assert comp.offset_ns is None
    assert foreign.get_msgbuf() in gcs.out_raw  # on to the ground station
    ap.inbox.append(_timesync_answer(10.0, 15.0001))
    comp.poll(10.0002)
    assert comp.offset_ns == 5e9 and comp.offset_rtt_ns == 2e5
    # a ground on this computer: asked at 10.50062, 0.08 ms to reach us, answered at 10.5008,
    # back at 10.5009: a 0.28 ms "round trip", within 1.5 x our best 0.2 ms: it was taken, 40 us
    # off (its midpoint is 40 us before the autopilot's stamp)
    ap.inbox.append(_timesync_answer(10.50062, 15.5008))
    comp.poll(10.5009)
    assert comp.offset_ns == 5e9
    ap.inbox.append(_timesync_answer(10.0, 15.0001))  # our answer again: used once
    comp.poll(10.6)
    assert comp.offset_ns == 5e9 and comp.vehicle_ms(11.0) == 16_000


def test_the_clock_offset_follows_a_drifting_autopilot_clock():
    """The autopilot's clock runs 50 ppm fast against ours (two computers' clocks drift
    apart). One early answer came back in 0.1 ms, every later one in 0.3 ms. The offset in use
    is the fastest answer's of the last TIMESYNC_WINDOW: it follows the drift. Kept from the
    fastest answer ever (the old rule: only an answer within 1.5 x the best counts), it stayed
    at the first one's, 1.5 ms behind after 30 s."""
    from gcs_ilc.onboard.companion import TIMESYNC_WINDOW

    comp, ap, gcs = make()
    ap.inbox += vehicle_state()

    def autopilot_s(local_s):
        return 5.0 + local_s * (1 + 50e-6)

    for i in range(31):
        t = 10.0 + i
        comp.poll(t)  # our request at t (the autopilot is kept fresh)
        ts1 = [m for m in ap.sent() if m.get_type() == "TIMESYNC"][-1].ts1
        assert ts1 == round(t * 1e9)
        rtt = 1e-4 if i == 0 else 3e-4
        ap.inbox.append(_timesync_answer(t, autopilot_s(t + rtt / 2)))
        ap.inbox += vehicle_state()
        comp.poll(t + rtt)
    truth_ns = (autopilot_s(40.0) - 40.0) * 1e9
    # the window's fastest answer is at most TIMESYNC_WINDOW s old: 50 ppm of that
    assert abs(comp.offset_ns - truth_ns) <= 50e-6 * TIMESYNC_WINDOW * 1e9 + 1e3
    assert comp.offset_rtt_ns == 3e5


def test_a_start_refused_after_a_flown_trial_is_judged_again_when_retransmitted():
    """Trial 4 flown, then started anew (confirmation 0) on the ground: refused (landed). Its
    DENIED lost, the ground station retransmits it (confirmation 1): still on the ground, so
    still refused. The retransmission of the start made before must not answer it."""
    comp, ap, gcs = _flying([10.0, 20.0])
    ap.inbox += vehicle_state(mode=PX4_OFFBOARD)
    comp.poll(1.1501)
    ap.inbox += vehicle_state(mode=PX4_OFFBOARD)
    comp.poll(1.2502)
    assert [m.value for m in gcs.sent() if is_named(m, "ilc_done")] == [4.0]
    for confirmation in (0, 1):
        ap.inbox += vehicle_state(landed=1)
        gcs.inbox.append(_start_cmd(4, confirmation))
        comp.poll(1.3 + 0.01 * confirmation)
    assert _acks(gcs)[-2:] == [2, 2] and comp.state == "idle"


def test_the_clock_offset_follows_an_autopilot_clock_that_jumped():
    """PX4 rebooted: its clock restarts. The first answer after it, slower than the window's
    fastest (of the old clock), gives the new offset at once: the window is of a clock that is
    gone (PX4's own filter resets on such a jump: Timesync::update)."""
    comp, ap, gcs = make()
    ap.inbox += vehicle_state()
    comp.poll(10.0)
    ap.inbox.append(_timesync_answer(10.0, 15.0001))  # autopilot = ours + 5 s, 0.2 ms round trip
    comp.poll(10.0002)
    assert comp.offset_ns == 5e9
    ap.inbox += vehicle_state()
    comp.poll(11.0)  # the next request
    ts1 = [m for m in ap.sent() if m.get_type() == "TIMESYNC"][-1].ts1
    assert ts1 == 11_000_000_000
    ap.inbox.append(_timesync_answer(11.0, 0.50015))  # rebooted: 0.5 s up; 0.3 ms round trip
    comp.poll(11.0003)
    assert comp.offset_ns == -10.5e9 and comp.offset_rtt_ns == 3e5
