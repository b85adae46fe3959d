"""Calibration after a search: per-delay α(N) and the noise slope β fitted on the calibration episodes
(:func:`fit_delay_calibration`, :func:`calibrate_stage`)."""
from __future__ import annotations

import dataclasses
from typing import NamedTuple

import numpy as np

from ..montecarlo import valid_estimates
from .checkpoints import Stages
from .runner import Runner
from .space import calibrated_space

CALIBRATED_NOTE = ("alpha(N) calibrated per delay N (control ticks) after the tuning: log(K_cr / lambda) = log alpha(N) - "
                   "(noise_bias_gain + noise_bias_alpha_gain * ln alpha(N)) * rho - (noise_bias_quad + noise_bias_quad_alpha_gain "
                   "* ln alpha(N)) * rho^2, least "
                   "squares on the calibration episodes (diffscale.tune.calibrate_stage); delays without calibration "
                   "episodes follow the fixed-gain shape; alpha_factor is the tuned multiplier before calibration")
CAL_MIN_EPISODES = 8      # a delay needs this many estimated calibration episodes for its own α(N)
RHO_SPREAD_MIN = 0.05     # ρ's p90 − p10 below this: no noise term is identifiable (they stay 0)
NOISE_BIAS_MAX = 10.0     # |coefficient| beyond this (LawConfig's range): the fit drops its last noise term


class NoiseBias(NamedTuple):
    """The noise correction's coefficients (``LawConfig`` names): λ̂ = K_cr/α · exp((β + β_α ln α) ρ + β₂ ρ²)."""
    noise_bias_gain: float = 0.0
    noise_bias_alpha_gain: float = 0.0
    noise_bias_quad: float = 0.0
    noise_bias_quad_alpha_gain: float = 0.0
    noise_ratio_max: float = 0.0      # the largest ρ of the fitted episodes: the law clamps ρ there (0: no terms)


def fit_delay_calibration(k_cr, scale, delay, rho, ok, base_table, *, quad_alpha: bool = False
                          ) -> tuple[np.ndarray, NoiseBias]:
    """``(α(N) table, NoiseBias)`` from ``log(K_cr / λ) = log α(N) − (β + β_α ln α_0(N)) ρ − (β₂ + β₂α ln α_0(N)) ρ²``
    (β₂α only with ``quad_alpha``; per-delay
    intercepts; the slope's change with the delay is carried by ``ln α``, which the flight runtime knows for
    its own delay), least squares over the estimated episodes ``ok``, refitted once without the residuals
    beyond 4 MADs. Measured on the envelope (5-fold cross-validation on 1024 calibration episodes of the
    shipped law): p90 |error| 10.4 % with one slope, 8.8 % with this model; without it the noise bias has
    opposite signs at short and long delays (−28 % at 2 ticks, +8 % at 8 ticks for the noisiest third).

    β_α is fitted only with ≥ 2 calibrated delays, β₂ only with ≥ 3 × the coefficients in episodes, and no noise
    term at all where ρ's spread (p90 − p10 over the episodes) is below :data:`RHO_SPREAD_MIN`: there the terms are
    not identifiable (a SITL profile's VO noise gives ρ ~ 1e-3 on every episode, and one slope fitted -29). A
    coefficient beyond :data:`NOISE_BIAS_MAX` (``LawConfig``'s range) drops the last term (β₂, then β_α, then β)
    and refits. ``ln α`` in the slope is the law's own α(N), i.e. the fitted intercepts: the fit starts from
    ``base_table`` and is repeated with the fitted table (three fits; the first one's residuals make the 4-MAD cut).

    ``quad_alpha``: the ρ² coefficient changes with ``ln α`` as the slope does (``β₂ + β₂α ln α``, fitted with β₂,
    dropped first when a coefficient is too large); measured with the noise tail (``TuneConfig.calibration_tail_episodes``) in docs/detector/README.md.

    Delays with fewer than :data:`CAL_MIN_EPISODES` episodes keep ``base_table``'s shape, scaled by the ratio of
    the nearest calibrated delay; with none at all the table is ``base_table`` and every coefficient 0."""
    base = np.asarray(base_table, float)
    ok = np.asarray(ok, bool) & np.isfinite(k_cr) & (np.asarray(k_cr) > 0)
    y = np.log(np.where(ok, k_cr, 1.0) / np.asarray(scale, float))
    n = np.asarray(delay, int)
    rho = np.nan_to_num(np.asarray(rho, float))
    use = [d for d in range(len(base)) if np.sum(ok & (n == d)) >= CAL_MIN_EPISODES]
    if not use:
        return base.copy(), NoiseBias()
    sel = ok & np.isin(n, use)
    terms = []
    if np.subtract(*np.quantile(rho[sel], [0.9, 0.1])) >= RHO_SPREAD_MIN:
        terms = ["slope"] + (["alpha"] if len(use) >= 2 else []) \
            + (["quad"] if int(sel.sum()) >= 3 * (len(use) + 3) else [])
        if quad_alpha and "quad" in terms and "alpha" in terms and int(sel.sum()) >= 3 * (len(use) + 4):
            terms.append("quad_alpha")
    near = np.array([min(use, key=lambda u: (abs(u - d), u)) for d in range(len(base))])   # per delay

    def table(log_a):
        return np.where(np.isin(np.arange(len(base)), use), np.exp(log_a), base * np.exp(log_a[near]) / base[near])

    def fit(mask, terms, ln_a):
        cols = {"slope": -rho, "alpha": -rho * ln_a[n], "quad": -rho ** 2, "quad_alpha": -rho ** 2 * ln_a[n]}
        X = np.column_stack([(n[mask] == d).astype(float) for d in use] + [cols[t][mask] for t in terms])
        coef, *_ = np.linalg.lstsq(X, y[mask], rcond=None)
        log_a = np.zeros(len(base))
        log_a[use] = coef[:len(use)]
        c = dict(zip(terms, (float(v) for v in coef[len(use):])))
        return log_a, NoiseBias(c.get("slope", 0.0), c.get("alpha", 0.0), c.get("quad", 0.0), c.get("quad_alpha", 0.0))

    def predict(log_a, nb, ln_a):
        return log_a[n] - (nb.noise_bias_gain + nb.noise_bias_alpha_gain * ln_a[n]) * rho \
            - (nb.noise_bias_quad + nb.noise_bias_quad_alpha_gain * ln_a[n]) * rho ** 2

    while True:
        ln_a, keep = np.log(np.maximum(base, 1e-12)), sel
        for it in range(3):     # ln α in the slope is the law's own α(N): the fit's intercepts, so iterate
            log_a, nb = fit(keep, terms, ln_a)
            tab = table(log_a)
            if it == 0:         # one outlier cut on the first fit's residuals
                r = y - predict(log_a, nb, ln_a)
                mad = np.median(np.abs(r[sel] - np.median(r[sel]))) + 1e-12
                keep = sel & (np.abs(r) <= 4.0 * 1.4826 * mad)
            ln_a = np.log(np.maximum(tab, 1e-12))
        if not terms or max(abs(v) for v in nb) <= NOISE_BIAS_MAX:
            break
        terms = terms[:-1]
    if terms:       # beyond the fitted ρ range the correction is an extrapolation: the law holds ρ at its edge
        nb = nb._replace(noise_ratio_max=float(np.max(rho[keep])))
    return tab, nb


