"""VO measurement models: what the estimator sees of the true state (JAX, one vehicle).

``V_vision = V_world / λ(t)`` and ``P_vision = P_world / λ(t)`` (all three axes), with

* sampling at the camera frame rate (a frame at tick ``t`` when ``floor(t r)`` advances, ``r`` = frame
  rate / control rate, so 30 frames/s at 100 Hz works; the sample is held in between),
* velocity either measured directly (``vo_velocity = "direct"``: true velocity + noise, the paper's
  model) or, as the flight VO makes it (``"filter"``), by the constant-velocity Kalman filter of
  :mod:`vo.velocity` run on the noisy positions at the frame times (its own lag is part of the loop),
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
    kf_x: jax.Array       # [3, 2] velocity filter state (metric position, velocity) per axis
    kf_p: jax.Array       # [3, 3] its covariance per axis (P_pp, P_pv, P_vv)
    kf_t: jax.Array       # capture time of the last filter update, s
    prev: jax.Array       # [6] true position and velocity at the previous tick (capture interpolation)


class FrameModel(NamedTuple):
    """Static description of the camera/VO timing and velocity model (hashable)."""
    frames_per_tick: float      # camera frame rate / control rate (<= 1)
    filter: bool                # velocity from the constant-velocity Kalman filter
    kf_q: float                 # its white-acceleration density squared (only q/r matters)
    kf_r: float                 # its position measurement variance


def frame_model(scenario) -> FrameModel:
    return FrameModel(frames_per_tick=float(scenario.frame_rate_hz / scenario.rate_hz),
                      filter=scenario.vo_velocity == "filter", kf_q=float(scenario.vo_filter_accel_density) ** 2,
                      kf_r=float(scenario.vo_filter_meas_sigma) ** 2)


def new_frame(fm: FrameModel, tick):
    """True at ticks ``t`` where a camera frame was captured in ``((t-1) T_s, t T_s]`` (tick 0 always)."""
    r = fm.frames_per_tick
    if r >= 1.0:
        return tick >= 0
    f = lambda t: jnp.floor(t * r + 1e-6)
    return (tick == 0) | (f(tick) > f(tick - 1))


def capture_fraction(fm: FrameModel, tick):
    """Where in the previous tick interval the frame of tick ``t`` was captured: ``w`` in (0, 1], the capture
    instant ``(t - 1 + w) T_s`` of frame ``k = floor(t r)`` at ``k / fps`` (1 when every tick has a frame)."""
    r = fm.frames_per_tick
    if r >= 1.0:
        return jnp.ones_like(jnp.asarray(tick, jnp.float32))
    k = jnp.floor(tick * r + 1e-6)
    return jnp.clip(k / r - (tick - 1), 0.0, 1.0)


def kf_update(x, P, z, dt, q, r):
    """One predict/update of three independent constant-velocity Kalman filters (:mod:`vo.velocity`).

    ``x`` [3, 2] (position, velocity), ``P`` [3, 3] (P_pp, P_pv, P_vv), ``z`` [3] position, ``dt`` s.
    The same equations as ``vo.velocity.ConstantVelocityFilter.update`` (parity-tested)."""
    p, v = x[:, 0] + dt * x[:, 1], x[:, 1]
    ppp = P[:, 0] + 2 * dt * P[:, 1] + dt * dt * P[:, 2] + q * dt ** 3 / 3
    ppv = P[:, 1] + dt * P[:, 2] + q * dt ** 2 / 2
    pvv = P[:, 2] + q * dt
    S = ppp + r
    k0, k1 = ppp / S, ppv / S
    innov = z - p
    x = jnp.stack([p + k0 * innov, v + k1 * innov], axis=-1)
    P = jnp.stack([ppp - k0 * ppp, ppv - k0 * ppv, pvv - k1 * ppv], axis=-1)
    return x, P


def init(ep: EpisodeParams, pos, vel, max_delay: int, fm: FrameModel | None = None) -> SensingState:
    lam = ep.scale
    sample = jnp.concatenate([pos / lam, vel / lam, jnp.ones((1,))])
    r = 1.0 if fm is None else fm.kf_r
    kf_p = jnp.tile(jnp.array([r, 0.0, 1.0], jnp.float32)[None], (3, 1))
    return SensingState(buf=jnp.tile(sample[None], (max_delay + 1, 1)), held=sample,
                        drop_left=jnp.asarray(0, jnp.int32), kf_x=jnp.stack([pos, vel], axis=-1),
                        kf_p=kf_p, kf_t=jnp.asarray(0.0, jnp.float32), prev=jnp.concatenate([pos, vel]))


def step(ep: EpisodeParams, state: SensingState, tick, pos, vel, *, dt_s: float, fm: FrameModel):
    """Advance one control tick; returns ``(state, (pos_vo, vel_vo, valid), lam_t)``."""
    key = jax.random.fold_in(ep.key, tick)
    kn, ke, kp, kd, kl = jax.random.split(key, 5)
    t = tick * dt_s
    lam_t = ep.scale * jnp.exp(ep.drift_per_s * t)
    n = ep.vel_sigma_mps * jax.random.normal(kn, (3,))
    e = ep.over_mean_mps * jax.random.exponential(ke, (3,))
    frame = new_frame(fm, tick)
    # the frame is captured between the previous tick and this one (a camera is not synchronized with the
    # control loop): the true state at the capture instant, linearly interpolated
    w = capture_fraction(fm, tick)
    t_cap = (tick - 1 + w) * dt_s
    cur = jnp.concatenate([pos, vel])
    cap = jnp.where(tick > 0, state.prev + w * (cur - state.prev), cur)
    pos_c, vel_c = cap[0:3], cap[3:6]
    p_meas = pos_c + ep.pos_sigma_m * jax.random.normal(kp, (3,))
    kf_x, kf_p, kf_t = state.kf_x, state.kf_p, state.kf_t
    if fm.filter:
        # the flight VO: positions at the capture times through its constant-velocity filter (metric here:
        # the filter is linear and only q/r matters, so filtering before the 1/λ scaling is the same)
        x1, p1 = kf_update(kf_x, kf_p, p_meas, t_cap - kf_t, fm.kf_q, fm.kf_r)
        upd = frame & (state.drop_left == 0) & (tick > 0)
        kf_x = jnp.where(upd, x1, kf_x)
        kf_p = jnp.where(upd, p1, kf_p)
        kf_t = jnp.where(upd, t_cap, kf_t)
        v_base = kf_x[:, 1]
    else:
        v_base = vel_c
    v_meas = v_base + n + jnp.sign(vel_c) * e
    fresh = jnp.concatenate([p_meas / lam_t, v_meas / lam_t, jnp.ones((1,))])

    # tracking loss: start with probability rate*dt, duration ~ Exp(mean)
    start = (state.drop_left == 0) & (jax.random.uniform(kd) < ep.dropout_rate_per_s * dt_s)
    dur = jnp.ceil(ep.dropout_duration_s * jax.random.exponential(kl) / dt_s).astype(jnp.int32)
    drop_left = jnp.where(start, jnp.maximum(dur, 1), jnp.maximum(state.drop_left - 1, 0))
    lost = drop_left > 0
    held = jnp.where(frame & ~lost, fresh, state.held)
    out = held.at[6].set(jnp.where(lost, 0.0, 1.0))

    L = state.buf.shape[0]
    buf = state.buf.at[tick % L].set(out)
    delayed = buf[(tick - ep.delay_steps) % L]
    # before `delay_steps` ticks have passed the delay line still holds the initial sample
    return (SensingState(buf=buf, held=held, drop_left=drop_left, kf_x=kf_x, kf_p=kf_p, kf_t=kf_t, prev=cur),
            (delayed[0:3], delayed[3:6], delayed[6] > 0.5), lam_t)
