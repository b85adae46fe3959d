"""Windowed bundle adjustment (vo.refine): with the VO's evaluation budget it must actually move a
perturbed window towards the observations, outliers included (issue 14: with scipy's Huber loss the
trust-region steps were all rejected and the VO's BA returned its starting point)."""
from __future__ import annotations

import numpy as np
import pytest

from vo.config import VOConfig
from vo.geometry import rodrigues
from vo.refine import bundle_adjust

K = np.array([[700.0, 0, 610], [0, 700.0, 185], [0, 0, 1]])


def _window(seed=0, n_kf=8, n_pts=400, noise_px=0.5, outlier_frac=0.05):
    """A car-like window: keyframes 0.8 units apart along the optical axis, points 5-60 units ahead."""
    rng = np.random.default_rng(seed)
    poses = []
    for k in range(n_kf):
        R = rodrigues(np.array([0.0, np.radians(1.5) * k, 0.0]))       # a gentle turn
        C = np.array([0.0, 0.0, 0.8 * k])
        poses.append((R, -R @ C))
    X = np.column_stack([rng.uniform(-20, 20, n_pts), rng.uniform(-3, 2, n_pts), rng.uniform(10, 60, n_pts)])
    op, opt, opx = [], [], []
    for k, (R, t) in enumerate(poses):
        Xc = X @ R.T + t
        uv = Xc[:, :2] / Xc[:, 2:3] * 700.0 + K[:2, 2]
        vis = (Xc[:, 2] > 1) & (uv[:, 0] > 0) & (uv[:, 0] < 1226) & (uv[:, 1] > 0) & (uv[:, 1] < 370)
        idx = np.flatnonzero(vis)
        px = uv[idx] + rng.normal(0, noise_px, (len(idx), 2))
        bad = rng.random(len(idx)) < outlier_frac
        px[bad] += rng.normal(0, 15.0, (bad.sum(), 2))
        op.append(np.full(len(idx), k))
        opt.append(idx)
        opx.append(px)
    return poses, X, np.concatenate(op), np.concatenate(opt), np.vstack(opx)


def _perturb(poses, X, seed=1):
    rng = np.random.default_rng(seed)
    out = [poses[0], poses[1]]
    for R, t in poses[2:]:
        out.append((rodrigues(rng.normal(0, np.radians(0.03), 3)) @ R, t + rng.normal(0, 0.01, 3)))
    return out, X * (1 + rng.normal(0, 0.01, (len(X), 1)))


def _median_err(poses, X, op, opt, opx):
    e = []
    for k, (R, t) in enumerate(poses):
        m = op == k
        Xc = X[opt[m]] @ R.T + t
        e.append(np.linalg.norm(Xc[:, :2] / Xc[:, 2:3] * 700.0 + K[:2, 2] - opx[m], axis=1))
    return float(np.median(np.concatenate(e)))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_ba_with_the_vo_budget_reduces_the_error(seed):
    """From a perturbed start, with the VO's own loss and evaluation budget, the BA brings the
    median reprojection error at least half-way back to the noise level and the free keyframe
    centres closer to the truth."""
    cfg = VOConfig()
    truth, X_true, op, opt, opx = _window(seed)
    start, X0 = _perturb(truth, X_true, seed + 10)
    fixed = [True, True] + [False] * (len(truth) - 2)
    poses, X, _ = bundle_adjust(start, fixed, X0, op, opt, opx, K, max_nfev=cfg.ba_max_nfev, loss=cfg.ba_loss)
    e_true, e0, e1 = (_median_err(p, x, op, opt, opx) for p, x in ((truth, X_true), (start, X0), (poses, X)))
    assert e1 <= e_true + 0.5 * (e0 - e_true), (e_true, e0, e1)

    def centre_err(ps):
        return np.median([np.linalg.norm(-R.T @ t + Rt.T @ tt) for (R, t), (Rt, tt) in zip(ps[2:], truth[2:])])
    assert centre_err(poses) < centre_err(start), (centre_err(start), centre_err(poses))


