"""Trajectory metrics: Sim(3)-aligned ATE, scale drift, velocity-error statistics."""
from __future__ import annotations

import numpy as np
from scipy import stats

from vo.geometry import umeyama_sim3


def align(est: np.ndarray, gt: np.ndarray):
    """Sim(3) Umeyama alignment of Nx3 estimate to Nx3 ground truth: (s, R, t, aligned est)."""
    s, R, t = umeyama_sim3(est, gt)
    return s, R, t, s * est @ R.T + t


def ate_rmse(est: np.ndarray, gt: np.ndarray) -> float:
    """RMS position error (gt units) after Sim(3) alignment."""
    *_, a = align(est, gt)
    return float(np.sqrt(np.mean(np.sum((a - gt) ** 2, 1))))


def scale_drift(est: np.ndarray, gt: np.ndarray) -> float:
    """Relative change of the aligned scale, second half vs first half: ``s2 / s1 - 1``."""
    h = len(est) // 2
    if h < 3:
        return float("nan")
    s1 = umeyama_sim3(est[:h], gt[:h])[0]
    s2 = umeyama_sim3(est[h:], gt[h:])[0]
    return float(s2 / s1 - 1)


def velocity_errors(v_vo: np.ndarray, v_true: np.ndarray, s: float, R: np.ndarray):
    """Velocity errors of scaled VO velocity against truth.

    Args:
        v_vo: Nx3 VO velocity (VO units/s); v_true: Nx3 true velocity (m/s).
        s, R: Umeyama scale and rotation (VO -> world).
    Returns:
        dict of arrays: ``speed_error`` = |λ V_vo| − |V_true| (paper Fig. 9), ``residual`` =
        λ R v_vo − v_true (Nx3), ``along`` = residual projected on the true velocity direction.
    """
    v = s * v_vo @ R.T
    res = v - v_true
    n = np.linalg.norm(v_true, axis=1, keepdims=True)
    u = np.divide(v_true, n, out=np.zeros_like(v_true), where=n > 1e-9)
    return dict(speed_error=np.linalg.norm(v, axis=1) - n[:, 0], residual=res, along=np.sum(res * u, 1), scaled=v)


def distribution_summary(x: np.ndarray) -> dict:
    """mean, std, skewness, p5/p50/p95, max of a 1-D sample."""
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    if len(x) < 3:
        return dict(n=int(len(x)), mean=float("nan"), std=float("nan"), skewness=float("nan"), p5=float("nan"),
                    p50=float("nan"), p95=float("nan"), max=float("nan"))
    return dict(n=int(len(x)), mean=float(x.mean()), std=float(x.std()), skewness=float(stats.skew(x)),
                p5=float(np.percentile(x, 5)), p50=float(np.percentile(x, 50)), p95=float(np.percentile(x, 95)),
                max=float(x.max()))


# ---------------------------------------------------------------- relative pose error (as evo_rpe)
def sim3_apply(s: float, R: np.ndarray, t: np.ndarray, position: np.ndarray, R_wc: np.ndarray):
    """Apply ``x -> s R x + t`` to positions (N,3) and ``R_wc -> R R_wc`` to orientations (N,3,3)."""
    return s * position @ R.T + t, R @ R_wc


def pairs_by_frames(n: int, delta: int = 1) -> np.ndarray:
    """Consecutive pairs ``(i, i + delta)`` for i = 0, delta, 2 delta, .. (evo's default, not all pairs)."""
    ids = np.arange(0, n, delta)
    return np.stack([ids[:-1], ids[1:]], 1) if len(ids) > 1 else np.zeros((0, 2), int)


def pairs_by_path(position: np.ndarray, delta_m: float) -> np.ndarray:
    """Consecutive pairs whose path length along ``position`` first reaches ``delta_m`` (evo ``--delta_unit m``)."""
    ids, run = [0], 0.0
    step = np.linalg.norm(np.diff(position, axis=0), axis=1)
    for i, d in enumerate(step, start=1):
        run += float(d)
        if run >= delta_m:
            ids.append(i)
            run = 0.0
    return np.stack([ids[:-1], ids[1:]], 1) if len(ids) > 1 else np.zeros((0, 2), int)


def rpe_translation(gt_pos, gt_R, est_pos, est_R, pairs) -> np.ndarray:
    """Translation part of the relative pose error per pair (gt units), as evo's ``RPE(translation_part)``.

    .. math:: E_{ij} = (Q_i^{-1} Q_j)^{-1} (P_i^{-1} P_j), \\quad e_{ij} = \\lVert \\mathrm{trans}(E_{ij}) \\rVert
              = \\lVert R_{P_i}^T (p_j - p_i) - R_{Q_i}^T (q_j - q_i) \\rVert

    (Sturm et al., IROS 2012, eq. 1, with Q ground truth and P the estimate, both camera-to-world).
    """
    i, j = pairs[:, 0], pairs[:, 1]
    d_est = np.einsum("nba,nb->na", est_R[i], est_pos[j] - est_pos[i])
    d_gt = np.einsum("nba,nb->na", gt_R[i], gt_pos[j] - gt_pos[i])
    return np.linalg.norm(d_est - d_gt, axis=1)


def error_stats(e: np.ndarray) -> dict:
    """rmse, mean, median, max, n of an error sample (the statistics evo reports)."""
    e = np.asarray(e, float)
    if not len(e):
        return dict(n=0, rmse=float("nan"), mean=float("nan"), median=float("nan"), max=float("nan"))
    return dict(n=int(len(e)), rmse=float(np.sqrt(np.mean(e ** 2))), mean=float(e.mean()),
                median=float(np.median(e)), max=float(e.max()))
