"""The quadrotor: an MJCF model and its autopilot (attitude controller, inner loops, mixer, drag).

The MJCF (:func:`mjcf`) is one free body with four rotors. Each rotor is a ``general`` actuator on a
site with gear ``(0 0 1 0 0 ±c)``: thrust along the body z axis and a reaction yaw torque; motor lag
is MuJoCo's ``filter`` actuator dynamics (first order, ``motor_tau_s``). Contacts are disabled, so
MJX runs no constraint solver. ``jacobian="sparse"`` makes MJX factor the 6×6 mass matrix with its
own elementwise LDL instead of a batched dense Cholesky + two triangular solves (cuSOLVER/cuBLAS
calls that were 44 % of the GPU time of a tick: 58.5 → 112.6 M env-steps/s on an H100, see
``sweeps/profile_step.py`` and the README). Euler's implicit damping is disabled: the model has no
joint damping, and MJX would refactor the mass matrix a second time for nothing (XLA removes the
duplicate in the forward pass, so it measured no speed-up; MuJoCo's C code skips it by itself).
Quadratic aerodynamic drag with wind (eq. 9, per axis) is applied through ``xfrc_applied``.

The autopilot (:func:`autopilot`) is array-generic (``xp`` = numpy or jax.numpy) so that the same
code flies the MJX study and the CPU-MuJoCo software-in-the-loop simulator in ``deploy``:

* ``thrust`` mode: the companion commands a thrust offset ``u`` (N); the autopilot applies a
  vertical force ``m g + u`` (tilt-compensated), attitude from the horizontal acceleration command.
* ``velocity`` mode: the companion commands a vertical velocity; the autopilot's own velocity loop
  (first-order lag ``velocity_loop_tau_s``, or deadbeat per physics step when 0) tracks it with its
  own metric velocity estimate, as an AR.Drone does.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .config import VehicleConfig

G = 9.81
# X configuration: rotor positions (unit arm) and spin directions (yaw torque sign)
_ROTOR_XY = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]], dtype=np.float64) / np.sqrt(2.0)
_ROTOR_SPIN = np.array([1.0, -1.0, 1.0, -1.0])


class VehicleStatic(NamedTuple):
    """Hashable constants of the vehicle and its autopilot (no arrays that JAX would trace)."""
    control: int              # 0 thrust, 1 velocity
    mass_kg: float
    inertia: tuple
    mixer_inv: tuple          # 4x4 flattened: rotor thrusts = M^-1 [T, tau_x, tau_y, tau_z]
    f_max: float
    kp: float
    kd: float
    max_tilt: float
    rho: float
    cda_v: float
    cda_h: float
    vel_tau: float
    sim_dt: float
    n_substeps: int
    thrust_gain: float = 1.0  # actual / commanded thrust change at hover (VehicleConfig.thrust_gain)


def mixer_matrix(cfg: VehicleConfig) -> np.ndarray:
    """Map from rotor thrusts f to [T, tau_x, tau_y, tau_z] for the X configuration."""
    xy = _ROTOR_XY * cfg.arm_length_m
    return np.stack([np.ones(4), xy[:, 1], -xy[:, 0], _ROTOR_SPIN * cfg.yaw_moment_per_thrust_m])


def vehicle_static(cfg: VehicleConfig, control: str) -> VehicleStatic:
    minv = np.linalg.inv(mixer_matrix(cfg))
    return VehicleStatic(
        control=0 if control == "thrust" else 1, mass_kg=float(cfg.mass_kg), inertia=tuple(cfg.inertia_kgm2),
        mixer_inv=tuple(float(v) for v in minv.ravel()), f_max=float(cfg.max_thrust_per_rotor_n),
        kp=float(cfg.attitude_kp_per_s2), kd=float(cfg.attitude_kd_per_s), max_tilt=float(cfg.max_tilt_rad),
        rho=float(cfg.air_density_kgpm3), cda_v=float(cfg.drag_area_vertical_m2),
        cda_h=float(cfg.drag_area_horizontal_m2), vel_tau=float(cfg.velocity_loop_tau_s),
        sim_dt=float(cfg.sim_dt_s), n_substeps=int(cfg.n_substeps), thrust_gain=float(cfg.thrust_gain))


def mjcf(cfg: VehicleConfig) -> str:
    """The vehicle as an MJCF string (physics step ``sim_dt_s``, contacts off, gravity on)."""
    ixx, iyy, izz = cfg.inertia_kgm2
    L = cfg.arm_length_m
    sites, acts = [], []
    for i, ((x, y), s) in enumerate(zip(_ROTOR_XY * L, _ROTOR_SPIN)):
        sites.append(f'<site name="rotor{i}" pos="{x:.6f} {y:.6f} 0.02" size="0.03"/>')
        dyn = (f'dyntype="filter" dynprm="{cfg.motor_tau_s:.6g}"' if cfg.motor_tau_s > 0 else 'dyntype="none"')
        acts.append(f'<general name="motor{i}" site="rotor{i}" gear="0 0 1 0 0 {s * cfg.yaw_moment_per_thrust_m:.6g}" '
                    f'{dyn} ctrllimited="true" ctrlrange="0 {cfg.max_thrust_per_rotor_n:.6g}"/>')
    nl = "\n      "
    return f"""<mujoco model="{cfg.name}">
  <option timestep="{cfg.sim_dt_s:.9g}" gravity="0 0 -{G}" integrator="Euler" jacobian="sparse">
    <flag contact="disable" eulerdamp="disable"/>
  </option>
  <worldbody>
    <body name="quad" pos="0 0 {cfg.hover_height_m:.6g}">
      <freejoint name="root"/>
      <inertial pos="0 0 0" mass="{cfg.mass_kg:.9g}" diaginertia="{ixx:.9g} {iyy:.9g} {izz:.9g}"/>
      <geom type="box" size="{0.7 * L:.4f} {0.7 * L:.4f} 0.02" contype="0" conaffinity="0" mass="0"/>
      {nl.join(sites)}
    </body>
  </worldbody>
  <actuator>
    {(nl[:-2]).join(acts)}
  </actuator>
