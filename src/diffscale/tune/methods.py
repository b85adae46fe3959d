"""The methods that propose a law, each a cached stage of the run: the paper's defaults (:func:`paper_stage`),
gradient descent on the soft objective (:func:`gradient_stage`), random search and CMA-ES at the same budget."""
from __future__ import annotations

import dataclasses
import math
import time
from typing import Callable

import numpy as np

from ..montecarlo import PAPER_D_THR, fit_alpha
from .checkpoints import Stages
from .config import TuneConfig
from .runner import Runner


def paper_stage(r: Runner, stages: Stages) -> dict:
    """The paper's choices: D_thr = 1.5 (thrust) and α by the zero-intercept regression on a calibration
    batch from the same distribution with a different seed (as ``montecarlo.paper_law``), with the thesis'
    detector (no noise floor, mean |u|) whatever detector the run tunes."""
    got = stages.get("paper")
    if got is not None:
        return got
    law = dataclasses.replace(r.base, d_thr=PAPER_D_THR[r.sc.control], noise_floor_gain=0.0,   # the thesis: no floor
                              detector="mean_abs")
    m = r.evaluate_law(law, r.episodes("calibration", r.tc.calibration_episodes), env=r.paper_env)
    ok = m["estimated"].astype(bool) & ~m["crashed"].astype(bool)
    alpha, r2 = fit_alpha(m["k_cr_est"][ok], m["scale"][ok])
    if not np.isfinite(alpha) or alpha <= 0:
        raise RuntimeError(f"paper α calibration failed: {int(ok.sum())} of {len(ok)} episodes estimated")
    law = dataclasses.replace(law, alpha=alpha)
    factor = 1.0
    if r.space.alpha_model == "delay":   # the same regression for alpha_factor on α_0(N) λ
        tab = np.asarray(r.space.table)[np.asarray(m["delay_steps"], int)]
        factor, _ = fit_alpha(m["k_cr_est"][ok], (tab * m["scale"])[ok])
    res = {"law": law, "theta": r.space.theta0(law, factor), "alpha_fit": alpha, "r2_zero_intercept": r2,
           "alpha_factor_fit": factor}
    stages.put("paper", res)
    return res


def lr_schedule(tc: TuneConfig):
    """Adam's learning rate per iteration: linear warmup to ``lr``, cosine decay to ``lr/10`` at the last
    iteration (a run of no more iterations than the warmup is all warmup: optax needs decay_steps > warmup)."""
    import optax
    warm = max(tc.warmup_iterations, 1)
    return optax.warmup_cosine_decay_schedule(0.25 * tc.lr, tc.lr, warm, max(tc.iterations, warm + 1), tc.lr * 0.1)


