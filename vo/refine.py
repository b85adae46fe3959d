"""Windowed bundle adjustment with ``scipy.optimize.least_squares`` and a sparse Jacobian.

Parameters are the free keyframe poses (rotation vector + translation, ``X_c = R X_w + t``) and
the 3-D points seen in the window; fixed keyframes (older ones that see window points, or the
two oldest of the window) pin the gauge, including the scale. Residuals are pixel reprojection
errors with a Huber loss. The Jacobian is finite-differenced with a sparsity pattern, so one
evaluation costs a few dozen vectorized reprojections.
"""
from __future__ import annotations

import logging

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import lil_matrix

log = logging.getLogger(__name__)


def _rotate(rvecs: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Rotate pts[i] by rotation vector rvecs[i] (Rodrigues, vectorized)."""
    theta = np.linalg.norm(rvecs, axis=1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        k = np.where(theta > 1e-12, rvecs / theta, 0.0)
    c, s = np.cos(theta), np.sin(theta)
    dot = np.sum(k * pts, axis=1, keepdims=True)
    return c * pts + s * np.cross(k, pts) + (1 - c) * dot * k


def bundle_adjust(poses: list, fixed: list, points: np.ndarray, obs_pose: np.ndarray, obs_point: np.ndarray,
                  obs_px: np.ndarray, K: np.ndarray, max_nfev: int = 8, huber_px: float = 1.5,
                  loss: str = "soft_l1", focal_sigma: float | None = None, focal_prior: float = 0.0):
    """Refine poses and points.

    Args:
        poses: list of (R_cw 3x3, t_cw 3) per keyframe in the window.
        fixed: list of bool, same length, True = pose held constant.
        points: Px3 world points.
        obs_pose, obs_point: int arrays (O,) indexing poses / points of each observation.
        obs_px: Ox2 observed pixels.
        K: intrinsics.
        huber_px: scale of the robust loss (pixels).
        loss: robust loss of ``scipy.optimize.least_squares``. Not ``"huber"``: with it the
            trust-region steps of a car window (KITTI) were all rejected and the call returned its
            starting point unchanged within the VO's 8 evaluations (11 of 14 calls on KITTI 07's
            first 60 frames); ``soft_l1`` (the same scale) converges there and is as robust.
        focal_sigma: None (default) holds ``K`` fixed. A number frees one shared focal scale
            (fx and fy times ``exp(g)``, principal point held) with a prior residual
            ``(g - focal_prior) / focal_sigma`` (pixel-equivalent, through the same loss).
        focal_prior: the prior's centre for ``g`` (log of calibrated focal over ``K``'s).
    Returns:
        (poses, points, rms_px), plus ``g`` (the log focal scale found) when ``focal_sigma`` is given.
    """
    n_pose = len(poses)
    free = [i for i in range(n_pose) if not fixed[i]]
    free_slot = {p: j for j, p in enumerate(free)}
    rv = np.array([cv2.Rodrigues(R)[0].ravel() for R, _ in poses])
    tv = np.array([np.asarray(t, float).ravel() for _, t in poses])
    n_pt = len(points)
    n_free = len(free)
    x0 = np.concatenate([np.hstack([rv[free], tv[free]]).ravel(), points.ravel()])
    n_g = 0 if focal_sigma is None else 1
    if n_g:
        x0 = np.concatenate([x0, [0.0]])
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    slot = np.array([free_slot.get(int(p), -1) for p in obs_pose])

    def unpack(x):
        pr = x[:6 * n_free].reshape(n_free, 6)
        r, t = rv.copy(), tv.copy()
        if n_free:
            r[free], t[free] = pr[:, :3], pr[:, 3:]
        return r, t, x[6 * n_free:6 * n_free + 3 * n_pt].reshape(n_pt, 3)

    def residual(x):
        r, t, X = unpack(x)
        f = np.exp(x[-1]) if n_g else 1.0
        Xc = _rotate(r[obs_pose], X[obs_point]) + t[obs_pose]
        z = np.maximum(Xc[:, 2], 1e-6)
        u = f * fx * Xc[:, 0] / z + cx
        v = f * fy * Xc[:, 1] / z + cy
        res = np.column_stack([u - obs_px[:, 0], v - obs_px[:, 1]]).ravel()
        if n_g:
            res = np.concatenate([res, [(x[-1] - focal_prior) / focal_sigma]])
        return res

    n_obs = len(obs_point)
    A = lil_matrix((2 * n_obs + n_g, len(x0)), dtype=int)
    if n_g:
        A[:, len(x0) - 1] = 1
    rows = np.arange(n_obs)
    for k in range(3):
        A[2 * rows, 6 * n_free + 3 * obs_point + k] = 1
        A[2 * rows + 1, 6 * n_free + 3 * obs_point + k] = 1
    has = slot >= 0
    for k in range(6):
        A[2 * rows[has], 6 * slot[has] + k] = 1
        A[2 * rows[has] + 1, 6 * slot[has] + k] = 1
    res = least_squares(residual, x0, jac_sparsity=A, method="trf", loss=loss, f_scale=huber_px,
                        max_nfev=max_nfev, x_scale="jac", verbose=0)
    r, t, X = unpack(res.x)
    fun = res.fun[:2 * n_obs]
    rms = float(np.sqrt(np.mean(fun ** 2))) if len(fun) else 0.0
    out = [(cv2.Rodrigues(r[i])[0], t[i].copy()) for i in range(n_pose)]
    log.debug("BA: %d poses (%d free), %d points, %d obs, rms %.3f px, nfev %d", n_pose, n_free, n_pt, n_obs, rms, res.nfev)
    if n_g:
        return out, X, rms, float(res.x[-1])
    return out, X, rms
