"""Ground-truth flight metrics for SITL summaries: realized scale λ and RTF hover RMSE.

* Realized λ, ``scale_true``: the VO's map scale measured against ground truth — a robust 3-axis
  similarity fit ``C_t = c + λ p_t`` (true camera centres ``C``, VO positions ``p``; one λ, per-axis
  offset ``c``; iteratively trimmed, :func:`fit_scale_robust`) over the final VO map from VO
  initialization to the end of the RTF hover. This is the λ the VO actually delivered (after
  ``--sim-scale`` it is the requested λ up to the VO's own error and drift), not the λ that was asked
  for, and it is what ``λ̂`` must match: RTF flight scales all VO positions by ``λ̂``.
  ``scale_error = λ̂ / scale_true − 1``.
* Diagnostic only, ``scale_vertical_osc``: the true/VO amplitude ratio of the vertical position at the
  self-induced oscillation over the last 3 s of the adaptation (:func:`spectral_scale`, Welch cross-
  spectrum). It is *not* the VO's scale: in closed loop the VO noise drives the oscillation, so the
  true motion is correlated with the VO error and the ratio is biased (by −10…−30 % with the old VO,
  where the law provoked 0.3–1.5 mm of motion); it shows what the law saw. ``scale_error_vertical_osc``
  is ``λ̂`` against it.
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


def fit_scale_robust(true_pos: np.ndarray, vo_pos: np.ndarray, *, n_iter: int = 4, k_mad: float = 5.0,
                     floor_m: float = 2e-3) -> tuple:
    """:func:`fit_scale` with outlier trimming: refit on samples whose residual is within
    ``max(k_mad · 1.4826 · MAD, floor_m)`` of the median residual (VO glitches, a bad frame, the last
    ticks before a loss). Returns ``(λ, c, rms_m, inlier_fraction)``."""
    P = np.asarray(vo_pos, float)
    C = np.asarray(true_pos, float)
    finite = np.all(np.isfinite(P), 1) & np.all(np.isfinite(C), 1)
    keep = finite
    n = int(keep.sum())
    lam, c, rms = fit_scale(C[keep], P[keep])
    for _ in range(n_iter):
        if not np.isfinite(lam):
            break
        r = np.linalg.norm(C - c - lam * P, axis=1)
        rk = r[keep]
        med = float(np.median(rk))
        thr = max(k_mad * 1.4826 * float(np.median(np.abs(rk - med))), floor_m) + med
        new = finite & (r <= thr)
        if new.sum() < 10 or np.array_equal(new, keep):
            break
        keep = new
        lam, c, rms = fit_scale(C[keep], P[keep])
    return lam, c, rms, (float(keep.sum()) / n if n else float("nan"))


def spectral_scale(true_x, vo_x, *, fs_hz: float, min_hz: float = 2.0, nperseg: int = 128) -> float:
    """``λ`` from ``x_vo ≈ x_true / λ`` at the dominant oscillation: ``λ = ΣS_tt / |ΣS_tv|`` over the band
    where the true signal's spectrum is within 20 % of its peak above ``min_hz`` (Welch auto- and cross-
    spectra; the cross-spectrum is unbiased by VO noise and insensitive to the VO's phase lag).
    NaN when the true signal has < 0.1 mm of motion in that band."""
    from scipy.signal import csd, welch
    a, b = np.asarray(true_x, float), np.asarray(vo_x, float)
    if len(a) < nperseg:
        return float("nan")
    f, s_tt = welch(a, fs=fs_hz, nperseg=nperseg)
    _, s_tv = csd(a, b, fs=fs_hz, nperseg=nperseg)
    band = f > min_hz
    if not band.any():
        return float("nan")
    peak = np.max(s_tt[band])
    sel = band & (s_tt >= 0.2 * peak)
    power = float(np.sum(s_tt[sel]) * (f[1] - f[0]))
    cross = float(np.abs(np.sum(s_tv[sel])))
    if power < (1e-4) ** 2 or cross <= 0:
        return float("nan")
    return float(np.sum(s_tt[sel]) / cross)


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
    lam, c, rms, inl = fit_scale_robust(C[sel], P[sel])
    ok_lam = bool(np.isfinite(lam))
    out["scale_true"] = lam if ok_lam else None
    out["scale_error"] = (scale_est / lam - 1.0) if (scale_est is not None and ok_lam) else None
    out["scale_fit_rms_m"] = rms if np.isfinite(rms) else None
    out["scale_fit_samples"] = int(sel.sum())
    out["scale_fit_inlier_fraction"] = inl if np.isfinite(inl) else None
    # diagnostic: the vertical true/VO amplitude ratio at the oscillation, last 3 s of the adaptation
    adapt = np.flatnonzero(mode == "adapt")
    lam_z = float("nan")
    if len(adapt):
        w = adapt[t[adapt] >= t[adapt[-1]] - 3.0]
        w = w[ok[w] & (mid[w] == final_map) & have_truth[w]]
        if len(w) > 150:
            fs = 1.0 / float(np.median(np.diff(t[w])))
            lam_z = spectral_scale(C[w, 2], P[w, 2], fs_hz=fs)
    out["scale_vertical_osc"] = lam_z if np.isfinite(lam_z) else None
    out["scale_error_vertical_osc"] = ((scale_est / lam_z - 1.0) if (scale_est is not None and np.isfinite(lam_z))
                                       else None)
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
    """``scale_true`` (the VO map scale) and the ``scale_vertical_osc`` diagnostic recomputed from a flight log."""
    from deploy.log import read_log

    class _Art:
        class law:
            rtf_settle_s = 3.0
    tr = _LogTrace(read_log(log_dir))
    m = flight_metrics(tr, art=_Art, scale_est=None, t_rtf=None, rtf_hover_end=None)
    return {k: m.get(k) for k in ("scale_true", "scale_fit_rms_m", "scale_fit_inlier_fraction", "scale_vertical_osc")}