def gradient_stage(r: Runner, stages: Stages, theta0, *, progress=True, stop_after: int | None = None,
                   log: Callable[[str], None] = print, key: str = "gradient", tc: TuneConfig | None = None,
                   episode_start: int = 0) -> dict:
    """Adam (warmup + cosine decay, global-norm clipping) on the soft objective; temperature annealed
    geometrically; hard validation every ``val_every`` iterations with early stopping; checkpoint every
    ``checkpoint_every`` iterations (``stop_after`` simulates an interruption, for tests). ``key`` names the
    stage (``key``, ``key_ckpt``); ``tc`` overrides the schedule (iterations, lr ...) of ``r.tc``;
    ``episode_start`` offsets the training episode stream."""
    import jax
    import jax.numpy as jnp
    import optax
    tc = tc or r.tc
    done = stages.get(key)
    if done is not None:
        return done
    sched = lr_schedule(tc)
    opt = optax.chain(optax.clip_by_global_norm(tc.clip_norm), optax.adam(sched))
    lo, hi = jnp.asarray(r.space.lo, jnp.float32), jnp.asarray(r.space.hi, jnp.float32)
    ck = stages.get(f"{key}_ckpt")
    if ck is None:
        theta = jnp.asarray(theta0, jnp.float32)
        st = {"it": 0, "theta": np.asarray(theta), "opt": jax.tree.map(np.asarray, opt.init(theta)),
              "history": [], "candidates": [], "best_val": math.inf, "bad_checks": 0, "stopped": False,
              "wall_s": 0.0}
    else:
        st = ck
    theta = jnp.asarray(st["theta"])
    opt_state = jax.tree.map(jnp.asarray, st["opt"])
    gfn = r.grad_fn()
    val_ep = r.episodes("val", tc.val_episodes)
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=tc.iterations, initial=st["it"], desc=key.replace("_", " "), unit="it", dynamic_ncols=True)
    ratio = tc.temp_end / tc.temp_start

    def validate(th, it):
        m = r.hard_eval(np.asarray(th), val_ep)
        j, parts = r.objective_on(m)
        st["candidates"].append({"it": it, "theta": np.asarray(th, float), "val": j, "parts": parts})
        if j < st["best_val"] - 1e-9:
            st["best_val"], st["bad_checks"] = j, 0
        else:
            st["bad_checks"] += 1
        return j

    if st["it"] == 0 and not st["candidates"]:
        validate(theta, 0)
    while st["it"] < tc.iterations and not st["stopped"]:
        it = st["it"]
        t0 = time.perf_counter()
        temp = tc.temp_start * ratio ** (it / max(tc.iterations - 1, 1))
        ep = r.episodes("train", tc.episodes, start=episode_start + it * tc.episodes)
        (loss, aux), g = gfn(theta, ep, jnp.float32(temp))
        if not bool(jnp.all(jnp.isfinite(g))):
            log(f"iteration {it}: non-finite gradient {np.asarray(g)}; step skipped")
            g = jnp.zeros_like(g)
        upd, opt_state = opt.update(g, opt_state, theta)
        theta = jnp.clip(optax.apply_updates(theta, upd), lo, hi)
        r.rollout_episodes["train"] += tc.episodes
        st["it"] = it + 1
        val = None
        if st["it"] % tc.val_every == 0 or st["it"] == tc.iterations:
            val = validate(theta, st["it"])
            if st["bad_checks"] >= tc.patience:
                st["stopped"] = True
        st["wall_s"] += time.perf_counter() - t0
        row = {"iteration": st["it"], "loss_soft": float(loss), "err_soft": float(aux["err"]),
               "fail_soft": float(aux["fail"]), "temperature": temp, "lr": float(sched(it)),
               "grad_norm": float(jnp.linalg.norm(g)), "val_hard": val if val is not None else float("nan"),
               "episodes_seen": st["it"] * tc.episodes, "wall_s": st["wall_s"]}
        row.update({f"theta_{n}": float(v) for n, v in zip(r.space.labels, np.asarray(theta))})
        row.update({n: v for n, v in r.space.natural(np.asarray(theta)).items()})
        st["history"].append(row)
        st["theta"], st["opt"] = np.asarray(theta), jax.tree.map(np.asarray, opt_state)
        if bar is not None:
            bar.update(1)
            bar.set_postfix(loss=f"{float(loss):.4f}", T=f"{temp:.3f}",
                            val=("-" if val is None else f"{val:.4f}"))
        if st["it"] % tc.checkpoint_every == 0 or st["stopped"] or st["it"] == tc.iterations:
            stages.put(f"{key}_ckpt", st)
        if stop_after is not None and st["it"] >= stop_after:
            stages.put(f"{key}_ckpt", st)
            if bar is not None:
                bar.close()
            raise KeyboardInterrupt(f"stopped after iteration {st['it']} (stop_after)")
    if bar is not None:
        bar.close()
    best = min(st["candidates"], key=lambda c: c["val"])
    res = {"theta": best["theta"], "val": best["val"], "history": st["history"], "candidates": st["candidates"],
           "budget_episodes": st["it"] * tc.episodes, "stopped_early": st["stopped"], "wall_s": st["wall_s"]}
    stages.put(key, res)
    return res


def _select_by_val(r: Runner, thetas) -> tuple[np.ndarray, float, list]:
    val_ep = r.episodes("val", r.tc.val_episodes)
    vals = [r.objective_on(r.hard_eval(t, val_ep))[0] for t in thetas]
    i = int(np.argmin(vals))
    return np.asarray(thetas[i], float), float(vals[i]), vals


