"""What a finished run reports: per-method summaries (:func:`method_summary`, :func:`band_summary`), the
method it ships (:func:`select_method`) and the ``tuned_params.json`` document (:func:`make_tuned_params`)."""
from __future__ import annotations

import math

import numpy as np

from ..config import LawConfig, ScenarioConfig
from ..params import AlphaModel, TunedParams
from .calibration import CALIBRATED_NOTE
from .config import BASELINES
from .runner import Runner
from .space import Space


def make_tuned_params(scenario: ScenarioConfig, space: Space, theta, metrics: dict, prov: dict, *,
                      method: str, objective: str | None = None) -> TunedParams:
    """The ``tuned_params.json`` document of θ (:class:`diffscale.params.TunedParams`; written by
    :func:`diffscale.params.write_tuned`): the law (``alpha`` = α at ``space.n_nominal``), the α model
    (delay: ``alpha_factor`` and the tables; constant: one α), the camera it was tuned for (frame rate,
    latency = nominal delay / rate), the resolved scenario, held-out metrics and provenance."""
    if space.alpha_model == "delay" and space.calibrated:
        factor = space.natural(theta).get("alpha_factor", 1.0)
        am = AlphaModel(mode="delay", alpha_factor=float(factor),
                        alpha_by_delay_steps=tuple(float(factor) * a for a in space.table),
                        nominal_delay_steps=int(space.n_nominal), note=CALIBRATED_NOTE)
    elif space.alpha_model == "delay":
        factor = space.natural(theta).get("alpha_factor", 1.0)
        am = AlphaModel.delay(factor, space.table, space.n_nominal)
    else:
        am = AlphaModel(mode="constant", nominal_delay_steps=space.n_nominal)
    return law_tuned_params(scenario, space.law_config(theta), am, metrics, prov, method=method, objective=objective)


def law_tuned_params(scenario: ScenarioConfig, law: LawConfig, alpha_model: AlphaModel, metrics: dict, prov: dict,
                     *, method: str, objective: str | None = None) -> TunedParams:
    """The ``tuned_params.json`` document of one law and α model (:func:`make_tuned_params` without a search
    space: the paper's defaults); the camera latency is ``alpha_model.nominal_delay_steps`` ticks."""
    return TunedParams(law=law, control=scenario.control, rate_hz=scenario.rate_hz, vehicle=scenario.vehicle,
                       metrics=metrics, provenance={k: prov[k] for k in ("git_rev", "config_hash", "created")},
                       camera={"rate_hz": scenario.frame_rate_hz,
                               "latency_s": alpha_model.nominal_delay_steps / scenario.rate_hz},
                       alpha_model=alpha_model, scenario=scenario.to_dict(), method=method, objective=objective)


def band_summary(scenario: ScenarioConfig, m: dict, *, seed: int = 0) -> dict:
    """Test errors per scene-distance band (4 equal bands over the scenario's range) and per VO-noise band
    (quantiles of the episodes' σ), each with the signed median and a bootstrap interval (:func:`report.bands`)."""
    from ..report import band_edges, bands, noise_band_edges
    m = {k: np.asarray(v) for k, v in m.items()}
    return {"distance_bands": bands(m, "scene_distance_m", band_edges(scenario, m), ci=True, seed=seed),
            "noise_bands": bands(m, "vel_sigma_mps", noise_band_edges(m), ci=True, seed=seed)}


def method_summary(r: Runner, m: dict) -> dict:
    from ..montecarlo import summarize
    s = summarize(m)
    j, parts = r.objective_on(m)
    s.update({"objective": j, "objective_parts": parts})
    return s


SHIP_RULES = ("best_validation", "gradient")


#: the tuned methods, the gradient first (the others are its baselines at the same budget)
#: the methods that tune a law (the paper row is a fixed law): the gradient, then every searching baseline
TUNED_METHODS = ("gradient",) + tuple(b for b in BASELINES if b != "paper")


def select_method(res: dict, rule: str = "best_validation") -> tuple:
    """Which tuned law ``tuned_params.json`` ships: ``(method, {method: validation objective})``.

    ``best_validation``: the lowest validation objective among the gradient, the random search, CMA-ES, CMA-ES → gradient
    and CMA-ES with the covariance detector (same budget, same validation episodes; ties go to the gradient); the test
    episodes play no part.
    The gradient cannot see failures (the hard completion flag has no gradient), and on a profile where
    late estimates are failures it can drift into a law that times out (SITL profile with k_up_weight 0:
    12.6 % test failures while the random search found none). ``gradient``: always the gradient.
    """
    if rule not in SHIP_RULES:
        raise ValueError(f"ship = {rule!r}: expected one of {SHIP_RULES}")
    vals = {k: float(res[k]["val"]) for k in TUNED_METHODS if k in res}
    if rule == "gradient":
        return "gradient", vals
    finite = {k: v for k, v in vals.items() if math.isfinite(v)}
    best = min(finite, key=lambda k: (finite[k], k != "gradient")) if finite else "gradient"
    return best, vals


def _alpha_cmp_summary(a: dict) -> dict:
    from ..montecarlo import summarize
    return {"delay_steps": a["delay_steps"], "alpha_const": a["alpha_const"], "r2_const": a["r2_const"],
            "alpha_factor": a["alpha_factor"], "r2_delay": a["r2_delay"],
            "constant": summarize(a["constant"]), "delay": summarize(a["delay"])}
