"""ScenarioConfig → per-episode draws (pure, seeded).

:func:`sample` turns a distribution and a PRNG key into an :class:`EpisodeParams` pytree of arrays
with a leading episode axis. One line per distribution; the same key gives the same episodes on any
device count or batch split (each episode's draws come from ``fold_in(key, episode_index)``).
"""
from __future__ import annotations

import functools
from typing import NamedTuple

import numpy as np

from .config import ScenarioConfig


class EpisodeParams(NamedTuple):
    scale: object                 # λ (world units per VO unit)
    delay_steps: object           # int, measurement delay in control ticks
    scene_distance_m: object
    vel_sigma_mps: object         # symmetric metric VO velocity noise (1-sigma)
    over_mean_mps: object         # mean of the one-sided over-estimation term
    pos_sigma_m: object           # metric VO position noise (1-sigma)
    dropout_rate_per_s: object
    dropout_duration_s: object
    drift_per_s: object           # relative scale drift rate: λ(t) = λ exp(drift t)
    wind_mps: object              # [3] mean wind
    gust_mps: object              # 1-sigma gust per axis
    v0_mps: object                # [3] initial velocity disturbance
    p0_offset_m: object           # [3] initial displacement from the hover setpoint
    key: object                   # [2] uint32, the episode's own noise stream


def noise_at_distance(cfg: ScenarioConfig, d, xp=np):
    """(vel_sigma, over_mean, dropout_rate, dropout_duration) at scene distance ``d`` (array)."""
    t = cfg.vo_noise
    if t is not None:
        interp = lambda col: xp.interp(d, xp.asarray(np.array(t.distance_m)), xp.asarray(np.array(col)))
        return (interp(t.velocity_sigma_mps), interp(t.overestimation_mps), interp(t.dropout_rate_per_s),
                interp(t.dropout_duration_s))
    rel = d / 2.0
    return (cfg.vo_velocity_noise_mps * rel ** cfg.noise_distance_exponent,
            cfg.vo_overestimation_mps * rel ** cfg.overestimation_distance_exponent,
            cfg.dropout_rate_per_s + 0.0 * d, cfg.dropout_duration_s + 0.0 * d)


def position_sigma_at_distance(cfg: ScenarioConfig, d, xp=np):
    """Metric VO position noise (1-sigma) at scene distance ``d``: the identified ``[vo_noise]`` column when the
    table has one, else ``vo_position_noise_m`` growing with the distance like the velocity noise."""
    t = cfg.vo_noise
    if t is not None and t.position_sigma_m:
        return xp.interp(d, xp.asarray(np.array(t.distance_m)), xp.asarray(np.array(t.position_sigma_m)))
    return cfg.vo_position_noise_m * (d / 2.0) ** cfg.noise_distance_exponent


#: ScenarioConfig fields the draw uses only as numbers (ranges and levels): arguments of the compiled draw, so
#: distributions that differ only in them share one program (the tuning job's wide-delay comparison and noise tail
#: draw with its envelope's). Everything else (the VO noise table, the distance exponents, which are powers, whether
#: a noise factor is drawn at all) is the program's structure
DRAW_NUMBERS = ("scale", "delay_steps", "scene_distance_m", "vo_noise_factor", "scale_drift_per_min", "wind_mps",
                "vertical_wind_mps", "gust_mps", "initial_velocity_mps", "initial_offset_m")


def draw_numbers(cfg: ScenarioConfig) -> dict:
    """:data:`DRAW_NUMBERS` of ``cfg`` as the arrays the compiled draw takes (logs of the log-uniform ranges)."""
    f32 = lambda *v: np.asarray(v, np.float32)                                       # noqa: E731
    (s_lo, s_hi), (f_lo, f_hi) = cfg.scale, cfg.vo_noise_factor
    return {"log_scale": f32(np.log(s_lo), np.log(s_hi)),
            "delay_steps": np.asarray([cfg.delay_steps[0], cfg.delay_steps[1] + 1], np.int32),
            "scene_distance_m": f32(*cfg.scene_distance_m), "log_vo_noise_factor": f32(np.log(f_lo), np.log(f_hi)),
            "scale_drift_per_min": f32(*cfg.scale_drift_per_min), "wind_mps": f32(*cfg.wind_mps),
            "vertical_wind_mps": f32(*cfg.vertical_wind_mps), "gust_mps": f32(cfg.gust_mps)[0],
            "initial_velocity_mps": f32(cfg.initial_velocity_mps)[0],
            "initial_offset_m": f32(cfg.initial_offset_m)[0]}


