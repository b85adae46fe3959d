"""The companion against both loopback personalities over real UDP (issue 15): target ids from the vehicle's
heartbeat, the parameter protocol with each firmware's encoding, AUTOPILOT_VERSION, stream intervals and
their measured rate, TIMESYNC, the per-autopilot parameter refusals and --set-params, a foreign heartbeat."""
import time

import pytest

from deploy.autopilot_preflight import check_autopilot
from deploy.vehicles.personality import PERSONALITIES, version_text, version_word
from tests.deploy.loopback_thread import loopback

CHECK = dict(control="thrust", send_vision=False, hover_thrust_norm=0.5, link_lost_s=1.0, camera_latency_s=None,
             dt_s=0.01)
INT_PARAM = {"px4": "COM_OBL_RC_ACT", "ardupilot": "GUID_OPTIONS"}


@pytest.mark.parametrize("pers", ["px4", "ardupilot"])
def test_identity_params_streams_timesync(pers):
    name = INT_PARAM[pers]
    with loopback(pers, sysid=7, params={name: 5}) as (ap, v):
        assert v.target == (7, 1)                           # from the heartbeat, not hard-coded 1/1
        assert v.firmware_version == version_text(version_word(*PERSONALITIES[pers].version))
        # an integer parameter decodes to its value with the firmware's encoding (PX4 bytewise, ArduPilot cast)
        vals = v.read_params([name, "NO_SUCH_PARAM"])
        assert vals == {name: 5.0, "NO_SUCH_PARAM": None}
        assert v.set_param(name, 12) == 12.0 and ap.pers.get(name) == 12.0
        # the streams the loop needs were requested and arrive at the control rate (wall clock, 0.5 s window)
        assert all(v.streams_accepted.values()) and ap.intervals["ATTITUDE_QUATERNION"] == pytest.approx(1e4)
        assert v.stream_rates_hz["ATTITUDE_QUATERNION"] > 75.0
        # TIMESYNC maps the companion's clock onto the autopilot's
        assert v.autopilot_time_s(v.state().t_s) == pytest.approx(ap.clock_s(), abs=0.05)
        # commands reach system 7 (arming is acknowledged and shows in its heartbeat)
        v.arm()
        time.sleep(0.7)
        assert ap.quad.armed and v.state().armed and ap.counters["commands_other_system"] == 0


def test_unrequested_streams_are_too_slow_and_refused():
    """Without SET_MESSAGE_INTERVAL at the loop rate the attitude arrives at the personality's default
    (PX4 loopback: 50 Hz) and the preflight refuses, naming the message and both rates."""
    with loopback("px4", params={"COM_OBL_RC_ACT": 4, "COM_RC_OVERRIDE": 3},
                  vehicle_kw=dict(stream_hz={"ATTITUDE_QUATERNION": 20.0})) as (ap, v):
        assert v.stream_rates_hz["ATTITUDE_QUATERNION"] < 30
        _, problems = check_autopilot(v, **CHECK, need_rate_hz=100.0)
        assert len(problems) == 1 and "ATTITUDE_QUATERNION arrives at" in problems[0] and "needs 100 Hz" in problems[0]


def test_px4_defaults_refused_then_set_when_asked():
    with loopback("px4", params={"MPC_THR_HOVER": 0.4}) as (ap, v):
        _, problems = check_autopilot(v, **CHECK)
        text = " | ".join(problems)
        assert "COM_OBL_RC_ACT = 0: needs 4 (Land)" in text and "COM_RC_OVERRIDE = 1" in text
        assert "MPC_THR_HOVER = 0.4: needs 0.5" in text and "COM_OF_LOSS_T" not in text     # 1.0 s is within 1 s
        assert ap.counters["params_set"] == 0                       # nothing is set unless asked
        report, problems = check_autopilot(v, **CHECK, set_params=True)
        assert ap.pers.get("COM_OBL_RC_ACT") == 4 and ap.pers.get("COM_RC_OVERRIDE") == 3
        assert set(report["params_set"]) == {"COM_OBL_RC_ACT", "COM_RC_OVERRIDE"}
        assert len(problems) == 1 and problems[0].startswith("MPC_THR_HOVER = 0.4")   # the hover is never set for you
        assert ap.pers.get("MPC_THR_HOVER") == pytest.approx(0.4)


def test_ardupilot_without_thrust_option_refused_naming_guid_options():
    with loopback("ardupilot", params={"MOT_THST_HOVER": 0.5, "GUID_TIMEOUT": 0.5}) as (ap, v):
        _, problems = check_autopilot(v, **CHECK)
        assert len(problems) == 1 and problems[0].startswith("GUID_OPTIONS = 0: needs bit 3 set (8")
        _, problems = check_autopilot(v, **dict(CHECK, control="velocity"))
        assert any("control mode velocity" in p for p in problems)
        _, problems = check_autopilot(v, **dict(CHECK, send_vision=True), set_params=True)
        assert problems == [] and int(ap.pers.get("GUID_OPTIONS")) & 8
        assert ap.pers.get("VISO_TYPE") == 1 and ap.pers.get("EK3_SRC1_POSXY") == 6


def test_heartbeat_of_another_autopilot_refused():
    with loopback("ardupilot", connect=False, vehicle_kw=dict(autopilot="px4")) as (ap, v):
        with pytest.raises(ConnectionError, match="--autopilot px4: the vehicle's heartbeat .* says ardupilot"):
            v.connect(timeout_s=3.0)


@pytest.mark.parametrize("pers,offboard,pilot", [("px4", "OFFBOARD", "ALTCTL"), ("ardupilot", "GUIDED_NOGPS", "ALT_HOLD")])
def test_foreign_camera_heartbeat_changes_nothing_a_mode_switch_does(pers, offboard, pilot):
    """A camera component of the same system says "disarmed, mode 0" twice a second; the companion's view
    of the autopilot (armed, OFFBOARD / GUIDED_NOGPS) must not move. The pilot's mode switch must."""
    with loopback(pers, foreign_heartbeat=True) as (ap, v):
        assert v.target == (1, 1)
        v.arm()
        v.takeoff()
        for _ in range(60):                                   # a setpoint stream before OFFBOARD (PX4's rule)
            v.tick(0.0, (0.0, 0.0))
        v.set_offboard()
        n0 = v.foreign_heartbeats
        seen = []
        for _ in range(150):
            st = v.tick(0.0, (0.0, 0.0))
            seen.append((st.armed, st.mode, st.ap_mode))
        assert v.foreign_heartbeats - n0 >= 2                  # the camera did talk meanwhile
        assert set(seen) == {(True, "offboard", offboard)}
        assert ap.mode == "offboard" and ap.quad.armed
        ap.pilot_takeover_at_s = ap.quad.t_s + 0.2             # the pilot flips the mode switch
        for _ in range(100):
            st = v.tick(0.0, (0.0, 0.0))
            if st.mode != "offboard":
                break
        assert (st.mode, st.ap_mode, st.armed) == ("pilot", pilot, True)
        assert st.ap_time_boot_ms / 1000 - ap.takeover_t == pytest.approx(0.0, abs=0.1)
