"""``--vehicle sim``: the in-process SITL vehicle (CPU MuJoCo) with its simulated camera.

Wraps :class:`~deploy.vehicles.simquad.SimQuad` (physics + the autopilot's own modes) behind the
:class:`~deploy.vehicles.base.Vehicle` interface, on simulation time (faster than real time where
the CPU allows). Fault injection for tests: ``link_loss_at_s`` (the link to the autopilot dies: no
heartbeats reach the companion and no setpoints reach the autopilot, which lands by itself after
``offboard_loss_s``, like PX4's ``COM_OF_LOSS_T``) and ``camera.blackout(t0, t1)``.

The camera runs on its own clock (``camera_fps``, default 30 frames/s) and its frames reach the
companion ``camera_latency_s`` (default 50 ms) after capture; :meth:`SimVehicle.frame` is the flight
loop's frame source (None on ticks without a new frame). ``realism`` (default
:class:`~deploy.vehicles.realism.RealismConfig`, all effects on; ``RealismConfig.off()`` = the study's
twin) configures the effects the study does not model.

The accelerometer (:mod:`deploy.vehicles.imu`, ``imu`` = :class:`~deploy.vehicles.imu.ImuNoise`): every tick
one sample of MuJoCo's accelerometer sensor (the tick's mean, with the grade's noise and bias) is published as
a ``HIGHRES_IMU`` frame and parsed back by the same reader a MAVLink vehicle uses; :meth:`SimVehicle.imu_samples`
hands the flight the samples that arrived since its last call (none while the link is down).
"""
from __future__ import annotations

import logging

import numpy as np

from collections import deque

from deploy.vehicles.base import Vehicle, VehicleState
from deploy.vehicles.imu import ImuModel, ImuNoise, ImuWire
from deploy.vehicles.realism import RealismConfig
from deploy.vehicles.sim_autopilot import SimAutopilot
from deploy.vehicles.sim_camera import Frame, SimCamera
from deploy.vehicles.simquad import SimQuad

log = logging.getLogger(__name__)


class SimVehicle(Vehicle):
    """SITL vehicle. Args: see :class:`SimQuad` and :class:`SimCamera`; starts disarmed on the ground."""
    kind = "sim"

    def __init__(self, *, vehicle: str = "ardrone", control: str = "thrust", rate_hz: float = 100.0, seed: int = 0,
                 scene_distance_m: float = 4.0, image_px=(320, 240), link_loss_at_s: float | None = None,
                 offboard_loss_s: float = 0.5, wind_mps=(0.0, 0.0, 0.0), gust_mps: float = 0.0,
                 camera_fps: float = 30.0, camera_latency_s: float = 0.050, realism: RealismConfig | None = None,
                 imu: ImuNoise | None = None):
        self.realism = RealismConfig() if realism is None else realism
        self.quad = SimQuad(vehicle, control=control, rate_hz=rate_hz, seed=seed, wind_mps=wind_mps,
                            gust_mps=gust_mps, realism=self.realism)
        self.camera = SimCamera(scene_distance_m, width_px=image_px[0], height_px=image_px[1], seed=seed + 1,
                                camera_fps=camera_fps, camera_latency_s=camera_latency_s, realism=self.realism)
        self.camera_fps = float(camera_fps)
        self.camera_latency_s = float(camera_latency_s)
        self.control = control
        self.rate_hz = float(rate_hz)
        self.mass_kg = float(self.quad.cfg.mass_kg)
        self.name = self.quad.cfg.name
        self.mode = "pilot"
        self._seen_mode = "pilot"
        self.link_loss_at_s = link_loss_at_s
        self.offboard_loss_s = float(offboard_loss_s)
        self.autopilot = SimAutopilot(self.quad)         # the pilot/land modes (shared with the loopback autopilot)
        self._last_cmd = (0.0, np.zeros(2))
        self._last_cmd_t = 0.0
        self._takeoff = False
        self.imu = ImuModel(imu, seed=seed)
        self._imu_wire = ImuWire()
        self._imu_buf: deque = deque(maxlen=1000)      # ~10 s at 100 Hz: a reader that stalls loses the oldest

    # ------------------------------------------------------------------ link
    def _link_up(self) -> bool:
        return self.link_loss_at_s is None or self.quad.t_s < self.link_loss_at_s

    def state(self) -> VehicleState:
        q = self.quad
        age = 0.0 if self._link_up() else q.t_s - self.link_loss_at_s
        R = q.R_wb
        # the clock in whole milliseconds, as MAVLink's time_boot_ms carries it to a lockstep companion:
        # the same flight through the loopback autopilot then crosses every time threshold on the same tick
        t = round(q.t_s * 1000) / 1000.0
        if self._link_up():          # a dead link carries no heartbeat: the companion keeps the last mode it saw
            self._seen_mode = self.mode
        return VehicleState(t_s=t, heartbeat_age_s=age, R_wb=R if self._link_up() else None, armed=q.armed,
                            landed=q.landed, mode=self._seen_mode, true_pos_m=q.pos, true_vel_mps=q.vel, true_R_wb=R,
                            ap_time_boot_ms=int(round(q.t_s * 1000)))

    # ------------------------------------------------------------------ commands
    def arm(self) -> None:
        if self._link_up():
            self.quad.armed = True

    def takeoff(self) -> None:
        if self._link_up():
            self.mode = "pilot"
            self._takeoff = True

    def pilot_sway(self, amplitude_m: float, period_s: float) -> None:
        if self._link_up():
            self.autopilot.start_sway(amplitude_m, period_s)

    def set_offboard(self) -> None:
        if self._link_up():
            self.mode = "offboard"
            self._last_cmd_t = self.quad.t_s

    def land(self) -> None:
        if self._link_up():
            self.mode = "land"

    def tick(self, u_z: float = 0.0, a_xy=(0.0, 0.0)) -> VehicleState:
        q = self.quad
        if self._link_up():
            self._last_cmd = (float(u_z), np.asarray(a_xy, float))
            self._last_cmd_t = q.t_s
        elif self.mode == "offboard" and q.t_s - self._last_cmd_t > self.offboard_loss_s:
            log.warning("autopilot: offboard setpoints lost for %.2f s -> LAND", q.t_s - self._last_cmd_t)
            self.mode = "land"
        self.autopilot.step(self.mode, *self._last_cmd)
        if self._link_up():           # this tick's accelerometer sample, over HIGHRES_IMU
            t = round(q.t_s * 1000) / 1000.0
            smp = self.imu.sample(t, q.specific_force_flu, q.dt_s)
            self._imu_buf.append(self._imu_wire.roundtrip(smp, R_wb=q.R_wb))
        return self.state()

    def imu_samples(self) -> list:
        """The :class:`~deploy.vehicles.imu.ImuSample` s received since the last call (oldest first)."""
        out = list(self._imu_buf)
        self._imu_buf.clear()
        return out

    def frame(self, st: VehicleState) -> Frame | None:
        """The frame source: the newest camera frame that reached the companion by ``st.t_s`` (rendered
        from the true pose at its capture time, with its capture stamp and attitude), or None."""
        return self.camera.poll(st.t_s, self.quad.history.at)
