"""The tuning objective ``J`` (stated in :mod:`diffscale.tune`'s docstring): its weights, on hard-law metrics
(:func:`hard_objective`) and on the smooth surrogate, differentiable in θ (:func:`soft_objective_fn`)."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from .. import law as L
from ..montecarlo import valid_estimates

if TYPE_CHECKING:
    from .space import Space


@dataclass(frozen=True)
class ObjectiveWeights:
    """Weights of the objective (:mod:`diffscale.tune` docstring)."""
    err_cap: float = 1.0       # c_e: a log error beyond e^1 counts as e^1
    failure: float = 1.0       # w_f
    time: float = 0.005        # w_t (per t_est / t_max)
    amp: float = 0.005         # w_a
    amp_ref_m: float = 0.05    # A_ref
    amp_free_m: float = 0.0    # A_free: the amplitude term counts the peak above this (0: all of it)

    def __post_init__(self):
        for k in ("err_cap", "failure", "time", "amp", "amp_ref_m", "amp_free_m"):
            v = getattr(self, k)
            positive = k in ("err_cap", "amp_ref_m")
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v) or v < 0 or (positive and v == 0):
                raise ValueError(f"weights.{k} = {v!r}: expected a finite number {'> 0' if positive else '>= 0'}")


def weights_with(base: ObjectiveWeights, table: dict, where: str = "objective") -> ObjectiveWeights:
    """``base`` with the fields of ``table`` (a profile's ``[objective]``) replaced; ``ValueError`` naming
    ``where.KEY`` for an unknown name or a bad value."""
    names = {f.name for f in dataclasses.fields(ObjectiveWeights)}
    for k in table:
        if k not in names:
            raise ValueError(f"{where}.{k} = {table[k]!r}: unknown objective weight (expected one of "
                             f"{', '.join(sorted(names))})")
    try:
        return dataclasses.replace(base, **table)
    except ValueError as e:                 # "weights.amp = ...": name the table it came from
        raise ValueError(str(e).replace("weights.", f"{where}.", 1)) from None


def amp_excess(peak, w: ObjectiveWeights, xp=np):
    """The peak amplitude the objective counts: all of it, or what is above ``A_free`` (``amp_free_m``; a vehicle
    profile's ``[objective]`` table): an oscillation far below the flight's limit costs nothing."""
    return peak if w.amp_free_m == 0 else xp.maximum(peak - w.amp_free_m, 0.0)


def hard_objective(m: dict, w: ObjectiveWeights, t_max_s: float) -> tuple[float, dict]:
    """The objective on hard-law metrics (``rollout.run_batch`` output). Returns (J, parts)."""
    est = valid_estimates(m)
    le2 = np.where(est, np.minimum(np.log(np.where(est, m["scale_error"] + 1.0, 1.0)) ** 2, w.err_cap), 0.0)
    t = np.where(est, np.nan_to_num(m["t_est_s"], nan=t_max_s), t_max_s)
    amp = amp_excess(np.nan_to_num(m["peak_amp_m"], nan=1.0), w)
    parts = {"err": float(np.mean(le2)), "fail": float(np.mean(~est)), "time": float(np.mean(t / t_max_s)),
             "amp": float(np.mean(amp / w.amp_ref_m))}
    j = parts["err"] + w.failure * parts["fail"] + w.time * parts["time"] + w.amp * parts["amp"]
    return float(j), parts


def _soft_episode(env, ep, lp, temp, remat_ticks: int):
    """One surrogate episode with time-chunked rematerialization; returns smooth outputs."""
    import jax
    import jax.numpy as jnp
    from .. import rollout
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
             + w.amp * jnp.mean(amp_excess(out["peak"], w, jnp) / w.amp_ref_m))
        return j, {"err": jnp.mean(le2), "fail": jnp.mean(fail)}
    return f
