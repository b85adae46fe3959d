r"""Tuning the estimator law: objective, gradient descent through MJX rollouts, baselines, checkpoints.

**Parameters and reparametrization.** The tuned parameters are a subset of
``config.TUNABLE = (d_thr, p_gain, alpha, k0, decrease_rate_per_s, noise_floor_gain)`` (``PAPER_TUNABLE``: the
first five, the thesis' detector with κ = 0); all are positive, so the optimizer
works on ``θ = log x`` (``x = exp θ``), projected onto a box ``[log lo, log hi]`` per parameter
(:data:`BOUNDS`) after each step. With ``alpha_model="delay"`` the ``alpha`` slot holds the
dimensionless multiplier ``alpha_factor`` (:data:`ALPHA_FACTOR_BOUNDS`; named so in ``Space.natural``, the
history, ``summary.json`` and ``tuned_params.json``) and each episode uses
``α(N) = alpha_factor · α_0(N)`` (:func:`alpha_table`): ``α_0(N)``
is the *fixed-gain* critical gain per unit scale of this scenario's closed loop (vehicle, motor lag,
camera rate, the VO's velocity filter) at a camera-to-command delay of ``N`` control ticks, measured in
MJX by :mod:`diffscale.twin`; ``alpha_factor`` absorbs only where the detector fires relative to it. ``N`` is
the vehicle's identified latency (``deploy.identify``). An earlier closed form, ``α_theory(N + τ_motor/T_s)``,
counted the motor lag as dead time and was 1.45–2.3× low at N = 0–1 (README, twin agreement).

**Calibration** (``TuneConfig.calibrate``): after each search, the method's α(N) and ``noise_bias_gain`` β are
fitted on the calibration episodes (:func:`calibrate_stage`: ``log(K_cr/λ) = log α(N) − β ρ``, ρ the law's measured
noise-to-threshold ratio), as the thesis calibrates α, but per delay and with the noise level; every method is
re-validated and tested with its calibration.

**Objective** (per episode ``i``, averaged over the scenario distribution):

.. math::

    J = \frac{1}{n}\sum_i \Big[ e_i \min\big(\log^2(\hat\lambda_i/\lambda_i),\,c_{e}\big)
        + (1-e_i)\,w_f \Big]
        + w_t \frac{1}{n}\sum_i \frac{t_{est,i}}{t_{max}}
        + w_a \frac{1}{n}\sum_i \frac{A_i}{A_{ref}}

``e_i`` = 1 if the episode produced an estimate without crashing (else a failure: crash, NaN or no
detection within the time limit ``t_max``; failed episodes count ``t_est = t_max``), ``A_i`` the peak
vertical oscillation amplitude while adapting (m). Weights: :class:`ObjectiveWeights`. The *hard*
objective evaluates this on the hard law; the *soft* objective on the surrogate (:mod:`surrogate`),
where ``λ̂``, ``t_est`` and ``A`` are smooth in θ and ``e_i`` comes from the hard skeleton (no gradient).

**Gradient.** ``jax.value_and_grad`` of the soft objective through the whole closed loop, the time
loop rematerialized in chunks of ``remat_ticks`` (``jax.checkpoint``); the physics step's reverse-mode
derivative is the closed form of :mod:`diffscale.freebody` (the forward pass is ``mjx.step``). Measured
for 4096 episodes × 60 s on one H100: 4.4 s, peak 1.21 GiB (README, Performance).

**Protocol.** Train, validation, test and calibration episodes come from disjoint seeds
(:func:`seeds`). Every method (paper defaults, random search, CMA-ES, gradient) gets the same budget
of training episode-rollouts, proposes a few candidates, the one with the best *hard* objective on the
validation episodes is kept, and all kept candidates are evaluated with the hard law on the same test
episodes. Everything is deterministic given the seed; a run interrupted at any point resumes from its
last checkpoint (:func:`run`) with the same numbers.
"""
from __future__ import annotations

import contextlib
import dataclasses
import functools
import math
import pickle
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from . import io as dio
from . import law as L
from . import outputs
from .config import PAPER_TUNABLE, TUNABLE, LawConfig, ScenarioConfig, to_dict
from .montecarlo import (CALIBRATION_SEED_OFFSET, PAPER_D_THR, abs_errors_with_failures, bootstrap_median,
                         fit_alpha, valid_estimates)
from .params import AlphaModel, TunedParams, write_tuned

# the alpha(N) table covers the tuned delay range plus this many ticks (freeze refuses delays beyond it)
ALPHA_TABLE_MARGIN = 8
# box of each parameter (natural units; thrust-mode D_thr in m/s²); alpha's box is for "constant"
BOUNDS = {"d_thr": (0.1, 20.0), "p_gain": (0.02, 3.0), "alpha": (0.3, 1000.0), "k0": (0.05, 100.0),
          "decrease_rate_per_s": (0.002, 2.0), "noise_floor_gain": (0.05, 5.0)}
# where θ starts for a parameter whose base value is 0 (log units cannot hold it): κ = 1 removes the
# white-noise floor estimate once
THETA_START_IF_ZERO = {"noise_floor_gain": 1.0}
ALPHA_FACTOR_BOUNDS = (0.1, 10.0)    # the delay model's alpha_factor
SEED_MAX = 2 ** 31 - 1               # seeds(): seed * 10_007 + offsets stays a valid PRNG seed