def noise_tail(scenario):
    """The scenario with its VO noise at the top of its range (``vo_noise_factor`` = its upper end): where the noise
    correction is largest and the envelope's log-uniform draw puts fewest calibration episodes."""
    hi = float(scenario.vo_noise_factor[1])
    return dataclasses.replace(scenario, vo_noise_factor=(hi, hi))


def calibrate_stage(r: Runner, stages: Stages, name: str, theta) -> dict:
    """Calibrate method ``name``'s α(N) and noise correction (:class:`NoiseBias`) on the calibration episodes (the
    stream the paper's α regression uses), then re-validate: ``{"table", "noise_bias", "val"}`` (cached; checkpoints
    from before the correction's two later terms hold ``"beta"`` instead, which :func:`calibrated_space` reads)."""
    got = stages.get(f"calibrate_{name}")
    if got is None:
        m = r.hard_eval(theta, r.episodes("calibration", r.tc.calibration_episodes))
        if r.tc.calibration_tail_episodes:
            tail = r.hard_eval(theta, r.episodes("calibration_tail", r.tc.calibration_tail_episodes,
                                                 scenario=noise_tail(r.sc)))
            m = {k: np.concatenate([m[k], tail[k]]) for k in m}
        factor = r.space.natural(theta).get("alpha_factor", 1.0) if r.space.alpha_model == "delay" else 1.0
        base = np.asarray(r.space.table, float) * factor if r.space.alpha_model == "delay" else None
        if base is None:                    # one α for every delay: a one-entry table at delay 0
            tab, nb = fit_delay_calibration(m["k_cr_est"], m["scale"], np.zeros_like(m["delay_steps"]),
                                            m["noise_ratio"], valid_estimates(m), [r.space.law_config(theta).alpha],
                                            quad_alpha=r.tc.calibration_quad_alpha)
        else:
            tab, nb = fit_delay_calibration(m["k_cr_est"], m["scale"], m["delay_steps"], m["noise_ratio"],
                                            valid_estimates(m), base, quad_alpha=r.tc.calibration_quad_alpha)
        got = {"table": [float(v) for v in tab], "noise_bias": nb._asdict()}
        sp, th = calibrated_space(r.space, theta, got)
        got["val"] = float(r.objective_on(r.hard_eval(th, r.episodes("val", r.tc.val_episodes), space=sp))[0])
        stages.put(f"calibrate_{name}", got)
    return got