def test_vo_bundle_adjustment_makes_progress_on_a_car_sequence():
    """On real forward motion (KITTI 07, first 60 frames, 1-deg attitude prior) every BA call of
    the VO lowers the window's reprojection RMS: with scipy's Huber loss 11 of 14 calls returned
    their starting point unchanged (all trust-region steps rejected within ``ba_max_nfev``), so the
    map was never refined there."""
    import sys
    from pathlib import Path
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import test_vo_real_tracking as H
    import vo.odometry as O

    ratios = []

    def wrapped(poses, fixed, points, op, opt, opx, K_, **kw):
        out, X, rms = bundle_adjust(poses, fixed, points, op, opt, opx, K_, **kw)
        e = []
        for j, (R, t) in enumerate(poses):
            m = op == j
            Xc = points[opt[m]] @ R.T + t
            e.append((Xc[:, :2] / Xc[:, 2:3] * K_[0, 0] + K_[:2, 2] - opx[m]).ravel())
        ratios.append(rms / np.sqrt(np.mean(np.concatenate(e) ** 2)))
        return out, X, rms

    images, t, cam, gp, gR = H._load("kitti_07", 60)
    mp = pytest.MonkeyPatch()
    mp.setattr(O, "bundle_adjust", wrapped)
    try:
        H._run(images, t, cam, gR, noise_deg=1.0, seed=0)
    finally:
        mp.undo()
    assert len(ratios) >= 5
    assert max(ratios) < 0.9999, np.round(ratios, 4)


def _turn_window(seed, n_kf=8, n_pts=500, noise_px=0.5, yaw_deg=4.0):
    """A car turning (``yaw_deg`` per keyframe while moving 0.8 units): where a wrong focal length shows."""
    rng = np.random.default_rng(seed)
    poses = []
    for k in range(n_kf):
        R = rodrigues(np.array([0.0, np.radians(yaw_deg) * k, 0.0]))
        C = np.array([0.0, 0.0, 0.8 * k])
        poses.append((R, -R @ C))
    X = np.column_stack([rng.uniform(-40, 40, n_pts), rng.uniform(-3, 2, n_pts), rng.uniform(8, 50, n_pts)])
    op, opt, opx = [], [], []
    for k, (R, t) in enumerate(poses):
        Xc = X @ R.T + t
        uv = Xc[:, :2] / Xc[:, 2:3] * 700.0 + K[:2, 2]
        idx = np.flatnonzero((Xc[:, 2] > 1) & (uv[:, 0] > 0) & (uv[:, 0] < 1226) & (uv[:, 1] > 0) & (uv[:, 1] < 370))
        op.append(np.full(len(idx), k))
        opt.append(idx)
        opx.append(uv[idx] + rng.normal(0, noise_px, (len(idx), 2)))
    return poses, X, np.concatenate(op), np.concatenate(opt), np.vstack(opx)


@pytest.mark.parametrize("seed", [0, 1])
def test_ba_free_focal_recovers_a_wrong_focal_in_a_turn(seed):
    """Given a focal 3 % too long, the BA with a free shared focal (``focal_sigma``) moves it at
    least half-way back in a turning window; with the focal held (default) nothing is returned for it."""
    truth, X_true, op, opt, opx = _turn_window(seed)
    K_long = K.copy()
    K_long[0, 0] *= 1.03
    K_long[1, 1] *= 1.03
    fixed = [True, True] + [False] * (len(truth) - 2)
    out = bundle_adjust(truth, fixed, X_true, op, opt, opx, K_long, max_nfev=40, focal_sigma=0.03)
    assert len(out) == 4
    f = 1.03 * np.exp(out[3])
    assert abs(f - 1.0) < 0.015, f
    assert len(bundle_adjust(truth, fixed, X_true, op, opt, opx, K_long, max_nfev=2)) == 3
