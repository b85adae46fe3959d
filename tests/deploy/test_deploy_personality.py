"""The loopback personalities follow each firmware's documented conventions (deploy/vehicles/personality.py),
so the companion is tested against PX4 and ArduPilot rather than against its own assumptions."""
import time

import numpy as np
import pytest
from pymavlink import mavutil

from deploy.vehicles import frames as F
from deploy.vehicles.loopback_autopilot import LoopbackAutopilot
from deploy.vehicles.mavlink import custom_mode_of, decode_mode, mode_command
from deploy.vehicles.personality import decode_param, encode_param
from tests.deploy.loopback_thread import loopback
from tests.deploy.test_deploy_mavlink import _companion, _sent_message

M = mavutil.mavlink

# HEARTBEAT.custom_mode per firmware: PX4 px4_custom_mode.h (main mode << 16 | sub mode << 24: ALTCTL 2,
# OFFBOARD 6, AUTO 4 / LAND 6); ArduCopter mode.h (ALT_HOLD 2, LAND 9, GUIDED_NOGPS 20)
MODE_NUMBERS = [("px4", "pilot", 2 << 16), ("px4", "offboard", 6 << 16), ("px4", "land", (4 << 16) | (6 << 24)),
                ("ardupilot", "pilot", 2), ("ardupilot", "offboard", 20), ("ardupilot", "land", 9)]


@pytest.mark.parametrize("autopilot,mode,number", MODE_NUMBERS)
def test_mode_numbers_are_the_firmware_numbers(autopilot, mode, number):
    assert custom_mode_of(autopilot, mode) == number
    assert decode_mode(autopilot, number) == mode
    _, p2, p3 = mode_command(autopilot, mode)
    assert (int(p2) << 16 | int(p3) << 24 if autopilot == "px4" else int(p2)) == number


def test_param_encodings_differ_for_integers_only():
    # PX4 bytewise: the float's bits are the int32's (4 reads as 5.6e-45 if decoded as a cast); ArduPilot casts
    assert encode_param(4, M.MAV_PARAM_TYPE_INT32, True) == pytest.approx(5.605e-45, rel=1e-3)
    assert decode_param(encode_param(4, M.MAV_PARAM_TYPE_INT32, True), M.MAV_PARAM_TYPE_INT32, True) == 4.0
    assert encode_param(4, M.MAV_PARAM_TYPE_INT32, False) == 4.0
    assert encode_param(0.35, M.MAV_PARAM_TYPE_REAL32, True) == 0.35


def _thrust_msg(thrust):
    veh = _companion("thrust")
    veh.conn.mav.set_attitude_target_send(0, 1, 1, 7, [1.0, 0.0, 0.0, 0.0], 0, 0, 0, thrust)
    return _sent_message(veh)


@pytest.mark.parametrize("pers,params,meaning", [("px4", {}, "thrust"), ("ardupilot", {}, "climb"),
                                                 ("ardupilot", {"GUID_OPTIONS": 8}, "thrust")])
def test_thrust_meaning(pers, params, meaning):
    """ArduPilot GUIDED_NOGPS reads thrust as a climb rate (0.5 hold, 1 = WPNAV_SPEED_UP cm/s) unless
    GUID_OPTIONS bit 3; PX4 (and ArduPilot with the bit) as the collective around the hover parameter."""
    ap = LoopbackAutopilot(0, personality_name=pers, params=dict(params, **({"MOT_THST_HOVER": 0.5}
                                                                           if pers == "ardupilot" else {})))
    assert ap.handle(_thrust_msg(0.75))
    kind, value, _ = ap.setpoint
    assert kind == meaning
    if meaning == "climb":
        assert value == pytest.approx((0.75 - 0.5) * 2 * 250 / 100)     # m/s: half way to WPNAV_SPEED_UP
    else:
        R = ap.quad.R_wb
        assert value == pytest.approx(F.uz_from_thrust_norm(0.75, R, mass_kg=ap.quad.cfg.mass_kg,
                                                             hover_thrust_norm=0.5), rel=1e-5)
        assert value > 0


def test_ardupilot_ignores_velocity_setpoints_in_guided_nogps():
    ap = LoopbackAutopilot(0, personality_name="ardupilot", control="velocity")
    veh = _companion("velocity")
    veh.send_setpoint(-0.3, np.array([0.5, 0.0]))
    assert ap.handle(_sent_message(veh))
    assert ap.counters["setpoints_ignored"] == 1 and ap.setpoint[1] == 0.0


def _set_mode_msg(autopilot, mode):
    veh = _companion("thrust")
    p1, p2, p3 = mode_command(autopilot, mode)
    veh.conn.mav.command_long_send(1, 1, M.MAV_CMD_DO_SET_MODE, 0, p1, p2, p3, 0, 0, 0, 0)
    return _sent_message(veh)


