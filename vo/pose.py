"""Camera pose of one frame from map points: PnP, translation for a known rotation, attitude fusion.

Conventions as in :mod:`vo.geometry`: ``X_c = R X_w + t``; pixels are undistorted.
"""
from __future__ import annotations

import cv2
import numpy as np

from vo.attitude import AttitudePrior
from vo.geometry import refine_pose_rotation_prior


def reprojection_errors(K, R, t, X, px) -> np.ndarray:
    """Pixel distance of each projected point to its observation (inf behind the camera)."""
    Xc = X @ R.T + t
    z = np.maximum(Xc[:, 2], 1e-9)
    uv = np.column_stack([K[0, 0] * Xc[:, 0] / z + K[0, 2], K[1, 1] * Xc[:, 1] / z + K[1, 2]])
    e = np.linalg.norm(uv - px, axis=1)
    e[Xc[:, 2] <= 0] = np.inf
    return e


def solve_pnp(K, X, px, R_pred, t_pred, reproj_px: float, min_points: int):
    """Pose from 3-D/2-D matches: Levenberg-Marquardt from the prediction with a shrinking inlier
    gate (4x, then 1x ``reproj_px``); EPnP-RANSAC when that keeps too few inliers.
    Returns (R, t, inlier mask)."""
    rvec = cv2.Rodrigues(R_pred)[0]
    tvec = t_pred.reshape(3, 1).copy()
    inl = np.ones(len(X), bool)
    for mult in (4.0, 1.0):
        if inl.sum() < 6:
            break
        rvec, tvec = cv2.solvePnPRefineLM(X[inl], px[inl].astype(np.float64), K, None, rvec, tvec)
        inl = reprojection_errors(K, cv2.Rodrigues(rvec)[0], tvec.ravel(), X, px) < reproj_px * mult
    if inl.sum() < max(min_points, 0.5 * len(X)):
        ok, rvec2, tvec2, idx = cv2.solvePnPRansac(X, px.astype(np.float64), K, None, reprojectionError=reproj_px,
                                                   iterationsCount=100, confidence=0.999, flags=cv2.SOLVEPNP_EPNP)
        if ok and idx is not None and len(idx) >= 6:
            m = np.zeros(len(X), bool)
            m[idx.ravel()] = True
            rvec2, tvec2 = cv2.solvePnPRefineLM(X[m], px[m].astype(np.float64), K, None, rvec2, tvec2)
            inl2 = reprojection_errors(K, cv2.Rodrigues(rvec2)[0], tvec2.ravel(), X, px) < reproj_px
            if inl2.sum() > inl.sum():
                rvec, tvec, inl = rvec2, tvec2, inl2
    return cv2.Rodrigues(rvec)[0], tvec.ravel(), inl


def translation_given_rotation(K, R, X, px, t0) -> np.ndarray:
    """Camera translation for a known rotation: the projection equations are linear in t
    (weighted by 1/depth so the residuals are pixels). Used with an exact attitude: over a
    distant plane PnP cannot split the image motion between rotation and translation well, and
    a biased split scales the vertical and the horizontal motion differently (anisotropy)."""
    Xr = X @ R.T
    x = (px[:, 0] - K[0, 2]) / K[0, 0]
    y = (px[:, 1] - K[1, 2]) / K[1, 1]
    t = np.asarray(t0, float).copy()
    for _ in range(2):
        w = 1.0 / np.maximum(Xr[:, 2] + t[2], 1e-6)
        n = len(X)
        A = np.zeros((2 * n, 3))
        b = np.zeros(2 * n)
        A[:n, 0], A[:n, 2], b[:n] = w, -x * w, (x * Xr[:, 2] - Xr[:, 0]) * w
        A[n:, 1], A[n:, 2], b[n:] = w, -y * w, (y * Xr[:, 2] - Xr[:, 1]) * w
        t = np.linalg.lstsq(A, b, rcond=None)[0]
    return t


def fuse_attitude(K, X, px, R, t, inl, R_att, prior: AttitudePrior, reproj_px: float):
    """Combine a PnP pose with the attitude rotation ``R_att`` (world-to-camera of the map).

    An exact attitude (``prior.is_exact()``) gives the rotation and only the translation is
    solved; otherwise the pose is the MAP fusion with the windowed prior of ``prior``. The prior
    counts as much as the image allows: a pose that loses more than 10 % of the PnP inliers is
    refused and the prior loosened (x4, x16) rather than dropped, so one inconsistent frame does
    not hand the rotation back to vision for good. Records the frame in ``prior``.
    Returns (R, t, inlier mask).
    """
    R_vis = R
    R_p = None
    out = (R, t, inl)
    for k in range(4):
        if k == 0 and not prior.is_exact():
            continue
        if k == 0:
            R_f, t_f = R_att, translation_given_rotation(K, R_att, X[inl], px[inl], t)
        else:
            if R_p is None:
                R_p, sigma_rad = prior.prior(R_vis, R_att)
            R_f, t_f = refine_pose_rotation_prior(X[inl], px[inl], K, R_vis, t, R_p, sigma_rad * 4 ** (k - 1))
        inl_f = reprojection_errors(K, R_f, t_f, X, px) < reproj_px
        if inl_f.sum() >= 0.9 * inl.sum():
            out = (R_f, t_f, inl_f)
            break
    prior.observe(R_vis, R_att)
    return out
