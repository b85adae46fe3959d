"""Fit the study's Monte-Carlo VO noise model from VO runs and write the scenario TOML.

Model (per scene distance, per velocity axis, metric units)::

    v_meas(t) = v(t - latency) + n + sign(v) * e,   n ~ N(0, sigma^2),  e ~ Exp(mean = overestimation)

plus tracking losses (a Poisson process with ``dropout_rate_per_s``, each lasting on average
``dropout_duration_s``).

Fit (method of moments on the vertical axis, the one the estimator closes its loop on):

1. ``λ``, ``R``: Sim(3) Umeyama alignment of VO positions to ground truth (main map only);
   metric VO velocity = ``λ R v_vo``.
2. latency: lag of the peak of the cross-correlation between metric VO and true vertical
   velocity (parabolic sub-sample interpolation), pooled over distances into one number.
3. residual ``r = v_meas(t) - v_true(t - latency)``, sign-folded ``s = sign(v_true) r`` on frames
   with ``|v_true| >= min_speed_mps``.
4. ``overestimation = max(0, mean(s))`` (n is zero-mean, so the mean of the folded residual is
   the mean of the one-sided term); ``sigma = min(sqrt(var(s) - overestimation^2),
   1.4826 * MAD(s))``: the moment estimate (var of Gaussian + exponential = sigma^2 + mean_e^2)
   is unbiased under the model, the MAD guards against gross outliers (heavy tails beyond the
   model inflate the variance but not the MAD).
5. dropout rate = losses / tracked time; duration = mean time from a loss to the next
   initialization (when no loss happened, the duration of the first initialization is used,
   since recovery from a loss is a re-initialization).
"""
from __future__ import annotations

import math
try:
    import tomllib
except ModuleNotFoundError:          # Python 3.10: the same parser as the tomli package
    import tomli as tomllib
from pathlib import Path

import numpy as np

from vo.metrics import align

DEFAULT_SCENARIOS = {
    "control": "thrust",
    "rate_hz": 100.0,
    "scale": [0.3, 5.0],
    "delay_steps": [3, 5],
    "scene_distance_m": [2.0, 6.0],
    "vo_velocity_noise_mps": 0.02,
}


def _main_mask(ok, map_id):
    if not ok.any():
        return ok
    ids = map_id[ok]
    best = np.bincount(ids - ids.min()).argmax() + ids.min()
    return ok & (map_id == best)