@dataclass(frozen=True)
class ObjectiveWeights:
    """Weights of the objective (module docstring)."""
    err_cap: float = 1.0       # c_e: a log error beyond e^1 counts as e^1
    failure: float = 1.0       # w_f
    time: float = 0.005        # w_t (per t_est / t_max)
    amp: float = 0.005         # w_a
    amp_ref_m: float = 0.05    # A_ref


@dataclass(frozen=True)
class TuneConfig:
    """Everything that defines a tuning run (saved in ``config.json``)."""
    seed: int = 0
    episodes: int = 48                 # training episodes per gradient iteration
    iterations: int = 24                # 24 x 48: make demo ~4 min on 2 CPU cores (README); 16 left the median at 5.2 %
    train_duration_s: float = 25.0     # training episodes (the law's timeout there = this)
    eval_duration_s: float = 35.0      # validation/test episodes (hard law); no estimate by then = failure
    val_episodes: int = 128            # = eval_chunk: validation and test share one compiled shape
    test_episodes: int = 1024
    calibration_episodes: int = 256    # the paper's α regression batch
    eval_chunk: int = 128              # episodes per compiled hard-evaluation call
    tuned: tuple = PAPER_TUNABLE        # TUNABLE: also the noise floor's κ (sweeps/tune_thresholds.py --detector floor)
    alpha_model: str = "delay"         # α(N) = alpha_factor α_0(N) (alpha_table), or "constant" (the paper's)
    ship: str = "best_validation"      # which tuned law tuned_params.json carries (select_method)
    surrogate_mode: str = "soft"       # or "st"
    temp_start: float = 0.1
    temp_end: float = 0.02
    lr: float = 0.1                    # adam, in log-parameter units
    warmup_iterations: int = 2
    clip_norm: float = 1.0
    val_every: int = 4
    patience: int = 3                  # validation checks without improvement before stopping
    checkpoint_every: int = 2
    remat_ticks: int = 250             # ticks per jax.checkpoint chunk
    cma_sigma: float = 0.3
    cma_popsize: int = 8
    baseline_episodes: int = 12        # episodes per candidate for random search / CMA-ES
    rs_box: float = 1.4                # random search: θ0 ± rs_box (log units, ×/÷ 4)
    baselines: tuple = ("paper", "random", "cma")
    compare_alpha_models: bool = True  # α(N) vs constant α on a wide-delay distribution
    calibrate: bool = True             # per-delay α(N) and noise_bias_gain calibrated after each search
    compare_delay_steps: tuple = (0, 12)
    compare_episodes: int = 128
    weights: ObjectiveWeights = field(default_factory=ObjectiveWeights)

    def __post_init__(self):
        bad = [k for k in self.tuned if k not in TUNABLE]
        if bad or not self.tuned:
            raise ValueError(f"tuned = {self.tuned!r}: expected a non-empty subset of {TUNABLE}")
        if self.alpha_model not in ("constant", "delay"):
            raise ValueError(f"alpha_model = {self.alpha_model!r}: expected 'constant' or 'delay'")
        if self.surrogate_mode not in ("soft", "st"):
            raise ValueError(f"surrogate_mode = {self.surrogate_mode!r}: expected 'soft' or 'st'")
        if self.ship not in ("best_validation", "gradient"):
            raise ValueError(f"ship = {self.ship!r}: expected 'best_validation' or 'gradient'")
        for k in ("episodes", "iterations", "val_episodes", "test_episodes", "calibration_episodes",
                  "eval_chunk", "val_every", "checkpoint_every", "remat_ticks", "cma_popsize",
                  "baseline_episodes"):
            if int(getattr(self, k)) < 1:
                raise ValueError(f"{k} = {getattr(self, k)!r}: expected >= 1")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or not 0 <= self.seed <= SEED_MAX:
            raise ValueError(f"seed = {self.seed!r}: expected an integer 0..{SEED_MAX}")
        for k in ("train_duration_s", "eval_duration_s", "temp_start", "temp_end", "lr", "clip_norm", "cma_sigma",
                  "rs_box"):
            v = getattr(self, k)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise ValueError(f"{k} = {v!r}: expected a finite number > 0")

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["tuned"], d["baselines"] = list(self.tuned), list(self.baselines)
        d["compare_delay_steps"] = list(self.compare_delay_steps)
        return d


PRESETS = {
    # fits <= 15 min on a 2-core CPU (measured; see README)
    "cpu": TuneConfig(),
    # one H100: thousands of episodes
    "gpu": TuneConfig(episodes=1024, iterations=30, train_duration_s=30.0, eval_duration_s=45.0, val_episodes=1024,
                      test_episodes=4096, calibration_episodes=1024, eval_chunk=1024, baseline_episodes=128,
                      cma_popsize=8, val_every=5, patience=3, checkpoint_every=5, compare_episodes=1024,
                      remat_ticks=300),
}


def seeds(seed: int) -> dict:
    """Disjoint episode streams of one run."""
    return {"train": seed * 10_007 + 101, "val": seed * 10_007 + 202, "test": seed * 10_007 + 303,
            "baseline": seed * 10_007 + 404, "calibration": seed + CALIBRATION_SEED_OFFSET}


# =========================================================================== parameter space
def alpha_table(scenario: ScenarioConfig, n_max: int) -> np.ndarray:
    """``α_0(N)`` for ``N = 0..n_max``: the fixed-gain ``K_cr / λ`` of the scenario's closed loop, noise off,
    measured in MJX (:func:`diffscale.twin.critical_gain_ratio`; the delay-aware calibration's shape)."""
    # one measurement covers every caller of a run (tuning range + margin, the wide-delay comparison)
    return np.array(_alpha_table(_alpha_key(scenario), max(int(n_max), 20))[: int(n_max) + 1])


