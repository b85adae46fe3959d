"""Hard-law evaluations on held-out episodes: every method on the shared test episodes (:func:`test_stage`),
constant α against the delay model on a wide-delay distribution (:func:`alpha_model_stage`)."""
from __future__ import annotations

import dataclasses
from typing import Callable

import numpy as np

from ..config import LawConfig
from ..montecarlo import fit_alpha
from ..scenarios import max_delay_steps
from .checkpoints import Stages
from .runner import Runner, compare_scenario
from .space import Space, alpha_table


def test_stage(r: Runner, stages: Stages, name: str, theta, space: Space | None = None, *, env=None) -> dict:
    """Hard-law metrics of θ on the shared test episodes (cached per method); ``env``: the evaluation environment
    unless given (``r.paper_env`` for the paper's detector)."""
    return _cached_test(r, stages, name, lambda ep: r.hard_eval(theta, ep, space=space, env=env))


def test_law_stage(r: Runner, stages: Stages, name: str, law: LawConfig) -> dict:
    """Hard-law metrics of one fixed law (the paper's defaults, with the thesis' detector: ``r.paper_env``) on the
    shared test episodes (cached)."""
    return _cached_test(r, stages, name, lambda ep: r.evaluate_law(law, ep, env=r.paper_env))


def _cached_test(r: Runner, stages: Stages, name: str, evaluate: Callable[[object], dict]) -> dict:
    got = stages.get(f"test_{name}")
    if got is None:
        got = evaluate(r.episodes("test", r.tc.test_episodes))
        stages.put(f"test_{name}", got)
    return got


def alpha_model_stage(r: Runner, stages: Stages, law: LawConfig) -> dict:
    """Constant α vs delay-aware α(N) = alpha_factor α_0(N) on a wide-delay distribution, each calibrated by
    the paper's zero-intercept regression on a calibration batch, evaluated on held-out episodes."""
    from .. import rollout
    got = stages.get("alpha_models")
    if got is not None:
        if "c" in got:                    # a checkpoint from before the alpha_factor name
            got["alpha_factor"] = got.pop("c")
        return got
    tc = r.tc
    sc = compare_scenario(r.sc, tc)
    # the evaluation environment when its delay line holds these delays (Runner makes it so): the scenario enters
    # the rollout only through the delay line's length, the episodes are drawn from ``sc`` below
    env = r.eval_env if r.eval_env.max_delay >= max_delay_steps(sc) else \
        rollout.materialize(rollout.make_env(sc, r.base, duration_s=tc.eval_duration_s))
    cal = r.episodes("calibration", tc.compare_episodes, start=5_000_000, scenario=sc)
    m = r.evaluate_law(law, cal, env=env)
    ok = m["estimated"].astype(bool) & ~m["crashed"].astype(bool)
    alpha, r2 = fit_alpha(m["k_cr_est"][ok], m["scale"][ok])
    tab = alpha_table(sc, int(sc.delay_steps[1]))
    factor, r2c = fit_alpha(m["k_cr_est"][ok], (tab[np.asarray(m["delay_steps"], int)] * m["scale"])[ok])
    test = r.episodes("test", tc.compare_episodes, start=5_000_000, scenario=sc)
    out = {"delay_steps": list(sc.delay_steps), "alpha_const": alpha, "r2_const": r2, "alpha_factor": factor,
           "r2_delay": r2c, "table": tab.tolist()}
    out["constant"] = r.evaluate_law(dataclasses.replace(law, alpha=alpha), test, env=env)
    out["delay"] = r.evaluate_law(law, test, env=env, alpha_by_delay=factor * tab)
    stages.put("alpha_models", out)
    return out
