"""Calibration after a search: per-delay α(N) and the noise slope β fitted on the calibration episodes
(:func:`fit_delay_calibration`, :func:`calibrate_stage`)."""
from __future__ import annotations

import numpy as np

from ..montecarlo import valid_estimates
from .checkpoints import Stages
from .runner import Runner
from .space import calibrated_space

CALIBRATED_NOTE = ("alpha(N) calibrated per delay N (control ticks) after the tuning: log(K_cr / lambda) = log alpha(N) - "
                   "noise_bias_gain * rho, least squares on the calibration episodes (diffscale.tune.calibrate_stage); "
                   "delays without calibration episodes follow the fixed-gain shape; alpha_factor is the tuned multiplier "
                   "before calibration")
CAL_MIN_EPISODES = 8      # a delay needs this many estimated calibration episodes for its own α(N)
BETA_MAX = 10.0           # |β| the law accepts (LawConfig.noise_bias_gain's range)


def fit_delay_calibration(k_cr, scale, delay, rho, ok, base_table) -> tuple[np.ndarray, float]:
    """``(α(N) table, β)`` from ``log(K_cr / λ) = log α(N) − β ρ`` (per-delay intercepts, one noise slope),
    least squares over the estimated episodes ``ok``, refitted once without the residuals beyond 4 MADs. β is
    bounded to ``±BETA_MAX`` (a noise ratio ρ that hardly varies leaves the slope undetermined: on the 25 fps /
    100 ms SITL profile it came out −10.7 and the tuning stopped); where the bound is active the intercepts are
    refitted with β at the bound (the box-constrained least squares).

    Delays with fewer than :data:`CAL_MIN_EPISODES` episodes keep ``base_table``'s shape, scaled by the ratio of
    the nearest calibrated delay; with none at all the table is ``base_table`` and β = 0."""
    base = np.asarray(base_table, float)
    ok = np.asarray(ok, bool) & np.isfinite(k_cr) & (np.asarray(k_cr) > 0)
    y = np.log(np.where(ok, k_cr, 1.0) / np.asarray(scale, float))
    n = np.asarray(delay, int)
    rho = np.nan_to_num(np.asarray(rho, float))
    use = [d for d in range(len(base)) if np.sum(ok & (n == d)) >= CAL_MIN_EPISODES]
    if not use:
        return base.copy(), 0.0
    def fit(sel):
        X = np.column_stack([(n[sel] == d).astype(float) for d in use] + [-rho[sel]])
        coef, *_ = np.linalg.lstsq(X, y[sel], rcond=None)
        beta = float(coef[-1])
        if abs(beta) > BETA_MAX:        # one bounded coefficient: the constrained optimum has it at the bound
            beta = float(np.clip(beta, -BETA_MAX, BETA_MAX))
            coef, *_ = np.linalg.lstsq(X[:, :-1], y[sel] + beta * rho[sel], rcond=None)
            coef = np.append(coef, beta)
        log_a = np.zeros(len(base))
        log_a[use] = coef[:-1]
        return log_a, beta

    sel = ok & np.isin(n, use)
    log_a, beta = fit(sel)
    r = y - (log_a[n] - beta * rho)
    mad = np.median(np.abs(r[sel] - np.median(r[sel]))) + 1e-12
    log_a, beta = fit(sel & (np.abs(r) <= 4.0 * 1.4826 * mad))
    near = np.array([min(use, key=lambda u: (abs(u - d), u)) for d in range(len(base))])   # per delay
    tab = np.where(np.isin(np.arange(len(base)), use), np.exp(log_a), base * np.exp(log_a[near]) / base[near])
    return tab, beta


def calibrate_stage(r: Runner, stages: Stages, name: str, theta) -> dict:
    """Calibrate method ``name``'s α(N) and β (``noise_bias_gain``) on the calibration episodes (the stream the
    paper's α regression uses), then re-validate: ``{"table", "beta", "val"}`` (cached)."""
    got = stages.get(f"calibrate_{name}")
    if got is None:
        ep = r.episodes("calibration", r.tc.calibration_episodes)
        m = r.hard_eval(theta, ep)
        factor = r.space.natural(theta).get("alpha_factor", 1.0) if r.space.alpha_model == "delay" else 1.0
        base = np.asarray(r.space.table, float) * factor if r.space.alpha_model == "delay" else None
        if base is None:                    # one α for every delay: a one-entry table at delay 0
            tab, beta = fit_delay_calibration(m["k_cr_est"], m["scale"], np.zeros_like(m["delay_steps"]),
                                              m["noise_ratio"], valid_estimates(m), [r.space.law_config(theta).alpha])
        else:
            tab, beta = fit_delay_calibration(m["k_cr_est"], m["scale"], m["delay_steps"], m["noise_ratio"],
                                              valid_estimates(m), base)
        got = {"table": [float(v) for v in tab], "beta": float(beta)}
        sp, th = calibrated_space(r.space, theta, got)
        got["val"] = float(r.objective_on(r.hard_eval(th, r.episodes("val", r.tc.val_episodes), space=sp))[0])
        stages.put(f"calibrate_{name}", got)
    return got
