"""CPU-MuJoCo quadrotor for software-in-the-loop flights: the study's MJCF vehicle and autopilot.

The same vehicle as :mod:`diffscale.rollout` (``diffscale.vehicle.mjcf`` + ``autopilot`` with
``xp = numpy``, drag through ``xfrc_applied``), stepped with ``mujoco.mj_step``: ``n_substeps``
physics steps per control tick. On top of the companion's commands it models what the autopilot
does by itself without the companion:

* ``pilot`` mode: the hover a pilot (or the autopilot's ALT_HOLD/POSCTL on its own sensors) keeps
  before the companion takes over, including an optional sideways sway that gives the monocular
  VO the parallax it needs to initialize. It uses the true state (it stands in for the pilot).
* ``land`` mode: the autopilot's LAND: level attitude, descent at ``land_speed_mps`` on its own
  vertical-speed estimate (baro + IMU), then disarm on touchdown.
* touchdown at ``z <= ground_z_m`` (the MJCF has no contacts, so the ground is modelled here).

World frame ENU-like: x towards the wall, z up; body FLU. Units: metres, seconds, newtons.
"""
from __future__ import annotations

import logging
import math
from collections import deque

import numpy as np

from diffscale.config import VEHICLE_PRESETS, VehicleConfig
from diffscale.vehicle import G, autopilot, drag_force, euler_from_quat, mjcf, vehicle_static

from deploy.vehicles import realism as RE

log = logging.getLogger(__name__)

#: The SITL physics step (s): 2 MuJoCo steps per 100 Hz tick, independent of ``VehicleConfig.sim_dt_s``.
SITL_PHYSICS_DT_S = 0.005
#: How far back a pose history reaches, s (camera latency + exposure + readout must stay below it).
POSE_HISTORY_S = 1.0
#: The IMU added to the study's MJCF (at the body origin = its centre of mass): MuJoCo's accelerometer sensor.
IMU_XML = ('<site name="imu" pos="0 0 0" size="0.005"/>', '<sensor><accelerometer name="accel" site="imu"/></sensor>')


def with_imu(xml: str) -> str:
    """The study's MJCF plus an ``accelerometer`` sensor at a site ``imu`` at the body origin (no dynamics change)."""
    site, sensor = IMU_XML
    i = xml.index("</body>")
    xml = xml[:i] + "  " + site + "\n    " + xml[i:]
    j = xml.rindex("</mujoco>")
    return xml[:j] + "  " + sensor + "\n" + xml[j:]


def quat_to_rot(q) -> np.ndarray:
    """Body-to-world rotation from a unit quaternion ``(w, x, y, z)``."""
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


class PoseHistory:
    """The last ``span_s`` seconds of poses ``(t_s, R_wb, pos_m)`` (recorded in time order).

    :meth:`at` gives the pose at any time inside: a recorded pose within 1 µs of it as it is, else the
    linear interpolation of the two recorded poses around it (the rotation re-orthonormalized), so a
    camera capturing between physics substeps sees the vehicle where it was at that instant.
    """

    def __init__(self, span_s: float = POSE_HISTORY_S):
        self.span_s = float(span_s)
        self._buf: deque = deque()

    def record(self, t_s: float, R_wb, pos_m) -> None:
        self._buf.append((float(t_s), np.array(R_wb, float), np.array(pos_m, float)))
        while len(self._buf) > 2 and self._buf[0][0] < t_s - self.span_s:
            self._buf.popleft()

    def at(self, t_s: float) -> tuple:
        """``(R_wb, pos_m)`` at ``t_s`` (clamped to the recorded span; LookupError if empty)."""
        buf = self._buf
        if not buf:
            raise LookupError("pose history is empty")
        i = len(buf) - 1
        while i > 0 and buf[i][0] > t_s + 1e-6:       # newest first: cameras ask for recent poses
            i -= 1
        t0, R0, p0 = buf[i]
        if abs(t0 - t_s) <= 1e-6 or t_s < t0 or i == len(buf) - 1:
            return R0, p0
        t1, R1, p1 = buf[i + 1]
        if abs(t1 - t_s) <= 1e-6:
            return R1, p1
        w = (t_s - t0) / (t1 - t0)
        u, _, vt = np.linalg.svd((1.0 - w) * R0 + w * R1)
        return u @ vt, (1.0 - w) * p0 + w * p1

    @property
    def latest_t_s(self) -> float:
        return self._buf[-1][0] if self._buf else -math.inf