def test_px4_offboard_needs_armed_and_a_setpoint_stream_ardupilot_does_not():
    ap = LoopbackAutopilot(0, personality_name="px4")
    ap.quad.armed = True
    ap.handle(_set_mode_msg("px4", "offboard"))
    assert ap.mode == "pilot"                                # no stream yet: refused
    ap.handle(_thrust_msg(0.5))
    ap.handle(_set_mode_msg("px4", "offboard"))
    assert ap.mode == "offboard"
    apm = LoopbackAutopilot(0, personality_name="ardupilot")
    apm.handle(_set_mode_msg("ardupilot", "offboard"))
    assert apm.mode == "offboard"


@pytest.mark.parametrize("pers,params,after", [("px4", {"COM_OBL_RC_ACT": 4}, ("land", False)),
                                               ("px4", {"COM_OBL_RC_ACT": 1}, ("pilot", False)),
                                               ("ardupilot", {}, ("offboard", True))])
def test_setpoint_loss_action(pers, params, after):
    """PX4: COM_OBL_RC_ACT (4 Land, else a hold mode); ArduPilot: level attitude and zero climb rate, still GUIDED."""
    ap = LoopbackAutopilot(0, personality_name=pers, params=params)
    ap.mode = "offboard"
    ap.setpoint = ("thrust", 2.0, np.array([1.0, 0.0]))
    ap._setpoint_loss()
    assert (ap.mode, ap.loss_hold) == after
    if after[1]:
        u, a = ap._offboard_command()
        assert np.all(a == 0) and abs(u) < 1e-9             # on the ground at rest: zero climb demand


def test_px4_lands_com_of_loss_t_after_the_last_setpoint():
    with loopback("px4", params={"COM_OBL_RC_ACT": 4, "COM_OF_LOSS_T": 0.8}) as (ap, v):
        v.arm()
        v.takeoff()
        for _ in range(50):
            v.tick(0.0, (0.0, 0.0))
        v.set_offboard()
        for _ in range(30):
            v.tick(0.0, (0.0, 0.0))
        t_last = ap.last_sp_wall
        while ap.mode != "land" and time.monotonic() - t_last < 5:
            time.sleep(0.01)
        dt = time.monotonic() - t_last
        assert ap.mode == "land" and ap.land_reason == "offboard_loss"
        assert 0.8 <= dt < 1.5, dt


def test_odometry_frames_covariance_and_px4_frame_check():
    veh = _companion("thrust")
    R = F.euler_zyx_to_R(0.0, 0.0, np.pi / 2)        # FLU body, ENU world: facing north
    veh.send_vision(1.5, np.array([1.0, 2.0, 3.0]), np.array([0.0, 1.0, 0.0]), R, pos_sigma_m=0.2,
                    vel_sigma_mps=0.1, reset_counter=3)
    m = _sent_message(veh)
    assert m.get_type() == "ODOMETRY"
    assert (m.frame_id, m.child_frame_id, m.estimator_type) == (M.MAV_FRAME_LOCAL_NED, M.MAV_FRAME_BODY_FRD,
                                                                M.MAV_ESTIMATOR_TYPE_VIO)
    np.testing.assert_allclose([m.x, m.y, m.z], [2.0, 1.0, -3.0], atol=1e-6)      # ENU -> NED
    np.testing.assert_allclose([m.vx, m.vy, m.vz], [1.0, 0.0, 0.0], atol=1e-6)    # north = forward (body FRD)
    assert m.pose_covariance[0] == pytest.approx(0.04) and m.pose_covariance[11] == pytest.approx(0.04)
    assert m.velocity_covariance[6] == pytest.approx(0.01) and m.pose_covariance[1] == 0.0
    assert m.time_usec == 1_500_000 and m.reset_counter == 3
    ap = LoopbackAutopilot(0, personality_name="px4")
    ap.quad.step(0.0, (0.0, 0.0), mode="pilot")
    ap.handle(m)
    veh.conn.mav.odometry_send(0, M.MAV_FRAME_BODY_FRD, M.MAV_FRAME_BODY_FRD, 0, 0, 0, [1, 0, 0, 0], 0, 0, 0,
                               0, 0, 0, [0] * 21, [0] * 21)
    ap.handle(_sent_message(veh))
    assert ap.services.vision_summary()["vision"] == 1 and ap.services.vision_summary()["vision_rejected"] == 1
    veh.vision_message = "vision_position_estimate"
    veh.send_vision(1.5, np.array([1.0, 2.0, 3.0]), np.zeros(3), R, pos_sigma_m=0.2)
    m = _sent_message(veh)
    assert m.get_type() == "VISION_POSITION_ESTIMATE" and m.covariance[0] == pytest.approx(0.04)
    assert m.yaw == pytest.approx(0.0, abs=1e-6)          # facing north: NED yaw 0