def _alpha_key(scenario: ScenarioConfig) -> ScenarioConfig:
    """The scenario with everything that does not change the noise-free fixed-gain boundary normalized
    (one cache entry for the train/val/test/compare variants of a run)."""
    return dataclasses.replace(scenario, scale=(1.0, 1.0), delay_steps=(0, 0), scene_distance_m=(4.0, 4.0),
                               duration_s=1.0, vo_noise=None, vo_velocity_noise_mps=0.0, vo_overestimation_mps=0.0,
                               vo_position_noise_m=0.0, dropout_rate_per_s=0.0, wind_mps=(0.0, 0.0),
                               vertical_wind_mps=(0.0, 0.0), gust_mps=0.0, scale_drift_per_min=(0.0, 0.0))


@functools.lru_cache(maxsize=8)
def _alpha_table(scenario: ScenarioConfig, n_max: int) -> tuple:
    from .twin import critical_gain_ratio
    delays = np.arange(n_max + 1)
    tab = critical_gain_ratio(scenario, 1.0, delays, 4.0)
    if not np.all(np.isfinite(tab)):
        bad = delays[~np.isfinite(tab)].tolist()
        raise RuntimeError(f"alpha table: no fixed-gain stability boundary found at delay_steps {bad}")
    # more delay never makes the loop more stable: pool the (~1-2 %) probe errors into a non-increasing table
    return tuple(float(a) for a in _non_increasing(tab))


def _non_increasing(y: np.ndarray) -> np.ndarray:
    """Least-squares non-increasing fit (pool adjacent violators)."""
    blocks = []                         # [mean, weight]
    for v in np.asarray(y, float):
        blocks.append([v, 1.0])
        while len(blocks) > 1 and blocks[-2][0] < blocks[-1][0]:
            (m2, w2), (m1, w1) = blocks.pop(), blocks.pop()
            blocks.append([(m1 * w1 + m2 * w2) / (w1 + w2), w1 + w2])
    return np.concatenate([np.full(int(w), m) for m, w in blocks])


@dataclass(frozen=True)
class Space:
    """Map between the optimizer's vector θ (log units, ``names`` order) and law parameters."""
    base: LawConfig
    names: tuple
    alpha_model: str
    table: tuple          # α_0(N), fixed-gain K_cr/λ per delay N (delay model)
    n_nominal: int = 0    # the delay whose α goes into LawConfig.alpha (delay model)
    calibrated: bool = False   # table = calibrated α(N) / alpha_factor (calibrate_stage), not the fixed-gain α_0

    @property
    def lo(self) -> np.ndarray:
        return np.log([ALPHA_FACTOR_BOUNDS[0] if (n == "alpha" and self.alpha_model == "delay") else BOUNDS[n][0]
                       for n in self.names])

    @property
    def hi(self) -> np.ndarray:
        return np.log([ALPHA_FACTOR_BOUNDS[1] if (n == "alpha" and self.alpha_model == "delay") else BOUNDS[n][1]
                       for n in self.names])

    @property
    def labels(self) -> tuple:
        """What each θ entry is: ``names``, with the delay model's ``alpha`` slot as ``alpha_factor``."""
        return tuple("alpha_factor" if (n == "alpha" and self.alpha_model == "delay") else n for n in self.names)

    def natural(self, theta) -> dict:
        """θ → {label: value} (:attr:`labels`: the delay model's multiplier is ``alpha_factor``, never ``alpha``)."""
        return {n: float(np.exp(t)) for n, t in zip(self.labels, np.asarray(theta, float))}

    def without(self, name: str, theta) -> tuple:
        """``(space, θ)`` with ``name`` fixed at the base's value (e.g. the paper's rows: κ = 0)."""
        keep = [i for i, n in enumerate(self.names) if n != name]
        sp = dataclasses.replace(self, names=tuple(self.names[i] for i in keep))
        return sp, np.asarray(theta, float)[keep]

    def law_config(self, theta) -> LawConfig:
        """The LawConfig of θ. Delay model: ``alpha`` = α at the table's middle delay (the JSON also
        carries ``alpha_model`` with ``alpha_factor`` and the table)."""
        nat = self.natural(theta)
        if "alpha_factor" in nat:
            nat["alpha"] = nat.pop("alpha_factor") * float(self.table[self.n_nominal])
        return dataclasses.replace(self.base, **nat)

    def theta0(self, law: LawConfig, alpha_factor: float = 1.0) -> np.ndarray:
        vals = []
        for n in self.names:
            v = alpha_factor if (n == "alpha" and self.alpha_model == "delay") else getattr(law, n)
            vals.append(math.log(v if v > 0 else THETA_START_IF_ZERO[n]))
        return np.clip(np.array(vals), self.lo, self.hi)

    def law_params(self, theta, delay_steps, xp=np) -> L.LawParams:
        """Per-episode LawParams (leading axis = episodes) for θ; differentiable under jax.numpy."""
        delay_steps = xp.asarray(delay_steps)
        n = delay_steps.shape[0]
        vals = {k: getattr(self.base, k) for k in L.LawParams._fields}
        for i, name in enumerate(self.names):
            vals[name] = xp.exp(theta[i])
        out = {k: xp.zeros(n) + v for k, v in vals.items()}
        if self.alpha_model == "delay":
            factor = vals["alpha"] if "alpha" in self.names else 1.0     # the θ slot "alpha" is alpha_factor here
            out["alpha"] = factor * xp.asarray(np.asarray(self.table))[delay_steps]
        return L.LawParams(**out)