def _one(cfg: ScenarioConfig, key, num: dict | None = None) -> EpisodeParams:
    """One episode's draws; ``num``: :func:`draw_numbers` (traced), else ``cfg``'s own."""
    import jax
    import jax.numpy as jnp
    num = draw_numbers(cfg) if num is None else num
    ks = jax.random.split(key, 10)
    k_off = jax.random.fold_in(key, 11)
    u = lambda k, lo_hi: jax.random.uniform(k, (), minval=lo_hi[0], maxval=lo_hi[1])
    scale = jnp.exp(u(ks[0], num["log_scale"]))                                       # log-uniform λ
    delay = jax.random.randint(ks[1], (), num["delay_steps"][0], num["delay_steps"][1])
    extra = 0 if cfg.vo_noise is None else int(round(cfg.vo_noise.latency_s * cfg.rate_hz))
    dist = u(ks[2], num["scene_distance_m"])                                          # uniform
    vel_sigma, over, drop_rate, drop_dur = noise_at_distance(cfg, dist, jnp)
    pos_sigma = position_sigma_at_distance(cfg, dist, jnp)
    if _draws_noise_factor(cfg):      # another VO's noise level (the stream of older files unchanged)
        f = jnp.exp(u(ks[9], num["log_vo_noise_factor"]))
        vel_sigma, over, pos_sigma = f * vel_sigma, f * over, f * pos_sigma
    drift = u(ks[3], num["scale_drift_per_min"]) / 60.0
    wspeed = u(ks[4], num["wind_mps"])
    wdir = jax.random.uniform(ks[5], (), minval=0.0, maxval=2 * np.pi)
    wz = u(ks[6], num["vertical_wind_mps"])
    wind = jnp.stack([wspeed * jnp.cos(wdir), wspeed * jnp.sin(wdir), wz])
    v0 = num["initial_velocity_mps"] * jax.random.normal(ks[7], (3,))
    return EpisodeParams(
        scale=scale, delay_steps=delay + extra, scene_distance_m=dist, vel_sigma_mps=vel_sigma,
        over_mean_mps=over, pos_sigma_m=pos_sigma, dropout_rate_per_s=drop_rate,
        dropout_duration_s=drop_dur, drift_per_s=drift, wind_mps=wind,
        gust_mps=jnp.asarray(num["gust_mps"], jnp.float32), v0_mps=v0,
        p0_offset_m=num["initial_offset_m"] * jax.random.normal(k_off, (3,)),
        key=ks[8])


def _draws_noise_factor(cfg: ScenarioConfig) -> bool:
    return tuple(cfg.vo_noise_factor) != (1.0, 1.0)


def max_delay_steps(cfg: ScenarioConfig) -> int:
    extra = 0 if cfg.vo_noise is None else int(round(cfg.vo_noise.latency_s * cfg.rate_hz))
    return int(cfg.delay_steps[1]) + extra


#: episodes per compiled draw: every batch size is drawn in blocks of this many (the last one cut), so each
#: distribution compiles its draw once whatever the sizes a job asks for (the GPU tuning job asked for 7 sizes:
#: 7 compiles, 20 s of its 430 s)
SAMPLE_BLOCK = 1024


def sample(cfg: ScenarioConfig, seed: int, n: int, start: int = 0) -> EpisodeParams:
    """Episodes ``start .. start+n-1`` of the stream given by ``seed`` (independent of batching: episode i depends
    only on (seed, i))."""
    import jax
    import jax.numpy as jnp
    draw, key, num = _sampler(draw_structure(cfg)), jax.random.PRNGKey(seed), draw_numbers(cfg)
    if n <= 0:
        return draw(key, jnp.arange(start, start + n), num)
    blocks = []
    for b0 in range(start, start + n, SAMPLE_BLOCK):
        m = min(SAMPLE_BLOCK, start + n - b0)
        out = draw(key, jnp.arange(b0, b0 + SAMPLE_BLOCK), num)
        blocks.append(out if m == SAMPLE_BLOCK else jax.tree_util.tree_map(lambda x: x[:m], out))
    if len(blocks) == 1:
        return blocks[0]
    return jax.tree_util.tree_map(lambda *xs: jnp.concatenate(xs), *blocks)


def draw_structure(cfg: ScenarioConfig) -> ScenarioConfig:
    """``cfg`` with :data:`DRAW_NUMBERS` at fixed values (the ones that keep its structure): the key of its compiled
    draw, which takes the numbers as arguments."""
    import dataclasses
    ref = ScenarioConfig()
    keep = {k: getattr(ref, k) for k in DRAW_NUMBERS}
    keep["vo_noise_factor"] = (1.0, 2.0) if _draws_noise_factor(cfg) else (1.0, 1.0)
    return dataclasses.replace(cfg, **keep)


@functools.lru_cache(maxsize=32)
def _sampler(cfg: ScenarioConfig):
    """The jitted draw of one distribution structure (:func:`draw_structure`; called with :data:`SAMPLE_BLOCK`
    indices and :func:`draw_numbers`): a fresh ``jit`` per :func:`sample` call recompiled every time (0.1-2 s a call
    on this 2-core CPU depending on its load; the tuning job draws a block per CMA-ES generation, random-search block
    and gradient iteration)."""
    import jax

    def draw(base, idx, num):
        keys = jax.vmap(lambda i: jax.random.fold_in(base, i))(idx)
        return jax.vmap(lambda k: _one(cfg, k, num))(keys)
    return jax.jit(draw)


def with_overrides(ep: EpisodeParams, **values) -> EpisodeParams:
    """Replace fields by constants broadcast to the batch (e.g. a fixed delay for a study)."""
    import jax.numpy as jnp
    rep = {}
    for k, v in values.items():
        old = getattr(ep, k)
        rep[k] = jnp.broadcast_to(jnp.asarray(v, dtype=old.dtype), old.shape)
    return ep._replace(**rep)
