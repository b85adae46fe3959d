"""Small rigid-body helpers: rotations, quaternions, triangulation, Sim(3) Umeyama alignment.

Conventions: ``R_ab`` rotates vectors from frame b into frame a; a pose ``(R_cw, t_cw)`` maps
world points into the camera: ``X_c = R_cw X_w + t_cw``. Quaternions are (w, x, y, z).
"""
from __future__ import annotations

import cv2
import numpy as np


def rodrigues(rvec: np.ndarray) -> np.ndarray:
    """Rotation vector (rad) -> 3x3 rotation matrix."""
    return cv2.Rodrigues(np.asarray(rvec, float).reshape(3, 1))[0]


def rotvec(R: np.ndarray) -> np.ndarray:
    """3x3 rotation matrix -> rotation vector (rad)."""
    return cv2.Rodrigues(np.asarray(R, float))[0].ravel()


def rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def euler_zyx(roll_rad: float, pitch_rad: float, yaw_rad: float) -> np.ndarray:
    """Body-to-world rotation from roll, pitch, yaw (Z-Y-X intrinsic)."""
    return rot_z(yaw_rad) @ rot_y(pitch_rad) @ rot_x(roll_rad)


def quat_to_rot(q: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) -> rotation matrix."""
    w, x, y, z = np.asarray(q, float) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def rot_to_quat(R: np.ndarray) -> np.ndarray:
    """Rotation matrix -> unit quaternion (w, x, y, z), w >= 0."""
    R = np.asarray(R, float)
    tr = np.trace(R)
    if tr > 0:
        s = 2 * np.sqrt(tr + 1)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2 * np.sqrt(1 + R[0, 0] - R[1, 1] - R[2, 2])
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif R[1, 1] > R[2, 2]:
        s = 2 * np.sqrt(1 + R[1, 1] - R[0, 0] - R[2, 2])
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = 2 * np.sqrt(1 + R[2, 2] - R[0, 0] - R[1, 1])
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    q = np.array(q)
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def as_rotation(attitude) -> np.ndarray:
    """Accept a 3x3 matrix or a (w, x, y, z) quaternion; return a 3x3 rotation matrix."""
    a = np.asarray(attitude, float)
    if a.shape == (3, 3):
        return a
    if a.shape == (4,):
        return quat_to_rot(a)
    raise ValueError(f"attitude has shape {a.shape}: expected a 3x3 rotation matrix or a (w, x, y, z) quaternion")


def triangulate(P1: np.ndarray, P2: np.ndarray, x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """Linear triangulation of Nx2 normalized coordinates with 3x4 normalized projections -> Nx3."""
    Xh = cv2.triangulatePoints(P1, P2, x1.T.astype(float), x2.T.astype(float))
    return (Xh[:3] / Xh[3]).T


def parallax_deg(C1: np.ndarray, C2: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Angle (deg) at each point X (Nx3) between the rays to camera centres C1 and C2 (3,) or (N,3)."""
    a = X - C1
    b = X - C2
    cosang = np.sum(a * b, axis=1) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1) + 1e-12)
    return np.degrees(np.arccos(np.clip(cosang, -1, 1)))


def umeyama_sim3(src: np.ndarray, dst: np.ndarray):
    """Least-squares similarity ``dst ≈ s R src + t`` (Umeyama 1991).

    Args:
        src, dst: Nx3 corresponding points (N >= 3, not all collinear for a unique R).
    Returns:
        (s, R, t): scale (dst units per src unit), 3x3 rotation, translation (dst units).
    """
    src = np.asarray(src, float)
    dst = np.asarray(dst, float)
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    var_s = np.mean(np.sum(xs * xs, axis=1))
    cov = xd.T @ xs / len(src)
    U, D, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1
    R = U @ S @ Vt
    s = float(np.trace(np.diag(D) @ S) / var_s) if var_s > 0 else 1.0
    t = mu_d - s * R @ mu_s
    return s, R, t
