"""Ground-truth flight metrics for SITL summaries: realized scale λ and RTF hover RMSE.

* Realized λ, ``scale_true``: the scale of the channel the law observes — the vertical axis over the
  last 6 s of the adaptation (the self-induced oscillation around K_cr), high-passed (0.5 s) to drop
  slow VO drift: ``1/λ = cov(z_true, z_vo) / var(z_true)`` (truth as the regressor, so VO noise does
  not bias it). This is what the VO actually delivered to the estimator,
  not the λ that was requested. ``scale_true_xyz``: the 3-axis fit ``C_t = c + λ p_t`` from VO
  initialization to the end of the RTF hover (dominated by the sideways initialization sway); the
  two differ when the VO's scale is anisotropic or drifts, and both are reported.
* RTF hover RMSE: the RTF hold point ``h`` (VO units) maps to the world point ``c + λ h``; the RMSE
  of the true position about it over the RTF hover after ``law.rtf_settle_s``, before waypoints.
"""
from __future__ import annotations

import numpy as np


def fit_scale(true_pos: np.ndarray, vo_pos: np.ndarray) -> tuple:
    """Least-squares ``true = c + λ vo`` (per-axis offset c, one λ); returns ``(λ, c, rms_m)``."""
    P = np.asarray(vo_pos, float)
    C = np.asarray(true_pos, float)
    Pm, Cm = P - P.mean(0), C - C.mean(0)
    den = float(np.sum(Pm * Pm))
    if len(P) < 10 or den <= 0:
        return float("nan"), np.full(3, np.nan), float("nan")
    lam = float(np.sum(Pm * Cm) / den)
    c = C.mean(0) - lam * P.mean(0)
    rms = float(np.sqrt(np.mean(np.sum((C - c - lam * P) ** 2, 1))))
    return lam, c, rms


def _highpass(x, n: int):
    k = np.ones(n) / n
    return x - np.convolve(np.pad(x, (n // 2, n - 1 - n // 2), mode="edge"), k, mode="valid")


def vertical_scale(true_z, vo_z, *, highpass_samples: int = 50) -> float:
    """``λ`` from ``z_vo ≈ z_true / λ`` on the high-passed heights (truth as the regressor).

    The high-pass (minus a ``highpass_samples`` moving average, 0.5 s at 100 Hz) keeps the oscillation
    the detector sees and removes slow VO drift. NaN with < 0.2 mm (1-sigma) of high-passed true motion.
    """
    true_z, vo_z = np.asarray(true_z, float), np.asarray(vo_z, float)
    if len(true_z) < 2 * highpass_samples:
        return float("nan")
    a = _highpass(true_z, highpass_samples)
    b = _highpass(vo_z, highpass_samples)
    if a.std() < 2e-4:
        return float("nan")
    cov = float(np.dot(a, b))
    return float(np.dot(a, a) / cov) if cov > 0 else float("nan")


def flight_metrics(tr, *, art, scale_est, t_rtf, rtf_hover_end) -> dict:
    """Metrics from a trace with fields t, mode, vo_ok, map_id, vo_pos, true_pos, hold_vo (lists or arrays)."""
    t = np.asarray(tr.t)
    if len(t) == 0:
        return {"scale_true": None, "scale_error": None, "rtf_hover_rmse_m": None}
    mode = np.asarray(tr.mode, dtype=object)
    ok = np.asarray(tr.vo_ok, bool)
    mid = np.asarray(tr.map_id)
    P = np.asarray(tr.vo_pos, float).reshape(len(t), 3)
    C = np.asarray(tr.true_pos, float).reshape(len(t), 3)
    H = np.asarray(tr.hold_vo, float).reshape(len(t), 3)
    have_truth = np.all(np.isfinite(C), 1)
    flying = np.isin(mode, ["adapt", "rtf", "waypoint", "level_hold"])
    out = {}
    if not flying.any() or not have_truth.any():
        return {"scale_true": None, "scale_error": None, "rtf_hover_rmse_m": None}
    final_map = mid[flying][-1]
    end = rtf_hover_end if rtf_hover_end is not None else np.inf
    sel = ok & (mid == final_map) & have_truth & (t <= end) & np.isin(mode, ["vo_init", "adapt", "rtf", "level_hold"])
    lam, c, rms = fit_scale(C[sel], P[sel])
    out["scale_true_xyz"] = lam if np.isfinite(lam) else None
    out["scale_fit_rms_m"] = rms if np.isfinite(rms) else None
    # the last 6 s of the adaptation (the oscillation around K_cr); contiguous ticks, VO tracking
    adapt = np.flatnonzero(mode == "adapt")
    lam_z = float("nan")
    if len(adapt):
        w = adapt[t[adapt] >= t[adapt[-1]] - 6.0]
        w = w[ok[w] & (mid[w] == final_map) & have_truth[w]]
        if len(w) > 100:
            lam_z = vertical_scale(C[w, 2], P[w, 2])
    out["scale_true"] = lam_z if np.isfinite(lam_z) else None
    out["scale_error"] = (scale_est / lam_z - 1.0) if (scale_est is not None and np.isfinite(lam_z)) else None
    out["scale_error_xyz"] = (scale_est / lam - 1.0) if (scale_est is not None and np.isfinite(lam)) else None
    out["rtf_hover_rmse_m"] = None
    if t_rtf is not None and np.isfinite(lam):
        h = (t >= t_rtf + art.law.rtf_settle_s) & (t <= end) & (mode == "rtf") & have_truth & np.all(np.isfinite(H), 1)
        if h.sum() > 10:
            sp = c + lam * H[h]
            err = C[h] - sp
            out["rtf_hover_rmse_m"] = float(np.sqrt(np.mean(np.sum(err ** 2, 1))))
            out["rtf_hover_rmse_z_m"] = float(np.sqrt(np.mean(err[:, 2] ** 2)))
            out["rtf_hover_std_m"] = float(np.sqrt(np.mean(np.sum((C[h] - C[h].mean(0)) ** 2, 1))))
            out["rtf_hover_samples"] = int(h.sum())
    return out


class _LogTrace:
    """A trace rebuilt from ``flight_log.csv`` (for re-evaluating finished flights)."""

    def __init__(self, L: dict):
        self.t = L["t_s"]
        self.mode = L["flight_mode"]
        self.vo_ok = L["vo_ok"] == 1
        self.map_id = np.nan_to_num(L["vo_map_id"], nan=-1).astype(int)
        self.vo_pos = np.stack([L["vo_x"], L["vo_y"], L["vo_z"]], 1)
        self.true_pos = np.stack([L["true_x_m"], L["true_y_m"], L["true_z_m"]], 1)
        self.hold_vo = np.full_like(self.vo_pos, np.nan)


def realized_scale_from_log(log_dir) -> dict:
    """``scale_true`` (vertical, adaptation) and ``scale_true_xyz`` recomputed from a flight log."""
    from deploy.log import read_log

    class _Art:
        class law:
            rtf_settle_s = 3.0
    tr = _LogTrace(read_log(log_dir))
    m = flight_metrics(tr, art=_Art, scale_est=None, t_rtf=None, rtf_hover_end=None)
    return {k: m.get(k) for k in ("scale_true", "scale_true_xyz")}
