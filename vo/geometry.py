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


def refine_pose_rotation_prior(X: np.ndarray, px: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray,
                               R_prior: np.ndarray, sigma_rot_rad: float, sigma_px: float = 1.0,
                               huber_px: float = 2.0, iters: int = 5):
    """Camera pose from 3-D/2-D matches and a rotation prior (maximum a posteriori, Gauss-Newton).

    Minimizes ``sum_i rho(|pi(R X_i + t) - px_i|^2) / sigma_px^2 + |Log(R R_prior^T)|^2 / sigma_rot^2``
    (``rho``: Huber at ``huber_px``; ``R <- Exp(d) R`` left perturbation, the prior residual
    linearized as ``Log(R R_prior^T) + d``). Why: over a distant or shallow scene a small rotation
    and a small sideways translation move the image almost alike (the bas-relief ambiguity), so
    PnP alone splits the motion between them with a bias that shrinks or inflates the translation,
    i.e. the scale; an attitude measurement of a few tenths of a degree removes the ambiguity
    without overriding the directions in which vision is more precise.

    Args:
        X: (N, 3) world points; px: (N, 2) undistorted pixels; K: intrinsics.
        R, t: initial pose (``X_c = R X_w + t``), e.g. from PnP.
        R_prior: measured rotation (world to camera, same convention as R).
        sigma_rot_rad: 1-sigma of the prior per axis, rad (> 0).
        sigma_px: 1-sigma of the pixel measurements.
    Returns:
        (R, t) refined.
    """
    if not sigma_rot_rad > 0:
        raise ValueError(f"refine_pose_rotation_prior sigma_rot_rad={sigma_rot_rad!r}: expected > 0")
    X = np.asarray(X, float)
    px = np.asarray(px, float)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    R = np.asarray(R, float).copy()
    t = np.asarray(t, float).ravel().copy()
    w_prior = 1.0 / sigma_rot_rad ** 2
    for _ in range(iters):
        Xr = X @ R.T
        Xc = Xr + t
        z = Xc[:, 2]
        front = z > 1e-9
        if front.sum() < 3:
            break
        Xr, Xc, z, p = Xr[front], Xc[front], z[front], px[front]
        ru = fx * Xc[:, 0] / z + cx - p[:, 0]
        rv = fy * Xc[:, 1] / z + cy - p[:, 1]
        e = np.hypot(ru, rv)
        w = np.where(e <= huber_px, 1.0, huber_px / np.maximum(e, 1e-12)) / sigma_px ** 2
        zero = np.zeros_like(z)
        du = np.column_stack([fx / z, zero, -fx * Xc[:, 0] / z ** 2])
        dv = np.column_stack([zero, fy / z, -fy * Xc[:, 1] / z ** 2])
        Ju = np.hstack([np.cross(Xr, du), du])
        Jv = np.hstack([np.cross(Xr, dv), dv])
        H = (Ju * w[:, None]).T @ Ju + (Jv * w[:, None]).T @ Jv
        g = Ju.T @ (w * ru) + Jv.T @ (w * rv)
        phi = rotvec(R @ R_prior.T)
        H[:3, :3] += w_prior * np.eye(3)
        g[:3] += w_prior * phi
        try:
            d = -np.linalg.solve(H, g)
        except np.linalg.LinAlgError:
            break
        R = rodrigues(d[:3]) @ R
        t = t + d[3:]
        if np.linalg.norm(d) < 1e-10:
            break
    return R, t
