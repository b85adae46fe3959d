"""Accelerometer and altimeter models (JAX, one vehicle), the sensor side of :mod:`diffscale.sensing`.

Per episode (:func:`draw`) a sensor grade is drawn from :mod:`diffscale.sensor_config`'s ranges; per tick
(:func:`step`) a sample is made from the true state. Random numbers come from the episode key's own
stream ``fold_in(ep.key, SENSOR_STREAM)`` (per tick ``fold_in(that, tick)``), an index no tick reaches, so
the VO, gust and law streams (``fold_in(ep.key, tick)``) are untouched: enabling a sensor changes no
existing number.

* accelerometer: ``f = ā_z + g + b + n`` where ``ā_z = (v_z(t+T_s) − v_z(t)) / T_s`` is the exact mean
  vertical acceleration over the control tick (the finite difference of MJX's velocity across the tick's
  physics substeps), ``n ~ N(0, N² / T_s)``, ``b ← b + σ_b √T_s ξ``. Sampled at the control rate.
* altimeter: ``h = z(t) + b_h + n`` at ``rate_hz`` (held in between, as VO frames are), a sample lost
  with probability ``dropout_prob`` (held, invalid).
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .sensor_config import SensorConfig

SENSOR_STREAM = 0x5E550018          # fold_in index of the sensors' stream (ticks never reach it)
G_NOMINAL = 9.81


class SensorParams(NamedTuple):
    accel_density: object       # m/s²/√Hz
    bias_walk: object           # m/s³/√Hz
    bias0_mps2: object
    alt_sigma_m: object
    key: object


class SensorState(NamedTuple):
    bias: jax.Array
    alt_bias: jax.Array
    alt_held: jax.Array
    alt_valid: jax.Array


def _log_uniform(k, lo_hi):
    lo, hi = lo_hi
    return jnp.exp(jax.random.uniform(k, (), minval=np.log(lo), maxval=np.log(hi)))


def draw(sc: SensorConfig, ep_key) -> SensorParams:
    """One episode's sensor grade (works on one key; vmap for a batch)."""
    key = jax.random.fold_in(ep_key, SENSOR_STREAM)
    ks = jax.random.split(key, 4)
    f0 = jnp.float32(0.0)
    if sc.imu is not None:
        dens = _log_uniform(ks[0], sc.imu.accel_noise_density_mps2_per_sqrt_hz)
        walk = _log_uniform(ks[1], sc.imu.accel_bias_walk_mps3_per_sqrt_hz)
        b0 = sc.imu.accel_bias_initial_mps2 * jax.random.normal(ks[2], ())
    else:
        dens = walk = b0 = f0
    if sc.altimeter is not None:
        lo, hi = sc.altimeter.noise_m
        alt_sigma = jax.random.uniform(ks[3], (), minval=lo, maxval=hi)
    else:
        alt_sigma = f0
    return SensorParams(accel_density=dens, bias_walk=walk, bias0_mps2=b0, alt_sigma_m=alt_sigma, key=key)


def init(sp: SensorParams, z0) -> SensorState:
    return SensorState(bias=jnp.asarray(sp.bias0_mps2, jnp.float32), alt_bias=jnp.float32(0.0),
                       alt_held=jnp.asarray(z0, jnp.float32), alt_valid=jnp.asarray(False))


def step(sc: SensorConfig, sp: SensorParams, st: SensorState, tick, z, accel_z, *, dt_s: float):
    """Samples of tick ``tick``: ``(state, (f_z − g_nominal, accel_valid, h, h_valid))``; ``z`` the true height
    at the tick's start, ``accel_z`` the true mean vertical acceleration over the tick."""
    k = jax.random.fold_in(sp.key, tick)
    kn, kb, ka, kh, kd = jax.random.split(k, 5)
    acc, acc_ok = jnp.float32(0.0), jnp.asarray(False)
    bias = st.bias
    if sc.imu is not None:
        f = accel_z + sc.imu.gravity_mps2 + st.bias + sp.accel_density / np.sqrt(dt_s) * jax.random.normal(kn, ())
        acc, acc_ok = f - G_NOMINAL, jnp.asarray(True)
        bias = st.bias + sp.bias_walk * np.sqrt(dt_s) * jax.random.normal(kb, ())
    held, valid, alt_bias = st.alt_held, st.alt_valid, st.alt_bias
    if sc.altimeter is not None:
        a = sc.altimeter
        r = a.rate_hz * dt_s                       # samples per tick (<= 1)
        fr = lambda t: jnp.floor(t * r + 1e-6)
        new = (tick == 0) | (fr(tick) > fr(tick - 1)) if r < 1.0 else jnp.asarray(True)
        h = z + st.alt_bias + sp.alt_sigma_m * jax.random.normal(kh, ())
        lost = jax.random.uniform(kd) < a.dropout_prob
        held = jnp.where(new & ~lost, h, held)
        valid = jnp.where(new, ~lost, valid)
        alt_bias = st.alt_bias + a.bias_walk_m_per_sqrt_s * np.sqrt(dt_s) * jax.random.normal(ka, ())
    return SensorState(bias=bias, alt_bias=alt_bias, alt_held=held, alt_valid=valid), (acc, acc_ok, held, valid)