def make_space(scenario: ScenarioConfig, base: LawConfig, tc: TuneConfig, *, n_max: int | None = None) -> Space:
    n_max = int(scenario.delay_steps[1]) if n_max is None else n_max
    table = tuple(alpha_table(scenario, n_max + ALPHA_TABLE_MARGIN).tolist()) if tc.alpha_model == "delay" else ()
    n_nom = int(round(0.5 * (scenario.delay_steps[0] + scenario.delay_steps[1])))
    return Space(base=base, names=tuple(tc.tuned), alpha_model=tc.alpha_model, table=table, n_nominal=n_nom)


# =========================================================================== objective
def hard_objective(m: dict, w: ObjectiveWeights, t_max_s: float) -> tuple[float, dict]:
    """The objective on hard-law metrics (``rollout.run_batch`` output). Returns (J, parts)."""
    est = valid_estimates(m)
    le2 = np.where(est, np.minimum(np.log(np.where(est, m["scale_error"] + 1.0, 1.0)) ** 2, w.err_cap), 0.0)
    t = np.where(est, np.nan_to_num(m["t_est_s"], nan=t_max_s), t_max_s)
    amp = np.nan_to_num(m["peak_amp_m"], nan=1.0)
    parts = {"err": float(np.mean(le2)), "fail": float(np.mean(~est)), "time": float(np.mean(t / t_max_s)),
             "amp": float(np.mean(amp / w.amp_ref_m))}
    j = parts["err"] + w.failure * parts["fail"] + w.time * parts["time"] + w.amp * parts["amp"]
    return float(j), parts


def _soft_episode(env, ep, lp, temp, remat_ticks: int):
    """One surrogate episode with time-chunked rematerialization; returns smooth outputs."""
    import jax
    import jax.numpy as jnp
    from . import rollout
    s = rollout.env_init(env, ep, lp)
    s = s._replace(law=s.law._replace(temp=jnp.asarray(temp, s.law.temp.dtype)))

    def chunk(s, ep, lp, length):
        body = lambda s, _: (rollout.env_step(env, ep, lp, s)[0], None)
        return jax.lax.scan(body, s, None, length=length)[0]

    n_out, rem = divmod(env.n_steps, remat_ticks)
    full = jax.checkpoint(lambda s, ep, lp: chunk(s, ep, lp, remat_ticks))
    if n_out:
        s = jax.lax.scan(lambda s, _: (full(s, ep, lp), None), s, None, length=n_out)[0]
    if rem:
        s = jax.checkpoint(lambda s, ep, lp: chunk(s, ep, lp, rem))(s, ep, lp)
    ls = s.law
    finite = jnp.all(jnp.isfinite(s.qpos)) & jnp.isfinite(ls.k)
    k_cr = L.critical_gain(env.ls, ls.k_up, ls.k_down)
    return dict(est_per_scale=L.scale_estimate(lp, env.ls, ls, k_cr, jnp) / ep.scale, t_est=ls.t_est_s, done=(ls.phase == L.DONE) & ~s.met.crashed & finite,
                peak=s.met.peak_amp, w_done=ls.w_done)


def soft_objective_fn(env, space: Space, w: ObjectiveWeights, t_max_s: float, remat_ticks: int):
    """``f(θ, ep, temp) -> (J_soft, aux)``, differentiable in θ (not jitted)."""
    import jax
    import jax.numpy as jnp

    def f(theta, ep, temp):
        lp = space.law_params(theta, ep.delay_steps, jnp)
        out = jax.vmap(lambda e, p: _soft_episode(env, e, p, temp, remat_ticks))(ep, lp)
        est = out["done"]
        ratio = jnp.where(est, out["est_per_scale"], 1.0)
        le2 = jnp.where(est, jnp.minimum(jnp.log(jnp.maximum(ratio, 1e-6)) ** 2, w.err_cap), 0.0)
        t = jnp.where(est & jnp.isfinite(out["t_est"]), out["t_est"], t_max_s)
        fail = 1.0 - est.astype(le2.dtype)
        j = (jnp.mean(le2) + w.failure * jnp.mean(fail) + w.time * jnp.mean(t / t_max_s)
             + w.amp * jnp.mean(out["peak"] / w.amp_ref_m))
        return j, {"err": jnp.mean(le2), "fail": jnp.mean(fail)}
    return f


