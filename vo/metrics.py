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
