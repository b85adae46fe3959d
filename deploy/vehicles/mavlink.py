"""``--vehicle mavlink``: the companion computer's link to a PX4 or ArduPilot flight controller (pymavlink).

Adaptive phase without GPS (the autopilot has no metric velocity): **thrust mode** streams
``SET_ATTITUDE_TARGET`` at the control rate — attitude quaternion (NED/FRD) from the horizontal
acceleration command, body rates ignored, normalized collective ``thrust`` from ``u_z`` with the
hover-thrust mapping of :mod:`deploy.vehicles.frames` (``thrust = hover_thrust_norm * T_body / (m g)``,
``hover_thrust_norm`` from the artifact's vehicle block = PX4 ``MPC_THR_HOVER`` / ArduPilot
``MOT_THST_HOVER``). PX4 flies it in ``OFFBOARD``, ArduPilot in ``GUIDED_NOGPS``. **Velocity mode**
(vehicles that hold velocity themselves, the paper's AR.Drone) streams ``SET_POSITION_TARGET_LOCAL_NED``
with ``vz`` and horizontal acceleration (``type_mask`` :data:`VEL_Z_ACC_XY_MASK`). After the estimate
scaled VO can be forwarded as ``VISION_POSITION_ESTIMATE`` (``--send-vision``).

Landing is the autopilot's own LAND mode (baro/IMU; needs no VO). Link health = time since the last
message from the autopilot (heartbeats and telemetry). ``lockstep=True`` (loopback/SITL autopilots):
each setpoint advances the simulation one tick and the tick ends when its telemetry arrives;
otherwise the loop is paced by the wall clock at ``rate_hz``.

Lockstep replies are matched by sim time: a tick waits for an ``ATTITUDE_QUATERNION`` newer than the
last one and, where ``LOCAL_POSITION_NED`` streams, for the position of the same step (taking the
attitude alone let the SITL camera render, at random ticks, from the previous step's position, which
made lockstep flights depend on the machine's load).

The accelerometer (the inertial scale estimator, ``fly.py --estimator inertial``): ``HIGHRES_IMU`` (m/s²) or
``SCALED_IMU``/``SCALED_IMU2``/``SCALED_IMU3`` (mG) are read by :func:`deploy.vehicles.imu.imu_from_mavlink`
(the first kind that arrives is used, the others ignored, so one IMU feeds the filter) and handed out by
:meth:`MavlinkVehicle.imu_samples`, stamped on the flight clock (lockstep: the message's own time; else the
TIMESYNC-corrected autopilot time, or the arrival time before TIMESYNC answered).

Loopback-only extras (ignored by real autopilots): ``LOCAL_POSITION_NED`` is the simulator's ground
truth (used only for the simulated camera and the summary, never for control) and
``MAV_CMD_USER_1`` asks the simulated pilot for the VO-initialization sway.
"""
from __future__ import annotations

import logging
import math
import os
import time

import numpy as np

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from collections import deque  # noqa: E402

from deploy.vehicles.base import Vehicle, VehicleState  # noqa: E402
from deploy.vehicles.imu import IMU_MESSAGES, imu_from_mavlink  # noqa: E402
from deploy.vehicles.mavlink_services import AUTOPILOT_NAMES, AutopilotServices  # noqa: E402
from deploy.vehicles.frames import (R_flu_enu_to_frd_ned, R_frd_ned_to_flu_enu, R_to_euler_zyx, R_to_quat,  # noqa: E402
                                    attitude_setpoint, enu_to_ned, euler_zyx_to_R, ned_to_enu, quat_to_R,
                                    thrust_norm_from_uz)

log = logging.getLogger(__name__)
M = mavutil.mavlink

ATT_IGNORE_RATES = 0b00000111           # SET_ATTITUDE_TARGET: ignore body roll/pitch/yaw rates
VEL_Z_ACC_XY_MASK = 1 | 2 | 4 | 8 | 16 | 256 | 1024 | 2048   # use vz, afx, afy (3359)
VELOCITY_ONLY_MASK = 3527

