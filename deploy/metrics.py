"""Ground-truth flight metrics for SITL summaries: realized scale λ and RTF hover RMSE.

* Realized λ, ``scale_true``: the scale of the channel the law observes — the vertical VO position
  over the last 3 s of the adaptation (the self-induced oscillation around K_cr), as the amplitude
  ratio true/VO at the oscillation frequency (:func:`spectral_scale`: Welch cross-spectrum, so VO
  noise does not bias it and the VO's lag does not matter; slow VO drift is outside the band). This is what the VO actually delivered to the estimator,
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
    lam, c, rms = fit_scale(C[sel], P[sel])
    out["scale_true_xyz"] = lam if np.isfinite(lam) else None
    out["scale_fit_rms_m"] = rms if np.isfinite(rms) else None
    # the last 3 s of the adaptation (the self-induced oscillation around K_cr), VO tracking
    adapt = np.flatnonzero(mode == "adapt")
    lam_z = float("nan")
    if len(adapt):
        w = adapt[t[adapt] >= t[adapt[-1]] - 3.0]
        w = w[ok[w] & (mid[w] == final_map) & have_truth[w]]
        if len(w) > 150:
            fs = 1.0 / float(np.median(np.diff(t[w])))
            lam_z = spectral_scale(C[w, 2], P[w, 2], fs_hz=fs)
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
