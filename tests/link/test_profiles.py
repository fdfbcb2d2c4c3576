"""Autopilot profiles: the tables and the few behaviours that differ (pure, no sockets)."""

import math

import pytest

from gcs_ilc.link import profiles as p


def test_px4_custom_mode_is_main_shifted_16_and_sub_shifted_24():
    assert p.PX4_OFFBOARD == 0x00060000
    assert p.PX4_AUTO_LOITER == 0x03040000
    assert p.PX4.set_mode_params(p.PX4_AUTO_LOITER, armed=True) == (129.0, 4.0, 3.0)
    assert p.PX4.set_mode_params(p.PX4_OFFBOARD, armed=False) == (1.0, 6.0, 0.0)


def test_ardupilot_mode_is_the_mode_number_in_param2():
    assert p.ARDUPILOT.set_mode_params(p.COPTER_GUIDED, armed=False) == (1.0, 4.0, 0.0)
    assert p.ARDUPILOT.mode_name(17) == "BRAKE"
    # PX4's OFFBOARD main mode 6 means RTL on ArduCopter: the profiles never mix them up
    assert p.ARDUPILOT.mode_name(6) == "RTL"
    assert p.ARDUPILOT.follow_mode == 4 and p.PX4.follow_mode == 6 << 16


def test_choose_profile_from_the_heartbeat():
    assert p.choose_profile(p.MAV_AUTOPILOT_PX4) is p.PX4
    assert p.choose_profile(p.MAV_AUTOPILOT_PX4, ideal=True) is p.IDEAL
    assert p.choose_profile(p.MAV_AUTOPILOT_ARDUPILOTMEGA) is p.ARDUPILOT
    with pytest.raises(p.UnsupportedAutopilot, match="got autopilot 8"):
        p.choose_profile(8)


def test_px4_offboard_loss_reads_com_obl_rc_act():
    # default 0 = Position mode: POSCTL after a setpoint gap of COM_OF_LOSS_T is the failsafe
    kind, text = p.PX4.judge_mode_change(p.PX4_POSCTL, since_last_step_s=1.2)
    assert kind == "link" and "COM_OBL_RC_ACT" in text
    # the same mode while our setpoints were flowing: a pilot
    kind, text = p.PX4.judge_mode_change(p.PX4_POSCTL, since_last_step_s=0.1)
    assert kind == "pilot" and "POSCTL" in text
    # without manual control Position mode cannot run: PX4 falls through to Hold (AUTO.LOITER)
    assert p.PX4.judge_mode_change(p.PX4_AUTO_LOITER, since_last_step_s=1.5)[0] == "link"
    # COM_OBL_RC_ACT = 4 (Land): POSCTL is a pilot even after a gap, AUTO.LAND is the failsafe
    assert p.PX4.judge_mode_change(p.PX4_POSCTL, 5.0, failsafe_param_value=4)[0] == "pilot"
    assert p.PX4.judge_mode_change(p.PX4_AUTO_LAND, 5.0, failsafe_param_value=4)[0] == "link"


def test_ardupilot_guided_has_no_setpoint_timeout_so_a_mode_change_is_a_pilot():
    for mode in (p.COPTER_LOITER, p.COPTER_RTL, p.COPTER_LAND):
        assert p.ARDUPILOT.judge_mode_change(mode, since_last_step_s=30.0)[0] == "pilot"


def test_airborne_start_needs_armed_in_air_and_holding():
    ok = p.airborne_problem(p.PX4, True, p.MAV_LANDED_STATE_IN_AIR, p.PX4_AUTO_LOITER)
    assert ok is None
    assert "disarmed" in p.airborne_problem(p.PX4, False, 2, p.PX4_AUTO_LOITER)
    assert "on the ground" in p.airborne_problem(p.PX4, True, 1, p.PX4_AUTO_LOITER)
    assert "EXTENDED_SYS_STATE" in p.airborne_problem(p.PX4, True, None, p.PX4_AUTO_LOITER)
    assert "POSCTL, not holding" in p.airborne_problem(p.PX4, True, 2, p.PX4_POSCTL)
    assert p.airborne_problem(p.ARDUPILOT, True, 2, p.COPTER_BRAKE) is None
    assert "STABILIZE" in p.airborne_problem(p.ARDUPILOT, True, 2, p.COPTER_STABILIZE)


def test_takeoff_altitude_param7():
    assert p.takeoff_altitude_param(p.PX4, 5.0, amsl_now_m=488.0) == 493.0
    assert p.takeoff_altitude_param(p.ARDUPILOT, 5.0, amsl_now_m=None) == 5.0
    with pytest.raises(ValueError, match="AMSL"):
        p.takeoff_altitude_param(p.PX4, 5.0, amsl_now_m=math.nan)


def test_only_ideal_has_a_player_and_echoes():
    assert p.IDEAL.has_player and p.IDEAL.echoes_targets and not p.IDEAL.real
    assert not p.PX4.has_player and not p.ARDUPILOT.has_player


def test_integer_parameters_bytewise_or_c_cast():
    import struct

    as_float = struct.unpack("<f", struct.pack("<i", 5))[0]  # PX4's bytewise COM_OBL_RC_ACT = 5
    assert p.decode_param(as_float, 6, bytewise=True) == 5.0
    assert p.decode_param(5.0, 6, bytewise=False) == 5.0  # ArduPilot: a C cast
    assert p.decode_param(1.5, 9, bytewise=True) == 1.5  # REAL32 as it is