# =========================================================================== the runner
class Runner:
    """Holds the scenario, environments and cached episode sets of one tuning run."""

    def __init__(self, scenario: ScenarioConfig, base: LawConfig, tc: TuneConfig):
        from . import rollout
        from .surrogate import SurrogateLaw
        self.sc, self.base, self.tc = scenario, base, tc
        self.seeds = seeds(tc.seed)
        self.space = make_space(scenario, base, tc)
        self.eval_env = rollout.materialize(rollout.make_env(scenario, base, duration_s=tc.eval_duration_s))
        train_law = dataclasses.replace(base, timeout_s=tc.train_duration_s)
        self.train_law = train_law
        self.train_env_hard = rollout.materialize(rollout.make_env(scenario, train_law,
                                                                   duration_s=tc.train_duration_s))
        self.train_env_soft = rollout.materialize(rollout.make_env(
            scenario, train_law, duration_s=tc.train_duration_s,
            law_impl=SurrogateLaw(tc.surrogate_mode, tc.temp_start)))
        self._eps = {}
        self.rollout_episodes = {"train": 0, "eval": 0}   # bookkeeping for episodes/s

    def episodes(self, stream: str, n: int, start: int = 0, scenario=None):
        from . import scenarios
        sc = scenario or self.sc
        key = (stream, n, start, id(sc) if scenario is not None else 0)
        if key not in self._eps:
            self._eps[key] = scenarios.sample(sc, self.seeds[stream], n, start=start)
        return self._eps[key]

    # ------------------------------------------------------------------ hard evaluations
    def hard_eval(self, theta, ep, *, env=None, space=None, chunk=None) -> dict:
        """Hard-law metrics of θ on episodes ``ep`` (per-episode parameter arrays: one compile)."""
        from . import rollout
        env = env or self.eval_env
        space = space or self.space
        lp = space.law_params(np.asarray(theta, float), np.asarray(ep.delay_steps), np)
        self.rollout_episodes["eval" if env is self.eval_env else "train"] += int(ep.scale.shape[0])
        return rollout.run_batch(env, ep, lp, chunk_size=chunk or self.tc.eval_chunk)

    def hard_eval_many(self, thetas, ep, *, env) -> list[float]:
        """Hard objective of several θ on the same episodes, batched into one rollout call."""
        import jax
        from . import rollout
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
        """``jit(value_and_grad(J_soft))``, shared by every Runner with the same env/space (one compile)."""
        return _grad_fn(self.train_env_soft, self.space, self.tc.weights, self.tc.train_duration_s,
                        self.tc.remat_ticks)


@functools.lru_cache(maxsize=8)
def _grad_fn(env, space, weights, t_max_s, remat_ticks):
    import jax
    f = soft_objective_fn(env, space, weights, t_max_s, remat_ticks)
    return jax.jit(jax.value_and_grad(f, has_aux=True))


# =========================================================================== checkpoints
def _save_pickle(path: Path, obj) -> None:
    dio.write_bytes_atomic(path, pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL))


def _load_pickle(path: Path):
    with open(path, "rb") as f:
        return pickle.load(f)


class Stages:
    """Completed stages of a run in ``DIR/state/`` (atomic pickles); ``--resume`` reloads them."""

    def __init__(self, out: Path, resume: bool, fingerprint: str):
        self.dir = Path(out) / "state"
        self.dir.mkdir(parents=True, exist_ok=True)
        fp = self.dir / "fingerprint.txt"
        # the run folder's claim (diffscale.outputs) has checked config and code; this is a second guard
        if fp.exists() and fp.read_text() != fingerprint:
            raise ValueError(f"{out}: checkpoints of another run ({fp.read_text()} != {fingerprint}); use a new "
                             "--out")
        dio.write_text_atomic(fp, fingerprint)

    def get(self, name):
        p = self.dir / f"{name}.pkl"
        return _load_pickle(p) if p.exists() else None

    def put(self, name, obj) -> None:
        _save_pickle(self.dir / f"{name}.pkl", obj)


# =========================================================================== calibration
CALIBRATED_NOTE = ("alpha(N) calibrated per delay N (control ticks) after the tuning: log(K_cr / lambda) = log alpha(N) - "
                   "noise_bias_gain * rho, least squares on the calibration episodes (diffscale.tune.calibrate_stage); "
                   "delays without calibration episodes follow the fixed-gain shape; alpha_factor is the tuned multiplier "
                   "before calibration")
CAL_MIN_EPISODES = 8      # a delay needs this many estimated calibration episodes for its own α(N)