</mujoco>
"""


def mj_model(cfg: VehicleConfig):
    """A compiled ``mujoco.MjModel`` of the vehicle (imports MuJoCo lazily)."""
    import mujoco
    return mujoco.MjModel.from_xml_string(mjcf(cfg))


def euler_from_quat(q, xp=np):
    """Roll, pitch, yaw (ZYX) from a unit quaternion ``(w, x, y, z)``."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    roll = xp.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = xp.arcsin(xp.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = xp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw


def drag_force(vs: VehicleStatic, vel, wind, xp=np):
    """Quadratic drag with wind, eq. 9 per world axis: ``f = ½ ρ C_D A |w − v| (w − v)``."""
    rel = wind - vel
    cda = xp.asarray(np.array([vs.cda_h, vs.cda_h, vs.cda_v]))
    return 0.5 * vs.rho * cda * xp.abs(rel) * rel


def autopilot(vs: VehicleStatic, qpos, qvel, u_z, a_xy, xp=np):
    """Rotor thrust commands (4,) from the companion's command, at the physics rate.

    Args:
      qpos: free-joint position ``[x y z qw qx qy qz]``; qvel: ``[vx vy vz wx wy wz]`` (world linear,
        body angular velocity, MuJoCo's convention).
      u_z: thrust mode: thrust offset from hover, N; velocity mode: vertical velocity command, m/s.
      a_xy: horizontal acceleration command, m/s², world frame.
    """
    roll, pitch, yaw = euler_from_quat(qpos[3:7], xp)
    c, s = xp.cos(yaw), xp.sin(yaw)
    a_fwd = c * a_xy[0] + s * a_xy[1]
    a_left = -s * a_xy[0] + c * a_xy[1]
    pitch_des = xp.clip(xp.arctan(a_fwd / G), -vs.max_tilt, vs.max_tilt)
    roll_des = xp.clip(-xp.arctan(a_left / G), -vs.max_tilt, vs.max_tilt)
    w = qvel[3:6]
    ix, iy, iz = vs.inertia
    tau_x = ix * (vs.kp * (roll_des - roll) - vs.kd * w[0])
    tau_y = iy * (vs.kp * (pitch_des - pitch) - vs.kd * w[1])
    tau_z = iz * (0.5 * vs.kp * (0.0 - yaw) - 0.5 * vs.kd * w[2])
    if vs.control == 0:
        fz = vs.mass_kg * G + vs.thrust_gain * u_z
    else:
        tau = vs.vel_tau if vs.vel_tau > 0 else vs.sim_dt
        fz = vs.mass_kg * (G + (u_z - qvel[2]) / tau)
    tilt = xp.maximum(xp.cos(roll) * xp.cos(pitch), 0.5)
    thrust = fz / tilt
    wrench = xp.stack([thrust, tau_x, tau_y, tau_z])
    minv = xp.asarray(np.array(vs.mixer_inv).reshape(4, 4))
    f = minv @ wrench
    return xp.clip(f, 0.0, vs.f_max)
