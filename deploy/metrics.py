"""Ground-truth flight metrics for SITL summaries: realized scale λ and RTF hover RMSE.

* Realized λ: least-squares fit ``C_t = c + λ p_t`` of the true camera centres ``C_t`` (m) to the
  VO positions ``p_t`` (VO units, world-aligned axes) over the ticks the VO tracked on the map the
  estimator flew on, from VO initialization to the end of the RTF hover (``scale_true``), and over
  the adaptation only (``scale_true_adapt``). This is what the VO actually delivered, including any
  scale drift, not the λ that was requested.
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


def flight_metrics(tr, *, art, scale_est, t_rtf, rtf_hover_end) -> dict:
    t = np.asarray(tr.t)
    if len(t) == 0:
        return {"scale_true": None, "scale_error": None, "rtf_hover_rmse_m": None}
    mode = np.asarray(tr.mode, dtype=object)
    ok = np.asarray(tr.vo_ok, bool)
    mid = np.asarray(tr.map_id)
    P = np.asarray(tr.vo_pos, float)
    C = np.asarray(tr.true_pos, float)
    H = np.asarray(tr.hold_vo, float)
    have_truth = np.all(np.isfinite(C), 1)
    flying = np.isin(mode, ["adapt", "rtf", "waypoint", "level_hold"])
    out = {}
    if not flying.any() or not have_truth.any():
        return {"scale_true": None, "scale_error": None, "rtf_hover_rmse_m": None}
    final_map = mid[flying][-1]
    end = rtf_hover_end if rtf_hover_end is not None else np.inf
    sel = ok & (mid == final_map) & have_truth & (t <= end) & np.isin(mode, ["vo_init", "adapt", "rtf", "level_hold"])
    lam, c, rms = fit_scale(C[sel], P[sel])
    out["scale_true"] = lam if np.isfinite(lam) else None
    out["scale_fit_rms_m"] = rms if np.isfinite(rms) else None
    sel_a = sel & np.isin(mode, ["vo_init", "adapt"])
    lam_a, _, _ = fit_scale(C[sel_a], P[sel_a])
    out["scale_true_adapt"] = lam_a if np.isfinite(lam_a) else None
    out["scale_error"] = (scale_est / lam - 1.0) if (scale_est is not None and np.isfinite(lam)) else None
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