class SimQuad:
    """One simulated quadrotor.

    Args:
        vehicle: preset name or :class:`VehicleConfig` (``ctrl_dt_s`` = control tick).
        control: ``"thrust"`` or ``"velocity"`` (what the companion's ``u_z`` means).
        rate_hz: control rate; the vehicle's ``ctrl_dt_s`` is set to ``1 / rate_hz``.
        seed: seeds the initial velocity disturbance and the gusts.
        wind_mps: constant wind (3,), m/s; gust_mps: 1-sigma of a 1-s first-order gust per axis.
        initial_velocity_mps: 1-sigma initial velocity per axis.
        physics_dt_s: the MuJoCo step, s (default :data:`SITL_PHYSICS_DT_S`). Pinned here, not taken
            from the preset's ``sim_dt_s``: the SITL stands in for the real world, so changing the
            study's physics step must not silently change the SITL (and its calibrated α).
            ``1 / rate_hz`` must be a whole multiple of it.
        realism: :class:`~deploy.vehicles.realism.RealismConfig` (its vehicle effects: thrust curve,
            battery sag, rotor drag) or None = all off (the study's twin).

    ``history`` (:class:`PoseHistory`) keeps the pose after every physics
    substep (the simulated camera captures from it at its own times).
    """

    def __init__(self, vehicle: str | VehicleConfig = "ardrone", *, control: str = "thrust", rate_hz: float = 100.0,
                 seed: int = 0, wind_mps=(0.0, 0.0, 0.0), gust_mps: float = 0.0, initial_velocity_mps: float = 0.02,
                 ground_z_m: float = 0.0, land_speed_mps: float = 0.5, start_on_ground: bool = True,
                 physics_dt_s: float | None = None, realism: RE.RealismConfig | None = None):
        import dataclasses

        import mujoco
        self._mujoco = mujoco
        cfg = VEHICLE_PRESETS[vehicle] if isinstance(vehicle, str) else vehicle
        ctrl = 1.0 / float(rate_hz)
        phys = SITL_PHYSICS_DT_S if physics_dt_s is None else float(physics_dt_s)
        n = int(round(ctrl / phys))
        if n < 1 or abs(n * phys - ctrl) > 1e-9 * ctrl:
            raise ValueError(f"physics_dt_s = {physics_dt_s!r}: the control period {ctrl} s must be a whole "
                             "multiple of it")
        self.cfg = dataclasses.replace(cfg, ctrl_dt_s=ctrl, sim_dt_s=ctrl / n)
        self.control = control
        self.vs = vehicle_static(self.cfg, control)
        self.vs_thrust = vehicle_static(self.cfg, "thrust")   # pilot/land modes fly on thrust
        self.model = mujoco.MjModel.from_xml_string(with_imu(mjcf(self.cfg)))
        self._accel_adr = int(self.model.sensor_adr[mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_SENSOR, "accel")])
        self.data = mujoco.MjData(self.model)
        self.rng = np.random.default_rng(seed)
        self.data.qvel[0:3] = self.rng.normal(0.0, initial_velocity_mps, 3)
        self.data.act[:] = self.cfg.mass_kg * G / 4
        self.home = self.data.qpos[0:3].copy()          # hover point (x0, y0, hover_height_m)
        self.ground_z_m = float(ground_z_m)
        self.on_ground = bool(start_on_ground)
        if self.on_ground:
            self.data.qpos[2] = self.ground_z_m
            self.data.qvel[:] = 0.0
            self.data.act[:] = 0.0
        mujoco.mj_forward(self.model, self.data)
        self.wind = np.asarray(wind_mps, float)
        self.gust_mps = float(gust_mps)
        self.gust = np.zeros(3)
        self.land_speed_mps = float(land_speed_mps)
        self.t_s = 0.0
        self.armed = False
        self.touchdown_speed_mps = float("nan")
        self.max_tilt_seen = 0.0
        self.realism = realism if realism is not None else RE.RealismConfig.off()
        self.armed_s = 0.0                              # time armed (battery sag)
        self.history = PoseHistory()
        self.history.record(0.0, self.R_wb, self.pos)
        # the accelerometer's mean over the last tick (body FLU, m/s²) and, for checks, the world-frame mean of
        # R f at each substep's start (with the Euler integrator: exactly Δv / T + g)
        self.specific_force_flu = np.array([0.0, 0.0, G])
        self.specific_force_world = np.array([0.0, 0.0, G])

    # ------------------------------------------------------------------ state
    @property
    def dt_s(self) -> float:
        return self.cfg.ctrl_dt_s

    @property
    def pos(self) -> np.ndarray:
        return self.data.qpos[0:3].copy()

    @property
    def vel(self) -> np.ndarray:
        return self.data.qvel[0:3].copy()

    @property
    def quat(self) -> np.ndarray:
        return self.data.qpos[3:7].copy()

    @property
    def R_wb(self) -> np.ndarray:
        return quat_to_rot(self.data.qpos[3:7])

    @property
    def landed(self) -> bool:
        """On the ground with the motors disarmed."""
        return self.on_ground and not self.armed

    def euler(self) -> tuple:
        return tuple(float(a) for a in euler_from_quat(self.data.qpos[3:7], np))

    # ------------------------------------------------------------------ stepping
    def step(self, u_z: float, a_xy, *, mode: str = "offboard", pilot_target=None) -> None:
        """Advance one control tick.

        Args:
            u_z, a_xy: the companion's command (used in ``mode="offboard"``): thrust offset N (thrust
                control) or vertical velocity m/s (velocity control); horizontal acceleration m/s².
            mode: ``"offboard"`` (companion), ``"pilot"`` (hold/take off to ``pilot_target`` on the true
                state), ``"land"`` (autopilot LAND; disarms at touchdown).
        Disarmed, the motors are off (on the ground it stays there; in the air it falls).
        """
        m = self.cfg.mass_kg
        if mode not in ("offboard", "pilot", "land"):
            raise ValueError(f"mode = {mode!r}: expected offboard, pilot or land")
        sub_dt = self.vs.sim_dt
        t_start = self.t_s
        f_sum, fw_sum, n_acc, contact = np.zeros(3), np.zeros(3), 0, False
        for j in range(self.vs.n_substeps):
            if self.on_ground and (not self.armed or mode == "land"):
                break
            qpos, qvel = self.data.qpos, self.data.qvel
            if not self.armed:
                vs, uz, axy = self.vs_thrust, -m * G, np.zeros(2)
            elif mode == "offboard":
                vs, uz, axy = self.vs, float(u_z), np.asarray(a_xy, float)
            elif mode == "pilot":
                tgt = self.home if pilot_target is None else np.asarray(pilot_target, float)
                e, v = tgt - qpos[0:3], qvel[0:3]
                vs = self.vs_thrust
                uz = m * float(np.clip(6.0 * e[2] - 4.0 * v[2], -3.0, 3.0))
                axy = np.clip(3.0 * e[:2] - 3.0 * v[:2], -2.0, 2.0)
            else:
                vs = self.vs_thrust
                uz = m * 4.0 * (-self.land_speed_mps - qvel[2])
                axy = -1.0 * qvel[0:2]
            self.data.ctrl[:] = self._rotors(autopilot(vs, qpos, qvel, uz, axy, np)) if self.armed else 0.0
            if self.gust_mps > 0:
                phi = np.exp(-self.vs.sim_dt / 1.0)
                self.gust = phi * self.gust + self.gust_mps * np.sqrt(1 - phi ** 2) * self.rng.normal(size=3)
            f_drag = drag_force(self.vs, qvel[0:3].copy(), self.wind + self.gust, np)
            if self.realism.rotor_drag:
                f_drag = f_drag + RE.rotor_drag_force(self.R_wb, qvel[0:3] - self.wind - self.gust,
                                                      self.realism.rotor_drag_xy_n_per_mps,
                                                      self.realism.rotor_drag_z_n_per_mps)
            self.data.xfrc_applied[1, 0:3] = f_drag
            R_start = self.R_wb
            self._mujoco.mj_step(self.model, self.data)
            # the sensor was evaluated on this substep's start state (mj_step's forward pass, before integrating)
            f = self.data.sensordata[self._accel_adr:self._accel_adr + 3].copy()
            f_sum += f
            fw_sum += R_start @ f
            n_acc += 1
            if self.armed:
                self.armed_s += sub_dt
            if not self.on_ground:
                r, p, _ = euler_from_quat(self.data.qpos[3:7], np)
                self.max_tilt_seen = max(self.max_tilt_seen, float(np.hypot(r, p)))
            if self.data.qpos[2] <= self.ground_z_m:
                contact = True
                self._ground_contact()
            elif self.data.qpos[2] > self.ground_z_m + 0.02:
                self.on_ground = False
            self.history.record(t_start + (j + 1) * sub_dt, self.R_wb, self.data.qpos[0:3])
        self.t_s += self.dt_s
        if n_acc == self.vs.n_substeps and not contact:
            self.specific_force_flu, self.specific_force_world = f_sum / n_acc, fw_sum / n_acc
        else:                       # resting on the ground (or touching it this tick): the ground holds it up
            self.specific_force_flu, self.specific_force_world = self.R_wb.T @ np.array([0.0, 0.0, G]), \
                np.array([0.0, 0.0, G])
        if self.history.latest_t_s < self.t_s - 0.5 * sub_dt:       # the substeps were skipped (on the ground)
            self.history.record(self.t_s, self.R_wb, self.data.qpos[0:3])
        if self.on_ground and mode == "land" and self.armed:
            self.armed = False
            log.info("landed and disarmed at t = %.2f s", self.t_s)

    @property
    def hover_command_fraction(self) -> float:
        """The rotor command (fraction of full thrust, 0..1) that hovers at full battery: the autopilot's
        hover setting (PX4 ``MPC_THR_HOVER``-like); ``m g / (4 f_max)`` with the thrust curve off."""
        f = self.cfg.mass_kg * G / (4 * self.vs.f_max)
        return RE.curve_hover_fraction(f, self.realism.thrust_curve_kappa) if self.realism.thrust_curve else f

    def _rotors(self, f_cmd):
        """What the rotors produce for the mixer's commands (N): the commands themselves with the thrust
        curve and battery sag off; else :func:`deploy.vehicles.realism.rotor_forces`."""
        re = self.realism
        if not (re.thrust_curve or re.battery_sag):
            return f_cmd
        scale = RE.battery_thrust_scale(self.armed_s, re.battery_thrust_loss_per_min) if re.battery_sag else 1.0
        return RE.rotor_forces(f_cmd, f_max_n=self.vs.f_max, f_hover_n=self.cfg.mass_kg * G / 4,
                               kappa=re.thrust_curve_kappa if re.thrust_curve else 0.0, thrust_scale=scale)

    def _ground_contact(self) -> None:
        v = float(self.data.qvel[2])
        if not self.on_ground:
            self.touchdown_speed_mps = abs(v)
            log.info("touchdown at t = %.2f s, %.2f m/s", self.t_s, abs(v))
        self.data.qpos[2] = self.ground_z_m
        self.data.qpos[3:7] = (1.0, 0.0, 0.0, 0.0) if not self.armed else self.data.qpos[3:7]
        self.data.qvel[:] = 0.0
        self.on_ground = True
        self._mujoco.mj_forward(self.model, self.data)
