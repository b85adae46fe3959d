"""MAVLink encoding: what the companion sends is what the loopback autopilot flies (both control modes)."""
import numpy as np
import pytest
from pymavlink import mavutil

from deploy.vehicles import frames as F
from deploy.vehicles.mavlink import MavlinkVehicle, decode_mode, mode_command, px4_custom_mode


class _Buf:
    def __init__(self):
        self.data = b""

    def write(self, b):
        self.data += b


def _sent_message(veh):
    parser = mavutil.mavlink.MAVLink(None)
    msgs = parser.parse_buffer(veh.conn.mav.file.data)
    return msgs[-1]


def _companion(control):
    v = MavlinkVehicle("udpout:127.0.0.1:1", control=control, mass_kg=0.42, hover_thrust_norm=0.55,
                       lockstep=True, max_tilt_rad=0.35)

    class _Conn:
        mav = mavutil.mavlink.MAVLink(_Buf(), srcSystem=1, srcComponent=191)
    v.conn = _Conn()
    v.target = (1, 1)          # what connect() takes from the vehicle's heartbeat
    v._R_wb = F.euler_zyx_to_R(0.05, -0.03, 0.2)
    return v


@pytest.mark.parametrize("control", ["thrust", "velocity"])
def test_setpoint_round_trip_through_loopback(control, tmp_path):
    from deploy.vehicles.loopback_autopilot import LoopbackAutopilot
    ap = LoopbackAutopilot(0, control=control, hover_thrust_norm=0.55)
    ap.quad.data.qpos[3:7] = F.R_to_quat(F.euler_zyx_to_R(0.05, -0.03, 0.2))   # same attitude as the companion saw
    veh = _companion(control)
    u_z, a_xy = (0.8, np.array([0.6, -0.9])) if control == "thrust" else (-0.3, np.array([0.6, -0.9]))
    veh.send_setpoint(u_z, a_xy)
    msg = _sent_message(veh)
    assert msg.get_type() == ("SET_ATTITUDE_TARGET" if control == "thrust" else "SET_POSITION_TARGET_LOCAL_NED")
    assert ap.handle(msg)
    _, u_back, a_back = ap.setpoint
    assert u_back == pytest.approx(u_z, abs=2e-5)          # float32 on the wire
    np.testing.assert_allclose(a_back, a_xy, atol=2e-5)
    if control == "thrust":
        assert 0.0 < msg.thrust < 1.0


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_mode_commands_decode(autopilot):
    for mode in ("offboard", "land", "pilot"):
        _, p2, p3 = mode_command(autopilot, mode)
        custom = px4_custom_mode(int(p2), int(p3)) if autopilot == "px4" else int(p2)
        assert decode_mode(autopilot, custom) == mode