# flight-loop mode -> the firmware's mode name; the numbers come from pymavlink's tables
# (mavutil.px4_map: name -> (base_mode, main_mode, sub_mode); mavutil.mode_mapping_acm: ArduCopter number -> name)
FIRMWARE_MODES = {"px4": {"offboard": "OFFBOARD", "land": "LAND", "pilot": "ALTCTL"},
                  "ardupilot": {"offboard": "GUIDED_NOGPS", "land": "LAND", "pilot": "ALT_HOLD"}}
ACM_NUMBER = {name: num for num, name in mavutil.mode_mapping_acm.items()}
AUTOPILOT_IDS = {"px4": M.MAV_AUTOPILOT_PX4, "ardupilot": M.MAV_AUTOPILOT_ARDUPILOTMEGA}


def px4_custom_mode(main: int, sub: int = 0) -> int:
    """PX4's HEARTBEAT.custom_mode: main mode in bits 16-23, sub mode in bits 24-31 (px4_custom_mode.h)."""
    return (main << 16) | (sub << 24)


def firmware_mode_name(autopilot: str, custom_mode: int) -> str:
    """The firmware's name of a heartbeat's custom mode (pymavlink's decoding)."""
    if autopilot == "px4":
        return mavutil.interpret_px4_mode(0, custom_mode)
    return mavutil.mode_mapping_acm.get(int(custom_mode), f"MODE_{int(custom_mode)}")


def decode_mode(autopilot: str, custom_mode: int) -> str:
    """Flight-loop mode name (pilot/offboard/land) from a heartbeat's custom mode."""
    name = firmware_mode_name(autopilot, custom_mode)
    modes = FIRMWARE_MODES[autopilot]
    return "offboard" if name == modes["offboard"] else "land" if name == modes["land"] else "pilot"


def custom_mode_of(autopilot: str, mode: str) -> int:
    """HEARTBEAT.custom_mode of flight-loop mode ``offboard``/``land``/``pilot``."""
    name = FIRMWARE_MODES[autopilot][mode]
    if autopilot == "px4":
        _, main, sub = mavutil.px4_map[name]
        return px4_custom_mode(main, sub)
    return ACM_NUMBER[name]


def mode_command(autopilot: str, mode: str) -> tuple:
    """(param1, param2, param3) of ``MAV_CMD_DO_SET_MODE`` for flight-loop mode ``offboard``/``land``/``pilot``:
    base mode with the custom-mode flag, then PX4 main + sub mode, or the ArduCopter mode number."""
    base = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    name = FIRMWARE_MODES[autopilot][mode]
    if autopilot == "px4":
        _, main, sub = mavutil.px4_map[name]
        return base, main, sub
    return base, ACM_NUMBER[name], 0