def estimate_latency_s(v_meas: np.ndarray, v_true: np.ndarray, dt_s: float, max_lag_s: float = 0.5) -> float:
    """Lag (s, >= 0 means VO late) maximizing the cross-correlation of two uniformly sampled signals."""
    a = v_meas - v_meas.mean()
    b = v_true - v_true.mean()
    n = len(a)
    max_lag = int(min(max_lag_s / dt_s, n // 4))
    if max_lag < 1:
        return 0.0
    lags = np.arange(-max_lag, max_lag + 1)
    cc = np.array([np.dot(a[max(0, k):n + min(0, k)], b[max(0, -k):n - max(0, k)]) for k in lags])
    i = int(np.argmax(cc))
    frac = 0.0
    if 0 < i < len(cc) - 1:
        den = cc[i - 1] - 2 * cc[i] + cc[i + 1]
        frac = 0.5 * (cc[i - 1] - cc[i + 1]) / den if den != 0 else 0.0
    return float((lags[i] + frac) * dt_s)


def fit_distance(raw: dict, min_speed_mps: float = 0.02, latency_s: float | None = None) -> dict:
    """Noise parameters of one distance from a benchmark raw record (see ``vo.benchmark``)."""
    t, ok, mid = raw["t_s"], raw["ok"], raw["map_id"]
    main = _main_mask(ok, mid)
    duration_s = float(t[-1] - t[0] + (t[1] - t[0])) if len(t) > 1 else 0.0
    out = dict(frames=int(len(t)), tracked_fraction=float(ok.mean()) if len(ok) else 0.0)
    if main.sum() < 10:
        return dict(out, velocity_sigma_mps=float("nan"), overestimation_mps=float("nan"), latency_s=float("nan"),
                    dropout_rate_per_s=float("nan"), dropout_duration_s=float("nan"))
    s, R, _, _ = align(raw["position"][main], raw["gt_position"][main])
    v_meas = (s * raw["velocity"] @ R.T)[:, 2]
    v_true = raw["gt_velocity"][:, 2]
    dt = float(np.median(np.diff(t)))
    # longest contiguous run of the main map for the cross-correlation
    idx = np.flatnonzero(main)
    lat_own = estimate_latency_s(v_meas[idx[0]:idx[-1] + 1][main[idx[0]:idx[-1] + 1]],
                                 v_true[idx[0]:idx[-1] + 1][main[idx[0]:idx[-1] + 1]], dt)
    lat = lat_own if latency_s is None else latency_s
    v_true_lag = np.interp(t - lat, t, v_true)
    fast = main & (np.abs(v_true_lag) >= min_speed_mps)
    folded = np.sign(v_true_lag[fast]) * (v_meas[fast] - v_true_lag[fast])
    med = np.median(folded)
    over = max(0.0, float(np.mean(folded)))
    sigma_mad = 1.4826 * float(np.median(np.abs(folded - med)))
    sigma_mom = float(np.sqrt(max(np.var(folded) - over ** 2, 0.0)))
    sigma = min(sigma_mad, sigma_mom)
    losses = raw.get("lost_t_s", np.zeros(0))
    inits = raw.get("init_t_s", np.zeros(0))
    tracked_time = float(ok.sum()) * dt
    rate = len(losses) / tracked_time if tracked_time > 0 else float("nan")
    gaps = []
    for tl in losses:
        later = inits[inits > tl]
        gaps.append((later[0] if len(later) else t[-1]) - tl)
    if gaps:
        dur = float(np.mean(gaps))
    else:
        dur = float(inits[0] - t[0]) if len(inits) else duration_s
    return dict(out, velocity_sigma_mps=sigma, overestimation_mps=over, latency_s=lat_own,
                dropout_rate_per_s=float(rate), dropout_duration_s=dur, scale_m_per_unit=float(s),
                n_velocity_samples=int(fast.sum()))


def fit_noise_model(raw_by_distance: dict, min_speed_mps: float = 0.02) -> dict:
    """Per-distance fit; latency pooled (median over distances) then residuals refitted with it."""
    ds = sorted(float(d) for d in raw_by_distance)
    first = [fit_distance(raw_by_distance[d], min_speed_mps) for d in ds]
    lats = [f["latency_s"] for f in first if np.isfinite(f["latency_s"])]
    latency = float(np.median(lats)) if lats else 0.0
    fits = [fit_distance(raw_by_distance[d], min_speed_mps, latency) for d in ds]
    return dict(distance_m=ds, per_distance=fits, latency_s=latency)


def _fill(values):
    """Replace NaN by the nearest finite neighbour so the TOML always has numbers."""
    v = np.array(values, float)
    good = np.isfinite(v)
    if not good.any():
        return [0.0] * len(v)
    idx = np.arange(len(v))
    return np.interp(idx, idx[good], v[good]).tolist()


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            raise ValueError(f"cannot write non-finite value {v} to TOML")
        return repr(float(v))
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"unsupported TOML value {v!r}")


def _toml_table(name: str, d: dict, comments: dict | None = None) -> str:
    lines = [f"[{name}]"]
    for k, v in d.items():
        if isinstance(v, dict):
            continue
        c = (comments or {}).get(k)
        lines.append(f"{k} = {_toml_value(v)}" + (f"   # {c}" if c else ""))
    return "\n".join(lines) + "\n"


def noise_toml(fit: dict, scenario_base: dict | None = None) -> str:
    """The scenario TOML: ``[scenarios]`` (from ``scenario_base`` or the default) + ``[vo_noise]``."""
    base = dict(scenario_base) if scenario_base else {"scenarios": dict(DEFAULT_SCENARIOS)}
    base.pop("vo_noise", None)
    if "scenarios" not in base:
        base = {"scenarios": dict(DEFAULT_SCENARIOS), **base}
    pd = fit["per_distance"]
    vo_noise = {
        "distance_m": [float(d) for d in fit["distance_m"]],
        "velocity_sigma_mps": _fill([f["velocity_sigma_mps"] for f in pd]),
        "overestimation_mps": _fill([f["overestimation_mps"] for f in pd]),
        "dropout_rate_per_s": _fill([f["dropout_rate_per_s"] for f in pd]),
        "dropout_duration_s": _fill([f["dropout_duration_s"] for f in pd]),
        "latency_s": float(fit["latency_s"]) if np.isfinite(fit["latency_s"]) else 0.0,
    }
    comments = {
        "velocity_sigma_mps": "1-sigma of the symmetric Gaussian part of the metric velocity error",
        "overestimation_mps": "mean of the one-sided exponential term e>=0 added along sign(v)",
        "dropout_rate_per_s": "tracking-loss events per second",
        "dropout_duration_s": "mean duration of a tracking loss, s",
        "latency_s": "VO latency from the cross-correlation lag",
    }
    parts = ["# VO noise model calibrated by sweeps/calibrate_vo_noise.py (see vo/noise_fit.py)\n"]
    for name, table in base.items():
        if isinstance(table, dict):
            parts.append(_toml_table(name, table, {"vo_velocity_noise_mps": "1-sigma metric velocity noise at 2 m (ignored when [vo_noise] is present)"}))
    parts.append("# calibrated per scene distance; the study interpolates linearly in distance, clamped at the ends\n"
                 + _toml_table("vo_noise", vo_noise, comments))
    text = "\n".join(parts)
    tomllib.loads(text)  # never write a file the study cannot parse
    return text


def load_scenario_base(path) -> dict:
    """Read a TOML to copy ``[scenarios]`` (and other simple tables) from."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"--scenario-base file not found: {p}")
    try:
        return tomllib.loads(p.read_text())
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"--scenario-base {p}: not valid TOML: {e}") from None
