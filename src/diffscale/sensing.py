"""VO measurement models: what the estimator sees of the true state (JAX, one vehicle).

``V_vision = V_world / λ(t)`` and ``P_vision = P_world / λ(t)`` (all three axes), with

* sampling at the VO rate (every ``vo_period_steps`` control ticks, held in between),
* a delay of ``delay_steps`` control ticks (ring buffer of static length ``max_delay + 1``),
* noise: symmetric Gaussian ``n ~ N(0, σ(d)²)`` plus a one-sided over-estimation ``sign(v)·e``,
  ``e ~ Exp(mean = μ(d))`` (the heavy right tail of the paper's Fig. 9, eq. 31), both in metric
  units before scaling; positions get ``N(0, σ_p(d)²)``,
* slow scale drift ``λ(t) = λ exp(drift · t)``,
* dropouts (tracking loss): events at ``dropout_rate_per_s``, exponential durations; while lost the
  last sample is held and ``valid`` is False.

Each tick's random numbers come from ``fold_in(episode_key, tick)``: no key is carried in the state.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from .scenarios import EpisodeParams


class SensingState(NamedTuple):
    buf: jax.Array        # [max_delay + 1, 7]: pos(3), vel(3), valid — the delay line
    held: jax.Array       # [7] last VO sample (VO-rate hold, dropout hold)
    drop_left: jax.Array  # ticks of tracking loss remaining (int)


def init(ep: EpisodeParams, pos, vel, max_delay: int) -> SensingState:
    lam = ep.scale
    sample = jnp.concatenate([pos / lam, vel / lam, jnp.ones((1,))])
    return SensingState(buf=jnp.tile(sample[None], (max_delay + 1, 1)), held=sample,
                        drop_left=jnp.asarray(0, jnp.int32))


def step(ep: EpisodeParams, state: SensingState, tick, pos, vel, *, dt_s: float, vo_period: int):
    """Advance one control tick; returns ``(state, (pos_vo, vel_vo, valid), lam_t)``."""
    key = jax.random.fold_in(ep.key, tick)
    kn, ke, kp, kd, kl = jax.random.split(key, 5)
    t = tick * dt_s
    lam_t = ep.scale * jnp.exp(ep.drift_per_s * t)
    n = ep.vel_sigma_mps * jax.random.normal(kn, (3,))
    e = ep.over_mean_mps * jax.random.exponential(ke, (3,))
    v_meas = vel + n + jnp.sign(vel) * e
    p_meas = pos + ep.pos_sigma_m * jax.random.normal(kp, (3,))
    fresh = jnp.concatenate([p_meas / lam_t, v_meas / lam_t, jnp.ones((1,))])

    # tracking loss: start with probability rate*dt, duration ~ Exp(mean)
    start = (state.drop_left == 0) & (jax.random.uniform(kd) < ep.dropout_rate_per_s * dt_s)
    dur = jnp.ceil(ep.dropout_duration_s * jax.random.exponential(kl) / dt_s).astype(jnp.int32)
    drop_left = jnp.where(start, jnp.maximum(dur, 1), jnp.maximum(state.drop_left - 1, 0))
    lost = drop_left > 0
    new_sample = (tick % vo_period) == 0
    held = jnp.where(new_sample & ~lost, fresh, state.held)
    out = held.at[6].set(jnp.where(lost, 0.0, 1.0))

    L = state.buf.shape[0]
    buf = state.buf.at[tick % L].set(out)
    delayed = buf[(tick - ep.delay_steps) % L]
    # before `delay_steps` ticks have passed the delay line still holds the initial sample
    return SensingState(buf=buf, held=held, drop_left=drop_left), (delayed[0:3], delayed[3:6],
                                                                   delayed[6] > 0.5), lam_t
