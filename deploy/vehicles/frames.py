"""Frame conventions between the flight loop and MAVLink, shared by the companion and the loopback
autopilot so both directions are exact inverses.

* Flight loop / simulator: world ENU-like (x east = towards the wall, y north, z up), body FLU.
* MAVLink: local NED (x north, y east, z down), body FRD; quaternions ``(w, x, y, z)``.

Attitude setpoint from a horizontal acceleration command (the mapping ``diffscale.vehicle.autopilot``
uses): ``pitch = atan(a_fwd / g)``, ``roll = -atan(a_left / g)``, with ``(a_fwd, a_left)`` the command
rotated into the heading frame. Collective thrust (normalized 0..1, ``SET_ATTITUDE_TARGET.thrust``):
``thrust = hover_thrust_norm * T_body / (m g)`` with ``T_body = (m g + u_z) / max(cos φ cos θ, 0.5)``
(tilt-compensated with the measured attitude): a thrust curve linear in force through zero and the
hover point (PX4 ``MPC_THR_HOVER`` / ArduPilot ``MOT_THST_HOVER`` with a linearized thrust curve).
"""
from __future__ import annotations

import math

import numpy as np

G = 9.81
T_ENU_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])   # symmetric, its own inverse
F_FLU_FRD = np.diag([1.0, -1.0, -1.0])


def enu_to_ned(v) -> np.ndarray:
    return T_ENU_NED @ np.asarray(v, float)


ned_to_enu = enu_to_ned


def R_flu_enu_to_frd_ned(R: np.ndarray) -> np.ndarray:
    return T_ENU_NED @ R @ F_FLU_FRD


R_frd_ned_to_flu_enu = R_flu_enu_to_frd_ned        # the same map is its own inverse


def euler_zyx_to_R(roll: float, pitch: float, yaw: float) -> np.ndarray:
    cr, sr, cp, sp, cy, sy = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch), math.cos(yaw), math.sin(yaw)
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                     [-sp, cp * sr, cp * cr]])


def R_to_euler_zyx(R: np.ndarray) -> tuple:
    pitch = -math.asin(max(-1.0, min(1.0, R[2, 0])))
    return math.atan2(R[2, 1], R[2, 2]), pitch, math.atan2(R[1, 0], R[0, 0])


def R_to_quat(R: np.ndarray) -> np.ndarray:
    """Rotation matrix -> unit quaternion ``(w, x, y, z)`` with w >= 0."""
    m = np.asarray(R, float)
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif m[1, 1] > m[2, 2]:
        s = math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    q = np.array(q)
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def quat_to_R(q) -> np.ndarray:
    w, x, y, z = (float(v) for v in q)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def tilt_factor(R_wb: np.ndarray) -> float:
    """``max(cos φ cos θ, 0.5)`` = the body z axis' vertical component (clamped as the autopilot does)."""
    return max(float(R_wb[2, 2]), 0.5)


def attitude_setpoint(a_xy, R_wb: np.ndarray, max_tilt_rad: float) -> tuple:
    """(roll, pitch, yaw) FLU/ENU setpoint for world acceleration ``a_xy`` (m/s²) at the current heading."""
    _, _, yaw = R_to_euler_zyx(R_wb)
    c, s = math.cos(yaw), math.sin(yaw)
    a_fwd = c * a_xy[0] + s * a_xy[1]
    a_left = -s * a_xy[0] + c * a_xy[1]
    pitch = max(-max_tilt_rad, min(max_tilt_rad, math.atan(a_fwd / G)))
    roll = max(-max_tilt_rad, min(max_tilt_rad, -math.atan(a_left / G)))
    return roll, pitch, yaw


def accel_from_attitude(roll: float, pitch: float, R_wb: np.ndarray) -> np.ndarray:
    """Inverse of :func:`attitude_setpoint` at the vehicle's current heading: world ``a_xy`` (m/s²)."""
    _, _, yaw = R_to_euler_zyx(R_wb)
    a_fwd, a_left = G * math.tan(pitch), -G * math.tan(roll)
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([c * a_fwd - s * a_left, s * a_fwd + c * a_left])


def thrust_norm_from_uz(u_z: float, R_wb: np.ndarray, *, mass_kg: float, hover_thrust_norm: float) -> float:
    """Normalized collective thrust (0..1) for a vertical force ``m g + u_z`` (N) at attitude ``R_wb``."""
    t_body = (mass_kg * G + u_z) / tilt_factor(R_wb)
    return float(min(1.0, max(0.0, hover_thrust_norm * t_body / (mass_kg * G))))


def uz_from_thrust_norm(thrust: float, R_wb: np.ndarray, *, mass_kg: float, hover_thrust_norm: float) -> float:
    """Inverse of :func:`thrust_norm_from_uz`: the thrust offset ``u_z`` (N) that ``autopilot`` turns back
    into the same body thrust at attitude ``R_wb``."""
    t_body = float(thrust) / hover_thrust_norm * mass_kg * G
    return t_body * tilt_factor(R_wb) - mass_kg * G