def fit_delay_calibration(k_cr, scale, delay, rho, ok, base_table) -> tuple[np.ndarray, float]:
    """``(α(N) table, β)`` from ``log(K_cr / λ) = log α(N) − β ρ`` (per-delay intercepts, one noise slope),
    least squares over the estimated episodes ``ok``, refitted once without the residuals beyond 4 MADs.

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
        log_a = np.zeros(len(base))
        log_a[use] = coef[:-1]
        return log_a, float(coef[-1])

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


def calibrated_space(space: Space, theta, cal: dict) -> tuple:
    """``(space, θ)`` whose law uses the calibrated α(N) (or α) and β."""
    base = dataclasses.replace(space.base, noise_bias_gain=float(cal["beta"]))
    if space.alpha_model == "delay":
        factor = space.natural(theta).get("alpha_factor", 1.0)
        return dataclasses.replace(space, base=base, table=tuple(np.asarray(cal["table"]) / factor),
                                   calibrated=True), theta
    i = list(space.names).index("alpha") if "alpha" in space.names else None
    th = np.asarray(theta, float).copy()
    if i is not None:
        th[i] = math.log(cal["table"][0])
    else:
        base = dataclasses.replace(base, alpha=float(cal["table"][0]))
    return dataclasses.replace(space, base=base, calibrated=True), th


# =========================================================================== methods
def paper_stage(r: Runner, stages: Stages) -> dict:
    """The paper's choices: D_thr = 1.5 (thrust) and α by the zero-intercept regression on a calibration
    batch from the same distribution with a different seed (as ``montecarlo.paper_law``)."""
    got = stages.get("paper")
    if got is not None:
        return got
    law = dataclasses.replace(r.base, d_thr=PAPER_D_THR[r.sc.control], noise_floor_gain=0.0)   # the thesis: no floor
    cspace = Space(base=law, names=("d_thr",), alpha_model="constant", table=())
    ep = r.episodes("calibration", r.tc.calibration_episodes)
    m = r.hard_eval(cspace.theta0(law), ep, space=cspace)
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
                   log: Callable[[str], None] = print) -> dict:
    """Adam (warmup + cosine decay, global-norm clipping) on the soft objective; temperature annealed
    geometrically; hard validation every ``val_every`` iterations with early stopping; checkpoint every
    ``checkpoint_every`` iterations (``stop_after`` simulates an interruption, for tests)."""
    import jax
    import jax.numpy as jnp
    import optax
    tc = r.tc
    done = stages.get("gradient")
    if done is not None:
        return done
    sched = lr_schedule(tc)
    opt = optax.chain(optax.clip_by_global_norm(tc.clip_norm), optax.adam(sched))
    lo, hi = jnp.asarray(r.space.lo, jnp.float32), jnp.asarray(r.space.hi, jnp.float32)
    ck = stages.get("gradient_ckpt")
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
        bar = tqdm(total=tc.iterations, initial=st["it"], desc="gradient", unit="it", dynamic_ncols=True)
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
        ep = r.episodes("train", tc.episodes, start=it * tc.episodes)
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
            stages.put("gradient_ckpt", st)
        if stop_after is not None and st["it"] >= stop_after:
            stages.put("gradient_ckpt", st)
            if bar is not None:
                bar.close()
            raise KeyboardInterrupt(f"stopped after iteration {st['it']} (stop_after)")
    if bar is not None:
        bar.close()
    best = min(st["candidates"], key=lambda c: c["val"])
    res = {"theta": best["theta"], "val": best["val"], "history": st["history"], "candidates": st["candidates"],
           "budget_episodes": st["it"] * tc.episodes, "stopped_early": st["stopped"], "wall_s": st["wall_s"]}
    stages.put("gradient", res)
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


def cma_stage(r: Runner, stages: Stages, theta0, budget: int) -> dict:
    """CMA-ES (``cma`` package) on the hard training objective: each generation's population shares
    ``baseline_episodes`` fresh episodes; candidates = best-ever and the final mean, picked on validation."""
    import cma
    got = stages.get("cma")
    if got is not None:
        return got
    tc = r.tc
    per, pop = tc.baseline_episodes, tc.cma_popsize
    gens = max(budget // (per * pop), 1)
    ck = stages.get("cma_ckpt")
    if ck is None:
        es = cma.CMAEvolutionStrategy(np.asarray(theta0, float).tolist(), tc.cma_sigma,
                                      {"popsize": pop, "seed": int(r.seeds["baseline"] % (2 ** 31 - 1)) + 1,
                                       "bounds": [r.space.lo.tolist(), r.space.hi.tolist()], "verbose": -9})
        ck = {"gen": 0, "es": es, "best": (math.inf, np.asarray(theta0, float)), "trace": []}
    es = ck["es"]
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
        stages.put("cma_ckpt", ck)
    cands = [ck["best"][1], np.asarray(es.mean, float)]
    theta, val, vals = _select_by_val(r, cands)
    res = {"theta": theta, "val": val, "val_candidates": vals, "trace": ck["trace"], "budget_episodes": gens * per * pop}
    stages.put("cma", res)
    return res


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
    from . import rollout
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
    return TunedParams(law=space.law_config(theta), control=scenario.control, rate_hz=scenario.rate_hz,
                       vehicle=scenario.vehicle, metrics=metrics,
                       provenance={k: prov[k] for k in ("git_rev", "config_hash", "created")},
                       camera={"rate_hz": scenario.frame_rate_hz, "latency_s": space.n_nominal / scenario.rate_hz},
                       alpha_model=am, scenario=scenario.to_dict(), method=method, objective=objective)


# =========================================================================== orchestration
def band_summary(scenario: ScenarioConfig, m: dict, *, seed: int = 0) -> dict:
    """Test errors per scene-distance band (4 equal bands over the scenario's range) and per VO-noise band
    (quantiles of the episodes' σ), each with the signed median and a bootstrap interval (:func:`report.bands`)."""
    from .report import band_edges, bands, noise_band_edges
    m = {k: np.asarray(v) for k, v in m.items()}
    return {"distance_bands": bands(m, "scene_distance_m", band_edges(scenario, m), ci=True, seed=seed),
            "noise_bands": bands(m, "vel_sigma_mps", noise_band_edges(m), ci=True, seed=seed)}


def method_summary(r: Runner, m: dict) -> dict:
    from .montecarlo import summarize
    s = summarize(m)
    j, parts = r.objective_on(m)
    s.update({"objective": j, "objective_parts": parts})
    return s


class PhaseClock:
    """Wall time and rollout episodes per phase of a tuning run (``timings.json``'s ``phases``): where a
    user waits, and whether each phase keeps the device busy (episodes/s)."""

    def __init__(self, runner: "Runner"):
        self.runner, self.rows = runner, {}

    @contextlib.contextmanager
    def __call__(self, name: str):
        t0, n0 = time.perf_counter(), sum(self.runner.rollout_episodes.values())
        try:
            yield
        finally:
            row = self.rows.setdefault(name, {"wall_s": 0.0, "episodes": 0})
            row["wall_s"] += time.perf_counter() - t0
            row["episodes"] += sum(self.runner.rollout_episodes.values()) - n0
            row["episodes_per_s"] = row["episodes"] / row["wall_s"] if row["wall_s"] > 0 else float("nan")


def run(scenario: ScenarioConfig, tc: TuneConfig, out, *, base: LawConfig | None = None, resume: bool = False,
        overwrite: bool = False, allow_code_change: bool = False, argv=None, progress: bool = True,
        stop_after: int | None = None, log: Callable[[str], None] = print, report: bool = True) -> dict:
    """The whole tuning job; writes ``out/`` (see ``sweeps/tune_thresholds.py``). Returns the results.

    ``out`` is claimed first (:func:`diffscale.outputs.claim`): a folder another process writes, or one
    holding another run, is refused before anything is written; ``resume`` continues the run of the same
    configuration and code in it (``allow_code_change``: also after a code change); ``overwrite`` moves
    what the folder holds aside.

    Several processes (:mod:`diffscale.distributed`): every process runs the whole job on the same inputs,
    the hard-law batches sharded over all their devices (the gradient is computed on each process's own);
    process 0 owns ``out``, the others work in a scratch copy of its ``state/`` and write no report."""
    from . import distributed
    base = base or LawConfig()
    cfg = {"scenarios": scenario.to_dict(), "law_base": to_dict(base), "tune": tc.to_dict()}
    with distributed.claim(out, "tune", cfg, mirror="state", resume=resume, overwrite=overwrite,
                           allow_code_change=allow_code_change, argv=argv) as rf:
        return _run(scenario, tc, rf, base, cfg, resume=resume, argv=argv, progress=progress,
                    stop_after=stop_after, log=log, report=report and distributed.is_writer())


def _run(scenario: ScenarioConfig, tc: TuneConfig, rf: "outputs.RunFolder", base: LawConfig, cfg: dict, *,
         resume: bool, argv, progress: bool, stop_after: int | None, log: Callable[[str], None],
         report: bool) -> dict:
    t_start = time.perf_counter()
    out = rf.path
    prov = dio.write_resolved_config(out, cfg, argv, run=rf)
    stages = Stages(out, resume, rf.run_key)
    r = Runner(scenario, base, tc)
    stamps = {}
    phase = PhaseClock(r)

    log("[1/6] paper defaults: alpha calibration (zero-intercept regression)")
    with phase("paper"):
        paper = paper_stage(r, stages)
    log(f"      alpha_fit = {paper['alpha_fit']:.3f}, R^2 = {paper['r2_zero_intercept']:.3f}")
    theta0 = paper["theta"]
    log(f"[2/6] gradient descent ({tc.surrogate_mode}, alpha model {tc.alpha_model}): "
        f"{tc.iterations} x {tc.episodes} episodes of {tc.train_duration_s:g} s")
    with phase("gradient"):
        grad = gradient_stage(r, stages, theta0, progress=progress, stop_after=stop_after, log=log)
    stamps["tuned_params_s"] = time.perf_counter() - t_start
    budget = int(grad["budget_episodes"])
    res = {"paper": paper, "gradient": grad}
    if "random" in tc.baselines:
        log(f"[3/6] random search, {budget} episodes")
        with phase("random"):
            res["random"] = random_stage(r, stages, theta0, budget)
    if "cma" in tc.baselines:
        log(f"[4/6] CMA-ES, {budget} episodes")
        with phase("cma"):
            res["cma"] = cma_stage(r, stages, theta0, budget)
    spaces = {k: r.space for k in res}
    if tc.calibrate:
        log(f"      calibration of alpha(N) and noise_bias_gain on {tc.calibration_episodes} episodes per method")
        for name in ("gradient", "random", "cma"):
            if name in res:
                with phase("calibration"):
                    cal = calibrate_stage(r, stages, name, res[name]["theta"])
                spaces[name], res[name]["theta"] = calibrated_space(r.space, res[name]["theta"], cal)
                res[name]["val_uncalibrated"], res[name]["val"] = res[name]["val"], cal["val"]
                res[name]["calibration"] = cal
    log(f"[5/6] hard-law test on {tc.test_episodes} held-out episodes")
    paper_space = Space(base=paper["law"], names=("d_thr",), alpha_model="constant", table=(),
                        n_nominal=r.space.n_nominal)
    with phase("test"):
        tests = {"paper": test_stage(r, stages, "paper", paper_space.theta0(paper["law"]), paper_space)}
    spaces["paper"] = paper_space
    if r.space.alpha_model == "delay":   # separates the α model's share of the gain from the tuning's
        pd_space, pd_theta = r.space.without("noise_floor_gain", paper["theta"])   # the paper's detector: κ = 0
        with phase("test"):
            tests["paper_delay"] = test_stage(r, stages, "paper_delay", pd_theta, pd_space)
        res["paper_delay"] = {"theta": pd_theta, "val": float("nan"), "budget_episodes": tc.calibration_episodes}
        spaces["paper_delay"] = pd_space
    for name in ("random", "cma", "gradient"):
        if name in res:
            with phase("test"):
                tests[name] = test_stage(r, stages, name, res[name]["theta"], spaces[name])
    t_sum = time.perf_counter()
    summaries = {k: method_summary(r, m) for k, m in tests.items()}
    errs = {k: abs_errors_with_failures(m) for k, m in tests.items()}
    for k, s in summaries.items():
        # paired bootstrap over the same test episodes: is a method's median |error| really different?
        s["median_abs_scale_error_ci95"] = bootstrap_median(errs[k], seed=tc.seed)
        if k != "gradient" and "gradient" in errs:
            s["gradient_minus_this_median_ci95"] = bootstrap_median(errs["gradient"], errs[k], seed=tc.seed)
        s.update(band_summary(scenario, tests[k], seed=tc.seed))
        s["budget_episodes"] = res[k]["budget_episodes"] if k not in ("paper", "paper_delay") else \
            tc.calibration_episodes
        s["params"] = (paper_space.natural(paper_space.theta0(paper["law"])) | {"alpha": paper["alpha_fit"]}
                       if k == "paper" else spaces[k].natural(res[k]["theta"]))
        if k not in ("paper", "paper_delay"):
            s["val_objective"] = res[k]["val"]
    t_sum_wall = time.perf_counter() - t_sum      # summaries + bootstrap intervals (host work)
    alpha_cmp = None
    if tc.compare_alpha_models:
        log(f"[6/6] alpha model comparison on delay_steps = {list(tc.compare_delay_steps)}")
        with phase("alpha_models"):
            alpha_cmp = alpha_model_stage(r, stages, r.space.law_config(grad["theta"]))
    wall = time.perf_counter() - t_start
    n_ep = r.rollout_episodes
    timings = {"wall_s": wall, "wall_to_tuned_params_s": stamps["tuned_params_s"],
               "gradient_wall_s": grad["wall_s"],
               "episodes_simulated_this_process": dict(n_ep),
               "episodes_per_s": (n_ep["train"] + n_ep["eval"]) / wall if wall > 0 else float("nan"),
               "phases": phase.rows, "summaries_wall_s": t_sum_wall,
               "resumed": bool(resume), "devices": _devices(), "peak_device_bytes": _peak_bytes()}
    prev = stages.get("timings")
    if prev is not None:        # a resumed run that had already finished: keep the original timings
        timings = prev
    stages.put("timings", timings)
    # outputs
    ship, vals = select_method(res, tc.ship)
    if ship != "gradient":
        log(f"shipping {ship}: its validation objective {vals[ship]:.4g} is below the gradient's "
            f"{vals['gradient']:.4g} (--ship {tc.ship})")
    metrics = {k: v for k, v in summaries[ship].items()}
    paper_med = summaries["paper"]["median_abs_scale_error"]
    metrics["reduction_vs_paper"] = 1.0 - metrics["median_abs_scale_error"] / paper_med if paper_med else None
    metrics["test_episodes"] = tc.test_episodes
    metrics["selected_by"] = tc.ship
    metrics["validation_objectives"] = vals
    write_tuned(out / "tuned_params.json", make_tuned_params(scenario, spaces[ship], res[ship]["theta"], metrics,
                                                             prov, method=ship, objective="see diffscale.tune"))
    for k in ("random", "cma"):
        if k in res:
            write_tuned(out / f"params_{k}.json", make_tuned_params(scenario, spaces[k], res[k]["theta"],
                                                                    summaries[k], prov, method=k))
    write_tuned(out / "params_paper.json", make_tuned_params(scenario, paper_space,
                                                             paper_space.theta0(paper["law"]), summaries["paper"],
                                                             prov, method="paper"))
    hist = grad["history"]
    if hist:
        dio.write_csv_atomic(out / "history.csv", {k: np.array([h[k] for h in hist]) for k in hist[0]})
    for k, m in tests.items():
        dio.write_csv_atomic(out / f"test_episodes_{k}.csv", {kk: np.asarray(v) for kk, v in m.items()})
    summary = {"methods": summaries, "timings": timings,
               "alpha_models": None if alpha_cmp is None else _alpha_cmp_summary(alpha_cmp)}
    dio.write_json_atomic(out / "summary.json", summary)
    dio.write_json_atomic(out / "timings.json", timings)
    result = {"res": res, "tests": tests, "summaries": summaries, "alpha_models": alpha_cmp, "timings": timings,
              "ship": ship,
              "space": r.space, "config": cfg, "provenance": prov}
    if report:
        from .tune_report import write_report
        write_report(out, result)
    return result


SHIP_RULES = ("best_validation", "gradient")


def select_method(res: dict, rule: str = "best_validation") -> tuple:
    """Which tuned law ``tuned_params.json`` ships: ``(method, {method: validation objective})``.

    ``best_validation``: the lowest validation objective among the gradient, the random search and CMA-ES
    (same budget, same validation episodes; ties go to the gradient); the test episodes play no part.
    The gradient cannot see failures (the hard completion flag has no gradient), and on a profile where
    late estimates are failures it can drift into a law that times out (SITL profile with k_up_weight 0:
    12.6 % test failures while the random search found none). ``gradient``: always the gradient.
    """
    if rule not in SHIP_RULES:
        raise ValueError(f"ship = {rule!r}: expected one of {SHIP_RULES}")
    vals = {k: float(res[k]["val"]) for k in ("gradient", "random", "cma") if k in res}
    if rule == "gradient":
        return "gradient", vals
    finite = {k: v for k, v in vals.items() if math.isfinite(v)}
    best = min(finite, key=lambda k: (finite[k], k != "gradient")) if finite else "gradient"
    return best, vals


def _alpha_cmp_summary(a: dict) -> dict:
    from .montecarlo import summarize
    return {"delay_steps": a["delay_steps"], "alpha_const": a["alpha_const"], "r2_const": a["r2_const"],
            "alpha_factor": a["alpha_factor"], "r2_delay": a["r2_delay"],
            "constant": summarize(a["constant"]), "delay": summarize(a["delay"])}


def _peak_bytes():
    """Peak bytes in use on device 0 (GPU backends report it; None on CPU)."""
    import jax
    try:
        return (jax.local_devices()[0].memory_stats() or {}).get("peak_bytes_in_use")
    except Exception:  # noqa: BLE001 - backends without memory stats
        return None


def _devices() -> list[str]:
    import jax
    return [str(d.device_kind) for d in jax.local_devices()]