def random_stage(r: Runner, stages: Stages, theta0, budget: int, n_select: int = 3) -> dict:
    """Random search: θ uniform in ``θ0 ± rs_box`` (∩ bounds), each on ``baseline_episodes`` fresh training
    episodes (common per block), the best ``n_select`` by training objective go to validation."""
    got = stages.get("random")
    if got is not None:
        return got
    tc = r.tc
    per = tc.baseline_episodes
    block = max(tc.cma_popsize, 1)
    n_cand = max((budget // per) // block * block, block)       # whole blocks: one compiled shape
    rng = np.random.default_rng(r.seeds["baseline"])
    lo = np.maximum(theta0 - tc.rs_box, r.space.lo)
    hi = np.minimum(theta0 + tc.rs_box, r.space.hi)
    thetas = [np.asarray(theta0, float)] + [rng.uniform(lo, hi) for _ in range(n_cand - 1)]
    ck = stages.get("random_ckpt") or {"train": []}
    while len(ck["train"]) < n_cand:
        b0 = len(ck["train"])
        blk = thetas[b0:b0 + block]
        ep = r.episodes("baseline", per, start=10_000_000 + b0 * per)
        ck["train"] += r.hard_eval_many(blk, ep, env=r.train_env_hard)
        stages.put("random_ckpt", ck)
    order = np.argsort(ck["train"])[:n_select]
    theta, val, vals = _select_by_val(r, [thetas[i] for i in order])
    res = {"theta": theta, "val": val, "val_candidates": vals, "train": ck["train"], "thetas": thetas,
           "budget_episodes": n_cand * per}
    stages.put("random", res)
    return res


def cma_generations(tc: TuneConfig, budget: int) -> int:
    """Generations of CMA-ES at ``budget`` episodes (at least one)."""
    return max(budget // (tc.baseline_episodes * tc.cma_popsize), 1)


def cma_stage(r: Runner, stages: Stages, theta0, budget: int, key: str = "cma", also: dict | None = None) -> dict:
    """CMA-ES (``cma`` package) on the hard training objective: each generation's population shares
    ``baseline_episodes`` fresh episodes; candidates = best-ever and the final mean, picked on validation.

    ``also`` = {stage key: budget}: the same search stopped at a smaller budget is a prefix of this one (same seed,
    start and episodes), so its result is taken from this run's trajectory when it passes that generation instead
    of being searched again (the combined method's CMA-ES half, ``cma_half``)."""
    import cma
    got = stages.get(key)
    if got is not None:
        return got
    tc = r.tc
    per, pop = tc.baseline_episodes, tc.cma_popsize
    gens = cma_generations(tc, budget)
    prefixes = {k: g for k, g in ((k, cma_generations(tc, b)) for k, b in (also or {}).items())
                if g <= gens and stages.get(k) is None}
    ck = stages.get(f"{key}_ckpt")
    if ck is None:
        es = cma.CMAEvolutionStrategy(np.asarray(theta0, float).tolist(), tc.cma_sigma,
                                      {"popsize": pop, "seed": int(r.seeds["baseline"] % (2 ** 31 - 1)) + 1,
                                       "bounds": [r.space.lo.tolist(), r.space.hi.tolist()], "verbose": -9})
        ck = {"gen": 0, "es": es, "best": (math.inf, np.asarray(theta0, float)), "trace": []}
    es = ck["es"]

    def finish(k, g):            # the search's result after g generations, as a stage of its own
        theta, val, vals = _select_by_val(r, cma_candidates(ck["best"][1], es.mean, r.space))
        res = {"theta": theta, "val": val, "val_candidates": vals, "trace": list(ck["trace"]),
               "budget_episodes": g * per * pop}
        stages.put(k, res)
        return res

    for k, g in prefixes.items():
        if ck["gen"] == g:       # a checkpoint taken at that generation (or zero generations: never)
            finish(k, g)
    while ck["gen"] < gens:
        X = es.ask()
        ep = r.episodes("baseline", per, start=20_000_000 + ck["gen"] * per)
        f = r.hard_eval_many(X, ep, env=r.train_env_hard)
        es.tell(X, f)
        i = int(np.argmin(f))
        if f[i] < ck["best"][0]:
            ck["best"] = (float(f[i]), np.asarray(X[i], float))
        ck["trace"].append({"gen": ck["gen"] + 1, "best_f": float(min(f)), "mean_f": float(np.mean(f)),
                            "mean": np.asarray(es.mean, float).tolist()})
        ck["gen"] += 1
        for k, g in prefixes.items():
            if ck["gen"] == g:       # prefixes holds only stages not stored yet, and gen passes g once
                finish(k, g)
        stages.put(f"{key}_ckpt", ck)
    return finish(key, gens)


def cma_candidates(best, mean, space) -> list:
    """CMA-ES's candidates for validation: the best sample and the distribution's mean, clipped to the search box.
    The samples lie in the box (``cma``'s bound transform maps them into it), the mean does not have to: unclipped,
    a mean beyond k0's bound (the scenario's smallest K_cr) was validated and shipped, a law whose start the box
    exists to forbid."""
    return [np.asarray(best, float), np.clip(np.asarray(mean, float), space.lo, space.hi)]


#: the combined method's offset into the training stream (its gradient half sees episodes no other method saw)
CMA_GRADIENT_EPISODE_START = 50_000_000


def cma_gradient_stage(r: Runner, stages: Stages, theta0, budget: int, *, progress=True,
                       log: Callable[[str], None] = print) -> dict:
    """CMA-ES, then gradient refinement from its law, at the same total budget as every other method: CMA-ES on
    half of it (``cma_half``), then the gradient's schedule over half its iterations from CMA-ES's pick
    (``cma_gradient``), the starting law validated as the refinement's iteration 0, so the pick on validation is
    never worse than CMA-ES's half. CMA-ES jumps over the objective's scale (its σ reaches a D_thr the gradient is
    still climbing towards when its schedule ends); the gradient then refines locally, where the surrogate's
    slope is informative."""
    got = stages.get("cma_gradient")
    if got is not None:
        return got
    tc = r.tc
    half = cma_stage(r, stages, theta0, max(budget // 2, 1), key="cma_half")
    tc2 = dataclasses.replace(tc, iterations=max(tc.iterations // 2, 1))   # lr_schedule copes with warmup ≥ iterations
    grad = gradient_stage(r, stages, half["theta"], progress=progress, log=log, key="cma_gradient_refine", tc=tc2,
                          episode_start=CMA_GRADIENT_EPISODE_START)
    res = dict(grad, budget_episodes=int(half["budget_episodes"]) + int(grad["budget_episodes"]),
               cma_half={k: half[k] for k in ("theta", "val", "budget_episodes")})
    stages.put("cma_gradient", res)
    return res
