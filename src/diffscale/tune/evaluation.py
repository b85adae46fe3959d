"""Hard-law evaluations on held-out episodes: every method on the shared test episodes (:func:`test_stage`),
constant α against the delay model on a wide-delay distribution (:func:`alpha_model_stage`)."""
from __future__ import annotations

import dataclasses

import numpy as np

from ..config import LawConfig
from ..montecarlo import fit_alpha
from .checkpoints import Stages
from .runner import Runner
from .space import Space, alpha_table


def test_stage(r: Runner, stages: Stages, name: str, theta, space: Space | None = None) -> dict:
    """Hard-law metrics of θ on the shared test episodes (cached per method)."""
    got = stages.get(f"test_{name}")
    if got is not None:
        return got
    ep = r.episodes("test", r.tc.test_episodes)
    m = r.hard_eval(theta, ep, space=space)
    stages.put(f"test_{name}", m)
    return m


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
    sc = dataclasses.replace(r.sc, delay_steps=tuple(tc.compare_delay_steps))
    env = rollout.materialize(rollout.make_env(sc, r.base, duration_s=tc.eval_duration_s))
    const = Space(base=law, names=("d_thr",), alpha_model="constant", table=())
    cal = r.episodes("calibration", tc.compare_episodes, start=5_000_000, scenario=sc)
    m = r.hard_eval(const.theta0(law), cal, env=env, space=const)
    ok = m["estimated"].astype(bool) & ~m["crashed"].astype(bool)
    alpha, r2 = fit_alpha(m["k_cr_est"][ok], m["scale"][ok])
    tab = alpha_table(sc, int(sc.delay_steps[1]))
    factor, r2c = fit_alpha(m["k_cr_est"][ok], (tab[np.asarray(m["delay_steps"], int)] * m["scale"])[ok])
    test = r.episodes("test", tc.compare_episodes, start=5_000_000, scenario=sc)
    out = {"delay_steps": list(sc.delay_steps), "alpha_const": alpha, "r2_const": r2, "alpha_factor": factor,
           "r2_delay": r2c, "table": tab.tolist()}
    law_c = dataclasses.replace(law, alpha=alpha)
    sp_c = Space(base=law_c, names=("d_thr",), alpha_model="constant", table=())
    out["constant"] = r.hard_eval(sp_c.theta0(law_c), test, env=env, space=sp_c)
    sp_d = Space(base=law, names=("alpha",), alpha_model="delay", table=tuple(tab.tolist()))
    out["delay"] = r.hard_eval(np.log([factor]), test, env=env, space=sp_d)
    stages.put("alpha_models", out)
    return out