class MavlinkVehicle(AutopilotServices, Vehicle):
    """MAVLink vehicle. ``url``: pymavlink connection string (``udpout:127.0.0.1:14560``, ``/dev/ttyAMA0,921600``).

    ``stream_hz``: the telemetry rates requested with SET_MESSAGE_INTERVAL (default: attitude and position
    at the control rate, EXTENDED_SYS_STATE at 10 Hz); ``vision_message``: ``odometry`` (default) or
    ``vision_position_estimate`` (the fallback for firmware without ODOMETRY support)."""
    kind = "mavlink"
    STREAMS = ("ATTITUDE_QUATERNION", "LOCAL_POSITION_NED", "EXTENDED_SYS_STATE")

    def __init__(self, url: str, *, control: str = "thrust", rate_hz: float = 100.0, autopilot: str = "px4",
                 mass_kg: float, hover_thrust_norm: float, lockstep: bool = False, max_tilt_rad: float = 0.35,
                 reply_timeout_s: float = 0.25, stream_hz: dict | None = None, vision_message: str = "odometry"):
        if autopilot not in ("px4", "ardupilot"):
            raise ValueError(f"autopilot = {autopilot!r}: expected 'px4' or 'ardupilot'")
        if vision_message not in ("odometry", "vision_position_estimate"):
            raise ValueError(f"vision_message = {vision_message!r}: expected odometry or vision_position_estimate")
        self.vision_message = vision_message
        self.stream_hz = {"ATTITUDE_QUATERNION": float(rate_hz), "LOCAL_POSITION_NED": float(rate_hz),
                          "EXTENDED_SYS_STATE": 10.0}
        self.stream_hz.update(stream_hz or {})
        self._init_services()
        if not 0.05 <= hover_thrust_norm <= 0.95:
            raise ValueError(f"hover_thrust_norm = {hover_thrust_norm!r}: expected 0.05..0.95")
        self.url, self.control, self.rate_hz, self.autopilot = url, control, float(rate_hz), autopilot
        self.mass_kg, self.hover = float(mass_kg), float(hover_thrust_norm)
        self.lockstep, self.max_tilt = bool(lockstep), float(max_tilt_rad)
        # lockstep: wait for the autopilot's reply to each setpoint long enough that a loaded CPU never
        # makes the companion go on with a stale state (that made lockstep flights load-dependent);
        # a dead link still shows as heartbeat age and triggers the link-lost failsafe
        self.reply_timeout_s = max(float(reply_timeout_s), 2.0) if lockstep else float(reply_timeout_s)
        self.conn = None
        self._t0 = time.monotonic()
        self._last_rx = -math.inf
        self._att_t_ms = -1
        self._pos_t_ms = -1
        self._R_wb = None
        self._true_pos = None
        self._true_vel = None
        self._armed = False
        self._landed_state = M.MAV_LANDED_STATE_UNDEFINED
        self._mode = "pilot"
        self.firmware_mode = None
        self.streams_accepted: dict = {}
        self.stream_rates_hz: dict = {}
        self._sim_t = 0.0
        self._next_tick = None
        self.n_sent = 0
        self.acks: list = []
        self.imu_source: str | None = None              # the IMU message used (the first of IMU_MESSAGES seen)
        self._imu_buf: deque = deque(maxlen=1000)

    # ------------------------------------------------------------------ link
    def connect(self, timeout_s: float = 10.0) -> None:
        self.conn = mavutil.mavlink_connection(self.url, source_system=1, source_component=M.MAV_COMP_ID_ONBOARD_COMPUTER,
                                               autoreconnect=True)
        w0 = time.monotonic()
        while self.target is None and time.monotonic() - w0 < timeout_s:
            self._heartbeat()
            self._drain(0.2)
        if self.target is None:
            raise ConnectionError(f"--connect {self.url}: no vehicle heartbeat within {timeout_s} s "
                                  f"({self.foreign_heartbeats} heartbeats of other components ignored)")
        want = AUTOPILOT_IDS[self.autopilot]
        if self.heartbeat_autopilot != want:
            seen = AUTOPILOT_NAMES.get(self.heartbeat_autopilot, f"MAV_AUTOPILOT {self.heartbeat_autopilot}")
            raise ConnectionError(f"--autopilot {self.autopilot}: the vehicle's heartbeat (system {self.target[0]}) "
                                  f"says {seen}; fly it with --autopilot {seen}")
        self.conn.mav.srcSystem = self.target[0]          # a companion shares its autopilot's system id
        self.streams_accepted = self.request_streams()
        self.request_version()
        self.timesync()
        while time.monotonic() - w0 < timeout_s:
            self._heartbeat()
            self._drain(0.2)
            if self._att_t_ms >= 0 and math.isfinite(self._last_rx):
                log.info("MAVLink: %s %s (system %d component %d) on %s, mode %s, armed %s", self.autopilot,
                         self.firmware_version, *self.target, self.url, self._mode, self._armed)
                self.stream_rates_hz = self.measure_stream_rates()
                return
        raise ConnectionError(f"--connect {self.url}: no attitude (ATTITUDE_QUATERNION) from the autopilot within "
                              f"{timeout_s} s")

    def _heartbeat(self) -> None:
        self.conn.mav.heartbeat_send(M.MAV_TYPE_ONBOARD_CONTROLLER, M.MAV_AUTOPILOT_INVALID, 0, 0, M.MAV_STATE_ACTIVE)

    def _drain(self, wait_s: float = 0.0, until_att_after: int | None = None) -> None:
        """Read pending messages; with ``until_att_after`` block (up to ``wait_s``) for a newer attitude."""
        w0 = time.monotonic()
        while True:
            left = wait_s - (time.monotonic() - w0)
            msg = self.conn.recv_match(blocking=left > 0, timeout=max(left, 0.0) if left > 0 else None)
            if msg is None:
                if until_att_after is None or left <= 0:
                    return
                continue
            self._handle(msg)
            if until_att_after is not None and self._att_t_ms > until_att_after and (
                    self._pos_t_ms < 0 or self._pos_t_ms >= self._att_t_ms):
                # the reply to this setpoint (attitude, and the position of the same step where the
                # autopilot streams it: a loopback reply is closed by its attitude); take what came with it
                until_att_after, wait_s = None, 0.0

    def _handle(self, msg) -> None:
        t = msg.get_type()
        if t == "BAD_DATA":
            return
        if self.target is None:
            self._pick_target(msg)
        if not self._is_target(msg):      # a camera, gimbal, GCS, another vehicle, our own echo: changes nothing
            if t == "HEARTBEAT":
                self.foreign_heartbeats += 1
            return
        self._last_rx = time.monotonic()
        if t == "HEARTBEAT":
            self._armed = bool(msg.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
            self._mode = decode_mode(self.autopilot, msg.custom_mode)
            self.firmware_mode = firmware_mode_name(self.autopilot, msg.custom_mode)
        elif self._service_message(msg, t):
            pass
        elif t == "ATTITUDE_QUATERNION":
            self._note_arrival(t, msg.time_boot_ms)
            self._R_wb = R_frd_ned_to_flu_enu(quat_to_R([msg.q1, msg.q2, msg.q3, msg.q4]))
            self._att_t_ms = msg.time_boot_ms
            self._sim_t = msg.time_boot_ms / 1000.0
        elif t == "ATTITUDE" and self._att_t_ms < 0:
            R = euler_zyx_to_R(msg.roll, msg.pitch, msg.yaw)
            self._R_wb = R_frd_ned_to_flu_enu(R)
        elif t == "LOCAL_POSITION_NED":
            self._note_arrival(t, msg.time_boot_ms)
            self._pos_t_ms = msg.time_boot_ms
            self._true_pos = ned_to_enu([msg.x, msg.y, msg.z])
            self._true_vel = ned_to_enu([msg.vx, msg.vy, msg.vz])
        elif t == "EXTENDED_SYS_STATE":
            self._note_arrival(t, None)
            self._landed_state = msg.landed_state
        elif t in IMU_MESSAGES:
            self._handle_imu(msg, t)
        elif t == "COMMAND_ACK":
            self.acks.append((msg.command, msg.result))
            if msg.result != M.MAV_RESULT_ACCEPTED:
                log.warning("autopilot rejected command %d (result %d)", msg.command, msg.result)

    def _handle_imu(self, msg, t: str) -> None:
        if self.imu_source is None:
            self.imu_source = t
            log.info("MAVLink: accelerometer from %s", t)
        if t != self.imu_source:
            return
        s = imu_from_mavlink(msg, R_wb=self._R_wb)
        if not self.lockstep:        # onto the flight clock (monotonic since start)
            off = getattr(self, "timesync_offset_s", None)
            t_flight = (s.t_s - self._t0 - off) if off is not None else time.monotonic() - self._t0
            s = type(s)(t_s=t_flight, accel_frd_mps2=s.accel_frd_mps2, valid=s.valid, source=s.source, R_wb=s.R_wb)
        self._imu_buf.append(s)

    def imu_samples(self) -> list:
        """The :class:`~deploy.vehicles.imu.ImuSample` s received since the last call (oldest first)."""
        if self.conn is not None:
            self._drain(0.0)
        out = list(self._imu_buf)
        self._imu_buf.clear()
        return out

    def state(self, poll: bool = True) -> VehicleState:
        if poll and self.conn is not None:
            self._drain(0.0)
        now = time.monotonic()
        t = self._sim_t if self.lockstep else now - self._t0
        landed = self._landed_state == M.MAV_LANDED_STATE_ON_GROUND and not self._armed
        return VehicleState(t_s=t, heartbeat_age_s=now - self._last_rx, R_wb=self._R_wb, armed=self._armed,
                            landed=landed, mode=self._mode, true_pos_m=self._true_pos, true_vel_mps=self._true_vel,
                            true_R_wb=self._R_wb if self._true_pos is not None else None,
                            ap_time_boot_ms=self._att_t_ms if self._att_t_ms >= 0 else None,
                            ap_mode=self.firmware_mode)

    # ------------------------------------------------------------------ commands
    def _command(self, cmd: int, *params, wait_ack_s: float = 1.0) -> bool:
        p = list(params) + [0.0] * (7 - len(params))
        self.acks = []
        self.conn.mav.command_long_send(*self.target, cmd, 0, *p)
        w0 = time.monotonic()
        while time.monotonic() - w0 < wait_ack_s:
            self._drain(0.05)
            for c, r in self.acks:
                if c == cmd:
                    return r == M.MAV_RESULT_ACCEPTED
        log.warning("no COMMAND_ACK for command %d", cmd)
        return False

    def arm(self) -> None:
        if not self._command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1):
            raise ConnectionError("the autopilot refused to arm")
        self._armed = True

    def takeoff(self) -> None:
        """Loopback/SITL: NAV_TAKEOFF in the pilot mode. Real vehicles: take off manually (ALTCTL/ALT_HOLD)."""
        if not self._command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0):
            log.warning("take-off command not accepted: take off manually and hover (ALTCTL / ALT_HOLD)")

    def pilot_sway(self, amplitude_m: float, period_s: float) -> None:
        self._command(M.MAV_CMD_USER_1, amplitude_m, period_s, wait_ack_s=0.3)

    def set_offboard(self) -> None:
        # PX4 needs setpoints streaming before it accepts OFFBOARD: the loop has streamed them every tick
        p1, p2, p3 = mode_command(self.autopilot, "offboard")
        if not self._command(M.MAV_CMD_DO_SET_MODE, p1, p2, p3):
            raise ConnectionError(f"the autopilot refused {'OFFBOARD' if self.autopilot == 'px4' else 'GUIDED_NOGPS'}")
        self._mode, self.firmware_mode = "offboard", FIRMWARE_MODES[self.autopilot]["offboard"]     # acknowledged

    def land(self) -> None:
        p1, p2, p3 = mode_command(self.autopilot, "land")
        self._command(M.MAV_CMD_DO_SET_MODE, p1, p2, p3, wait_ack_s=0.3)
        self._mode, self.firmware_mode = "land", FIRMWARE_MODES[self.autopilot]["land"]

    # ------------------------------------------------------------------ streaming
    def send_setpoint(self, u_z: float, a_xy) -> None:
        R = self._R_wb if self._R_wb is not None else np.eye(3)
        t_ms = int(self._sim_t * 1000) if self.lockstep else int((time.monotonic() - self._t0) * 1000)
        if self.control == "thrust":
            roll, pitch, yaw = attitude_setpoint(a_xy, R, self.max_tilt)
            q = R_to_quat(R_flu_enu_to_frd_ned(euler_zyx_to_R(roll, pitch, yaw)))
            thrust = thrust_norm_from_uz(u_z, R, mass_kg=self.mass_kg, hover_thrust_norm=self.hover)
            self.conn.mav.set_attitude_target_send(t_ms, *self.target, ATT_IGNORE_RATES, [float(x) for x in q], 0.0, 0.0, 0.0,
                                                   thrust)
        else:
            a_ned = enu_to_ned([a_xy[0], a_xy[1], 0.0])
            self.conn.mav.set_position_target_local_ned_send(t_ms, *self.target, M.MAV_FRAME_LOCAL_NED, VEL_Z_ACC_XY_MASK,
                                                             0, 0, 0, 0, 0, -float(u_z), float(a_ned[0]),
                                                             float(a_ned[1]), 0, 0, 0)
        self.n_sent += 1

    def tick(self, u_z: float = 0.0, a_xy=(0.0, 0.0)) -> VehicleState:
        before = self._att_t_ms
        self.send_setpoint(u_z, a_xy)
        if self.n_sent % max(1, int(self.rate_hz)) == 0:
            self._heartbeat()
        if self.lockstep:
            self._drain(self.reply_timeout_s, until_att_after=before)
            return self.state(poll=False)
        else:
            dt = 1.0 / self.rate_hz
            now = time.monotonic()
            self._next_tick = (self._next_tick or now) + dt
            if self._next_tick < now - 5 * dt:       # fell behind: do not try to catch up in a burst
                self._next_tick = now
            self._drain(max(0.0, self._next_tick - now))
        return self.state(poll=False)

    def autopilot_time_s(self, t_s: float) -> float:
        """A flight-clock time on the autopilot's clock (for vision time stamps): lockstep flights run on
        ``time_boot_ms`` already; otherwise the TIMESYNC offset (monotonic -> autopilot), if measured."""
        if self.lockstep or self.timesync_offset_s is None:
            return t_s
        return t_s + self._t0 + self.timesync_offset_s

    def send_vision(self, t_s: float, pos_m, vel_mps, R_wb=None, *, pos_sigma_m: float = 0.05,
                    vel_sigma_mps: float = 0.05, reset_counter: int = 0) -> None:
        """Scaled VO to the EKF: ODOMETRY (frame_id MAV_FRAME_LOCAL_NED, child_frame_id MAV_FRAME_BODY_FRD,
        velocity in the body frame, covariances, estimator type VIO) or the VISION_POSITION_ESTIMATE fallback,
        stamped ``t_s`` (the frame's capture time) on the autopilot's clock."""
        R = R_wb if R_wb is not None else (self._R_wb if self._R_wb is not None else np.eye(3))
        R_ned = R_flu_enu_to_frd_ned(R)                  # body FRD -> NED
        p, v_ned = enu_to_ned(pos_m), enu_to_ned(vel_mps)
        v_body = R_ned.T @ v_ned
        roll, pitch, yaw = R_to_euler_zyx(R_ned)
        pv, vv, av = float(pos_sigma_m) ** 2, float(vel_sigma_mps) ** 2, 0.05 ** 2
        # 6x6 upper triangle, row-major: the diagonal is at 0, 6, 11, 15, 18, 20 (x y z roll pitch yaw)
        pose_cov = [0.0] * 21
        vel_cov = [0.0] * 21
        for i, (a, b) in zip((0, 6, 11, 15, 18, 20), ((pv, vv), (pv, vv), (pv, vv), (av, av), (av, av), (av, av))):
            pose_cov[i], vel_cov[i] = a, b
        usec = int(round(self.autopilot_time_s(t_s) * 1e6))
        if self.vision_message == "odometry" and hasattr(self.conn.mav, "odometry_send"):     # MAVLink 2 only
            self.conn.mav.odometry_send(usec, M.MAV_FRAME_LOCAL_NED, M.MAV_FRAME_BODY_FRD, *[float(x) for x in p],
                                        [float(x) for x in R_to_quat(R_ned)], *[float(x) for x in v_body],
                                        float("nan"), float("nan"), float("nan"), pose_cov, vel_cov,
                                        int(reset_counter) & 0xFF, M.MAV_ESTIMATOR_TYPE_VIO, 100)
        else:
            self.conn.mav.vision_position_estimate_send(usec, *[float(x) for x in p], float(roll), float(pitch),
                                                        float(yaw), pose_cov, int(reset_counter) & 0xFF)

    def close(self) -> None:
        if self.conn is not None:
            self.conn.close()
