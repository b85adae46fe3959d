"""One tuning run's simulation: scenario, environments, cached episode sets, hard-law evaluations and the
jitted gradient of the soft objective (:class:`Runner`)."""
from __future__ import annotations

import dataclasses
import functools

import numpy as np

from .. import law as L
from ..config import LawConfig, ScenarioConfig
from ..scenarios import max_delay_steps
from .config import TuneConfig, seeds
from .objectives import hard_objective, soft_objective_fn
from .space import make_space


def compare_scenario(scenario: ScenarioConfig, tc: TuneConfig) -> ScenarioConfig:
    """The wide-delay distribution of the α-model comparison (:func:`~diffscale.tune.evaluation.alpha_model_stage`):
    the scenario with ``tc.compare_delay_steps``."""
    return dataclasses.replace(scenario, delay_steps=tuple(tc.compare_delay_steps))


class Runner:
    """Holds the scenario, environments and cached episode sets of one tuning run."""

    def __init__(self, scenario: ScenarioConfig, base: LawConfig, tc: TuneConfig, *, submit=None):
        """``submit`` (an executor's): compile the run's programs ahead, beside the work of the main thread
        (:meth:`compile_ahead`; the evaluation program's beside the α_0(N) table's probes of :func:`make_space`)."""
        from .. import rollout
        from ..surrogate import SurrogateLaw
        self.sc, self.base, self.tc = scenario, base, tc
        self.seeds = seeds(tc.seed)
        # the delay line also holds the wide-delay comparison's delays (alpha_model_stage runs on this environment:
        # one compiled program less, the same results)
        self.eval_env = rollout.materialize(rollout.make_env(scenario, base, duration_s=tc.eval_duration_s,
                                                             delay_line=max_delay_steps(compare_scenario(scenario, tc))
                                                             if tc.compare_alpha_models else 0))
        train_law = dataclasses.replace(base, timeout_s=tc.train_duration_s)
        self.train_law = train_law
        self.train_env_hard = rollout.materialize(rollout.make_env(scenario, train_law,
                                                                   duration_s=tc.train_duration_s))
        self.train_env_soft = rollout.materialize(rollout.make_env(
            scenario, train_law, duration_s=tc.train_duration_s,
            law_impl=SurrogateLaw(tc.surrogate_mode, tc.temp_start)))
        self._eps = {}
        self.rollout_episodes = {"train": 0, "eval": 0}   # bookkeeping for episodes/s
        if submit is not None:
            self._eval_ahead(submit, paper=True)
        self.space = make_space(scenario, base, tc)
        if submit is not None:
            self.compile_ahead(submit)

    # ------------------------------------------------------------------ compiles ahead
    def compile_ahead(self, submit, *, paper: bool = True, grad: bool = True, train: bool = True) -> None:
        """Start compiling, through ``submit`` (a thread pool's), the programs of this run's stages in the order they
        first need them: the hard-law evaluation (the paper's detector first, with ``paper``), the gradient, the
        hard-law training batch of random search / CMA-ES (when the run has them). Each call waits for its own compile instead of starting it
        (:func:`diffscale.rollout.wait_ahead`): on a GPU the compiles run while the device works (the gradient phase
        alone is minutes at gpu_x10); the executables, and so the results, are the same."""
        from .. import rollout
        self._eval_ahead(submit, paper=paper)
        if grad:
            fn, (th, ep, temp) = self._grad(), self._grad_structs()
            rollout.start_ahead(self._grad_key(), submit, lambda: fn.lower(th, ep, temp).compile())
        if train and set(self.tc.baselines) & {"random", "cma", "cma_gradient", "cma_covariance"}:
            rollout.compile_ahead(self.train_env_hard, self.tc.cma_popsize * self.tc.baseline_episodes, submit)

    def _eval_ahead(self, submit, *, paper: bool) -> None:
        from .. import rollout
        tc = self.tc
        sizes = [tc.calibration_episodes, tc.val_episodes, tc.test_episodes]
        sizes += [tc.compare_episodes] if tc.compare_alpha_models else []
        sizes += [tc.calibration_tail_episodes] if tc.calibration_tail_episodes else []
        envs = ([self.paper_env] if paper and self.paper_env is not self.eval_env else []) + [self.eval_env]
        for env in envs:
            for n in sizes:
                rollout.compile_ahead(env, n, submit, chunk_size=tc.eval_chunk)

    @functools.cached_property
    def paper_env(self):
        """The evaluation environment with the thesis' detector (mean |u|, eq. 25) for the paper's row: the
        evaluation environment itself unless the run tunes another detector (``--detector rms``), which is part
        of the environment's static structure, not of the per-episode law parameters."""
        from .. import rollout
        if self.base.detector == "mean_abs":
            return self.eval_env
        law = dataclasses.replace(self.base, detector="mean_abs", timeout_s=self.eval_env.law_cfg.timeout_s)
        return rollout.materialize(rollout.make_env(self.sc, law, duration_s=self.tc.eval_duration_s))

    def with_detector(self, detector: str) -> "Runner":
        """The same run (scenario, seeds, episodes, budget) with another detector, which is environment structure
        (LawStatic), so it gets its own environments; the noise floor κ is neither used nor tuned there."""
        base = dataclasses.replace(self.base, detector=detector, noise_floor_gain=0.0)
        tc = dataclasses.replace(self.tc, tuned=tuple(n for n in self.tc.tuned if n != "noise_floor_gain"))
        return Runner(self.sc, base, tc)

    def episodes(self, stream: str, n: int, start: int = 0, scenario=None):
        from .. import scenarios
        sc = scenario or self.sc
        key = (stream, n, start, id(sc) if scenario is not None else 0)
        if key not in self._eps:
            self._eps[key] = scenarios.sample(sc, self.seeds[stream], n, start=start)
        return self._eps[key]

    # ------------------------------------------------------------------ hard evaluations
    def hard_eval(self, theta, ep, *, env=None, space=None, chunk=None) -> dict:
        """Hard-law metrics of θ on episodes ``ep`` (per-episode parameter arrays: one compile)."""
        space = space or self.space
        lp = space.law_params(np.asarray(theta, float), np.asarray(ep.delay_steps), np)
        return self._run_hard(lp, ep, env=env, chunk=chunk)

    def evaluate_law(self, law: LawConfig, ep, *, alpha_by_delay=None, env=None) -> dict:
        """Hard-law metrics of one fixed law on episodes ``ep``, outside any search space (the paper's defaults,
        the α-model comparison): every episode runs ``law``, with ``α = alpha_by_delay[N]`` at its delay ``N``
        where a table is given, else ``law.alpha``."""
        return self._run_hard(fixed_law_params(law, ep.delay_steps, alpha_by_delay), ep, env=env)

    def _run_hard(self, lp: L.LawParams, ep, *, env=None, chunk=None) -> dict:
        from .. import rollout
        env = env or self.eval_env
        self.rollout_episodes["train" if any(env is e for e in (self.train_env_hard, self.train_env_soft))
                              else "eval"] += int(ep.scale.shape[0])
        return rollout.run_batch(env, ep, lp, chunk_size=chunk or self.tc.eval_chunk)

    def hard_eval_many(self, thetas, ep, *, env) -> list[float]:
        """Hard objective of several θ on the same episodes, batched into one rollout call."""
        import jax
        from .. import rollout
        n = int(ep.scale.shape[0])
        k = len(thetas)
        eps = jax.tree.map(lambda x: np.concatenate([np.asarray(x)] * k, axis=0), ep)
        lps = [self.space.law_params(np.asarray(t, float), np.asarray(ep.delay_steps), np) for t in thetas]
        lp = L.LawParams(*[np.concatenate([getattr(p, f) for p in lps]) for f in L.LawParams._fields])
        m = rollout.run_batch(env, eps, lp)
        self.rollout_episodes["train"] += n * k
        t_max = env.law_cfg.timeout_s
        return [hard_objective({kk: v[i * n:(i + 1) * n] for kk, v in m.items()}, self.tc.weights, t_max)[0]
                for i in range(k)]

    def objective_on(self, m) -> tuple[float, dict]:
        return hard_objective(m, self.tc.weights, self.eval_env.law_cfg.timeout_s)

    # ------------------------------------------------------------------ gradients
    def grad_fn(self):
        """``jit(value_and_grad(J_soft))``, shared by every Runner with the same env/space (one compile; the one
        started by :meth:`compile_ahead` when there was one)."""
        from .. import rollout
        fn = self._grad()
        rollout.wait_ahead(self._grad_key())
        return fn

    def _grad(self):
        return _grad_fn(self.train_env_soft, self.space, self.tc.weights, self.tc.train_duration_s,
                        self.tc.remat_ticks)

    def _grad_key(self):
        return ("grad", self.train_env_soft, self.space, self.tc.weights, self.tc.train_duration_s,
                self.tc.remat_ticks, self.tc.episodes)

    def _grad_structs(self):
        """The gradient's arguments as gradient_stage passes them: θ, ``episodes`` training episodes, temperature."""
        import jax
        import jax.numpy as jnp

        from .. import rollout
        return (jax.ShapeDtypeStruct((len(self.space.names),), jnp.float32),
                rollout.episode_structs(self.sc, self.tc.episodes), jax.ShapeDtypeStruct((), jnp.float32))


def fixed_law_params(law: LawConfig, delay_steps, alpha_by_delay=None) -> L.LawParams:
    """Per-episode LawParams (leading axis = episodes, as :meth:`Space.law_params` gives) of one fixed law:
    ``law``'s values, with ``alpha = alpha_by_delay[N]`` per episode where a table is given."""
    delay_steps = np.asarray(delay_steps)
    out = {k: np.zeros(delay_steps.shape[0]) + getattr(law, k) for k in L.LawParams._fields}
    if alpha_by_delay is not None:
        out["alpha"] = np.asarray(alpha_by_delay, float)[delay_steps]
    return L.LawParams(**out)


@functools.lru_cache(maxsize=8)
def _grad_fn(env, space, weights, t_max_s, remat_ticks):
    import jax
    f = soft_objective_fn(env, space, weights, t_max_s, remat_ticks)
    return jax.jit(jax.value_and_grad(f, has_aux=True))
