"""Two-view initialization with homography-vs-essential model selection (ORB-SLAM style).

Planar walls are the target case: for a plane the essential matrix is degenerate, so both a
homography and an essential matrix are fitted with RANSAC and scored with truncated symmetric
transfer / epipolar errors; the homography wins when ``S_H / (S_H + S_E) > homography_ratio``.
A homography is decomposed (``cv2.decomposeHomographyMat``) and the solution with the most
points in front of both cameras and small reprojection error is kept; when two solutions tie
(the classic planar two-fold ambiguity) the one whose rotation is closest to the prior (the
autopilot attitude change if given, else identity — hover rotates little) is chosen.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np

from vo.geometry import parallax_deg, rotvec, triangulate

log = logging.getLogger(__name__)

CHI2_2D = 5.99
CHI2_1D = 3.84


@dataclass
class InitResult:
    """Accepted two-view geometry: second camera pose (R_21, t_21), points in camera-1 frame."""

    R: np.ndarray
    t: np.ndarray
    points: np.ndarray          # Mx3 in camera-1 frame (unit scale: |t| arbitrary, rescaled later)
    inlier_index: np.ndarray    # indices into the input correspondences
    model: str                  # "homography" or "essential"
    median_parallax_deg: float
    score_ratio: float


def _h_score(H, x1, x2, sigma):
    Hinv = np.linalg.inv(H)
    def transfer(M, a):
        ah = np.hstack([a, np.ones((len(a), 1))]) @ M.T
        return ah[:, :2] / ah[:, 2:3]
    d1 = np.sum((x2 - transfer(H, x1)) ** 2, 1) / sigma ** 2
    d2 = np.sum((x1 - transfer(Hinv, x2)) ** 2, 1) / sigma ** 2
    ok = (d1 < CHI2_2D) & (d2 < CHI2_2D)
    return float(np.sum(np.where(d1 < CHI2_2D, CHI2_2D - d1, 0) + np.where(d2 < CHI2_2D, CHI2_2D - d2, 0))), ok


def _f_score(F, x1, x2, sigma):
    h1 = np.hstack([x1, np.ones((len(x1), 1))])
    h2 = np.hstack([x2, np.ones((len(x2), 1))])
    l2 = h1 @ F.T
    l1 = h2 @ F
    num = np.sum(h2 * l2, 1) ** 2
    d2 = num / (l2[:, 0] ** 2 + l2[:, 1] ** 2 + 1e-12) / sigma ** 2
    d1 = num / (l1[:, 0] ** 2 + l1[:, 1] ** 2 + 1e-12) / sigma ** 2
    ok = (d1 < CHI2_1D) & (d2 < CHI2_1D)
    return float(np.sum(np.where(d1 < CHI2_1D, CHI2_2D - d1, 0) + np.where(d2 < CHI2_1D, CHI2_2D - d2, 0))), ok


def _evaluate_pose(R, t, K, x1, x2, idx, reproj_px, return_err=False):
    """Triangulate correspondences idx for pose (R, t); return (good mask over idx, points[, max(e1, e2) px])."""
    Kinv = np.linalg.inv(K)
    n1 = (np.hstack([x1[idx], np.ones((len(idx), 1))]) @ Kinv.T)[:, :2]
    n2 = (np.hstack([x2[idx], np.ones((len(idx), 1))]) @ Kinv.T)[:, :2]
    P1 = np.hstack([np.eye(3), np.zeros((3, 1))])
    P2 = np.hstack([R, t.reshape(3, 1)])
    X = triangulate(P1, P2, n1, n2)
    X2 = X @ R.T + t
    good = (X[:, 2] > 0) & (X2[:, 2] > 0) & np.all(np.isfinite(X), 1)
    with np.errstate(divide="ignore", invalid="ignore"):
        e1 = np.hypot(n1[:, 0] - X[:, 0] / X[:, 2], n1[:, 1] - X[:, 1] / X[:, 2]) * K[0, 0]
        e2 = np.hypot(n2[:, 0] - X2[:, 0] / X2[:, 2], n2[:, 1] - X2[:, 1] / X2[:, 2]) * K[0, 0]
    good &= (e1 < reproj_px) & (e2 < reproj_px)
    if return_err:
        return good, X, np.maximum(e1, e2)
    return good, X


def _translation_given_rotation(R, K, x1, x2, idx, reproj_px, iters=5):
    """Unit translation ``t`` of ``X_2 = R X_1 + t`` for a known rotation ``R`` (epipolar constraint
    ``n_2 . (t x R n_1) = 0`` is linear in t), by iteratively reweighted least squares on the
    point-to-epipolar-line distance (pixels). Sign is left to the caller (cheirality)."""
    Kinv = np.linalg.inv(K)
    n1 = np.hstack([x1[idx], np.ones((len(idx), 1))]) @ Kinv.T
    n2 = np.hstack([x2[idx], np.ones((len(idx), 1))]) @ Kinv.T
    r1 = n1 @ R.T
    A = np.cross(r1, n2)                       # t . (R n1 x n2) = 0
    w = np.ones(len(idx))
    t = None
    for _ in range(iters):
        _, _, Vt = np.linalg.svd(A * w[:, None], full_matrices=False)
        t = Vt[-1]
        line = np.cross(t, r1)                 # epipolar line of each point in image 2
        d = np.abs(np.sum(n2 * line, 1)) / (np.hypot(line[:, 0], line[:, 1]) + 1e-12) * K[0, 0]
        sig = max(0.5, 1.4826 * float(np.median(d)))
        w = np.where(d < 3 * sig, 1.0, 0.0) / np.maximum(d, 0.1 * sig) ** 0.5
    return t / np.linalg.norm(t)


def initialize_two_view(px1: np.ndarray, px2: np.ndarray, K: np.ndarray, *, homography_ratio: float = 0.45,
                        reproj_px: float = 2.0, min_parallax_deg: float = 0.2, min_points: int = 40,
                        R_prior: np.ndarray | None = None, sigma_px: float = 1.0,
                        min_parallax_px: float = 0.0, prior_is_exact: bool = True) -> InitResult | None:
    """Relative pose and structure from Nx2 pixel correspondences (undistorted), or None.

    Args:
        px1, px2: matched pixels in the reference and the current image.
        K: intrinsics.
        homography_ratio: model selection threshold on ``S_H / (S_H + S_E)``.
        reproj_px: inlier threshold for triangulated points, pixels.
        min_parallax_deg: required median triangulation angle.
        min_parallax_px: required median triangulation angle times the focal length (pixels).
        min_points: required triangulated inliers.
        R_prior: expected rotation camera1->camera2 (``X_2 = R X_1 + t``), e.g. from attitude.
        prior_is_exact: the prior may replace the fitted rotation (an exact attitude); False: it
            only breaks ties between decompositions (a noisy attitude's error is comparable to
            the parallax of a first pair, and a map triangulated with it has wrong depths).
    Returns:
        InitResult with |t| = 1 (the caller fixes the scale) or None when the geometry is weak.
    """
    x1 = np.asarray(px1, np.float64)
    x2 = np.asarray(px2, np.float64)
    if len(x1) < max(min_points, 8):
        return None
    H, mh = cv2.findHomography(x1, x2, cv2.RANSAC, 2.0 * sigma_px, maxIters=500, confidence=0.999)
    E, me = cv2.findEssentialMat(x1, x2, K, cv2.RANSAC, 0.999, 1.0 * sigma_px)
    if E is not None and E.shape != (3, 3):
        E = E[:3]
    sH, okH = _h_score(H, x1, x2, sigma_px) if H is not None else (0.0, None)
    if E is not None:
        Kinv = np.linalg.inv(K)
        F = Kinv.T @ E @ Kinv
        sE, okE = _f_score(F, x1, x2, sigma_px)
    else:
        sE, okE = 0.0, None
    if sH + sE <= 0:
        return None
    ratio = sH / (sH + sE)
    candidates = []
    if ratio > homography_ratio and H is not None:
        model, idx = "homography", np.flatnonzero(okH)
        n, Rs, ts, _ = cv2.decomposeHomographyMat(H, K)
        for R, t in zip(Rs, ts):
            t = t.ravel()
            if np.linalg.norm(t) < 1e-9:
                continue
            t = t / np.linalg.norm(t)
            good, X = _evaluate_pose(R, t, K, x1, x2, idx, reproj_px)
            candidates.append((int(good.sum()), R, t, good, X))
    elif E is not None:
        model, idx = "essential", np.flatnonzero(okE)
        R1, R2, tt = cv2.decomposeEssentialMat(E)
        for R in (R1, R2):
            for t in (tt.ravel(), -tt.ravel()):
                good, X = _evaluate_pose(R, t, K, x1, x2, idx, reproj_px)
                candidates.append((int(good.sum()), R, t, good, X))
    else:
        return None
    if not candidates:
        return None
    candidates.sort(key=lambda c: -c[0])
    best = candidates[0][0]
    if best < min_points:
        log.debug("init rejected: %d good points (< %d)", best, min_points)
        return None
    tied = [c for c in candidates if c[0] >= 0.9 * best]
    if len(tied) > 1:
        Rp = np.eye(3) if R_prior is None else R_prior
        tied.sort(key=lambda c: np.linalg.norm(rotvec(c[1] @ Rp.T)))
    _, R, t, good, X = tied[0]
    if R_prior is not None and prior_is_exact:
        # A known rotation (autopilot attitude) resolves the rotation/translation ambiguity of a
        # low-parallax pair: over a distant plane a small sideways translation and a small rotation
        # produce almost the same flow, and the homography/essential split of the two sets the
        # ratio baseline/depth -- i.e. the scale the map will carry versus its first baseline.
        Rp = np.asarray(R_prior, float)
        tp = _translation_given_rotation(Rp, K, x1, x2, idx, reproj_px)
        best_p = None
        for sgn in (1.0, -1.0):
            g, Xp, ep = _evaluate_pose(Rp, sgn * tp, K, x1, x2, idx, reproj_px, return_err=True)
            if best_p is None or g.sum() > best_p[0].sum():
                best_p = (g, Xp, sgn * tp, ep)
        _, _, e_vis = _evaluate_pose(R, t, K, x1, x2, idx, reproj_px, return_err=True)
        # the prior must explain the flow as well as the vision solution does: a prior with an error
        # comparable to the parallax (a noisy attitude) fits visibly worse and is not used
        med_p = float(np.median(best_p[3][best_p[0]])) if best_p[0].any() else np.inf
        med_v = float(np.median(e_vis[good])) if good.any() else np.inf
        consistent = med_p <= 1.1 * med_v + 0.01 * sigma_px
        log.debug("init: rotation prior %s (median reprojection error %.3f px vs %.3f px without it)",
                  "used" if consistent else "refused", med_p, med_v)
        if best_p[0].sum() >= max(min_points, 0.8 * good.sum()) and consistent:
            good, X, t = best_p[:3]
            R = Rp
    sel = idx[good]
    X = X[good]
    par = parallax_deg(np.zeros(3), -R.T @ t, X)
    med_par = float(np.median(par))
    if med_par < min_parallax_deg or np.radians(med_par) * K[0, 0] < min_parallax_px:
        log.debug("init rejected: median parallax %.3f deg (< %.3f)", med_par, min_parallax_deg)
        return None
    return InitResult(R, t, X, sel, model, med_par, ratio)
