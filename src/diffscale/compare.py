"""The head-to-head harness: the stability law, the altimeter ML scale and the inertial KF on the same episodes.

A rollout wrapper (own ``lax.scan`` around :func:`diffscale.rollout.env_step`, which is not changed): each
tick it re-evaluates the VO model of that tick (:func:`diffscale.sensing.step` is pure, so this is the very
sample the law saw), takes the true mean vertical acceleration over the tick from the state before and after
the step, makes the sensor samples (:mod:`diffscale.sensors`) and feeds the sensor-based estimators
(:mod:`diffscale.scale_estimators`) online. The VO's latency (the episode's ``delay_steps``, which the flight
code is configured with) is removed by delaying the sensor samples the same number of ticks.

The sensor-based estimators are passive: they ride on whatever flight the law flies. Two excitations:

* ``"oscillation"``: the stability law as it flies (its self-induced oscillation excites the others too);
* ``"hover"``: the same episodes with the law's gain frozen at ``k0`` (no rise: ``k_max = k0``; no detection,
  no timeout, so it never switches to RTF):
  a pure hover with velocity damping only; the stability method gives no estimate there by construction.
* ``"maneuver"``: that hover plus a deliberate vertical excitation (:class:`ExcitedLaw`, what a VIO
  initialisation asks the pilot for): an open-loop thrust sinusoid of ``maneuver_accel_mps2`` at
  ``maneuver_freq_hz`` — metric without knowing the scale, because thrust / mass is.

Episodes are the Monte-Carlo stream of :func:`diffscale.scenarios.sample` (same seed, same episodes as
``sweeps/monte_carlo.py``); the law's outputs are :func:`diffscale.rollout.episode_metrics`' unchanged.
"""
from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from . import law as L
from . import rollout, scenarios, sensing, sensors
from . import scale_estimators as se
from .config import ConfigError, LawConfig, ScenarioConfig, _check_number
from .sensor_config import SensorConfig

ESTIMATORS = ("stability", "altimeter_ml", "inertial_kf")
EXCITATIONS = ("oscillation", "hover", "maneuver")


@dataclass(frozen=True)
class EstimatorSettings:
    """Window lengths and the convergence criterion of the sensor-based estimators."""
    ml_interval_s: float = 0.2          # altimeter ML: displacement interval
    kf_half_window_s: float = 0.25      # inertial KF: T (second differences over 2T)
    tol: float = 0.05                   # "estimated" when the relative std of λ̂ falls below this
    kf_scale0: float = 1.0              # KF prior λ (geometric middle of the default 0.3-5 range: ~1.2)
    kf_scale0_sigma: float = 10.0
    maneuver_accel_mps2: float = 1.0    # "maneuver" excitation: vertical acceleration amplitude
    maneuver_freq_hz: float = 0.7        # not a multiple of 1 / (2 kf_half_window_s): no aliasing of the windows

    def __post_init__(self):
        for k in ("ml_interval_s", "kf_half_window_s", "tol", "kf_scale0", "kf_scale0_sigma", "maneuver_accel_mps2",
                  "maneuver_freq_hz"):
            _check_number("estimators", k, getattr(self, k), lo=0.0, lo_open=True)


def hover_law(law: LawConfig) -> LawConfig:
    """The law with its gain frozen at ``k0``: a pure hover (no rise, no detection, no timeout, so no RTF switch)."""
    return dataclasses.replace(law, p_gain=1e-9, k_max=law.k0, timeout_s=1e6, d_thr=1e6)


@dataclass(frozen=True)
class ExcitedLaw:
    """The hard law plus an open-loop vertical sinusoid (a ``law_impl`` of :class:`diffscale.rollout.Env`):
    thrust mode adds ``m A sin(2π f t)`` N, velocity mode ``A / (2π f) sin(2π f t)`` m/s (the same acceleration
    amplitude ``A`` on a velocity-controlled vehicle). The law's own detector never sees the sinusoid."""
    accel_mps2: float
    freq_hz: float

    def init(self, lp, ls, xp, *, pos0=None):
        return L.init(lp, ls, xp, pos0=pos0)

    def estimator_step(self, lp, ls, state, meas, xp):
        new, cmd = L.estimator_step(lp, ls, state, meas, xp)
        w = 2 * np.pi * self.freq_hz
        amp = ls.mass_kg * self.accel_mps2 if ls.control == L.THRUST else self.accel_mps2 / w
        u = xp.clip(cmd.u_z + amp * xp.sin(w * state.t_s), -ls.u_max, ls.u_max)
        return new, cmd._replace(u_z=u)


def _episode(env: rollout.Env, sc: SensorConfig, es: EstimatorSettings, ep, lp):
    dt = env.vehicle.ctrl_dt_s
    s0 = rollout.env_init(env, ep, lp)
    sp = sensors.draw(sc, ep.key)
    L = env.max_delay + 2
    z_vo0 = s0.sens.held[2]
    sst0 = sensors.init(sp, s0.qpos[2])
    buf0 = jnp.zeros((L, 4), jnp.float32)
    m_ml = max(1, int(round(es.ml_interval_s / dt)))
    kst = se.KFStatic(half_ticks=max(1, int(round(es.kf_half_window_s / dt))), dt_s=dt,
                      accel_density=sp.accel_density, vo_sigma=ep.pos_sigma_m / ep.scale, scale0=es.kf_scale0,
                      scale0_sigma=es.kf_scale0_sigma, q_bias=sp.bias_walk ** 2 + 1e-12, tol=es.tol)
    sig_x = jnp.maximum(ep.pos_sigma_m / ep.scale, 1e-9)        # the VO's own height noise, VO units
    sig_y = jnp.maximum(sp.alt_sigma_m, 1e-9)
    carry0 = (s0, sst0, buf0, se.ml_init(z_vo0, s0.qpos[2], jnp), se.kf_init(kst, z_vo0, jnp))

    def body(c, _):
        s, sst, buf, ml, kf = c
        t = s.tick
        _, (p_vo, _v, vo_ok), _ = sensing.step(ep, s.sens, t, s.qpos[0:3], s.qvel[0:3], dt_s=dt, fm=env.fm)
        s1, _ = rollout.env_step(env, ep, lp, s)
        acc_true = (s1.qvel[2] - s.qvel[2]) / dt
        sst, (acc, acc_ok, h, h_ok) = sensors.step(sc, sp, sst, t, s.qpos[2], acc_true, dt_s=dt)
        buf = buf.at[t % L].set(jnp.stack([h, h_ok.astype(jnp.float32), acc, acc_ok.astype(jnp.float32)]))
        d = ep.delay_steps
        alt_row = buf[(t - d) % L]
        acc_row = buf[(t - d - 1) % L]
        ok_time = t - d - 1 >= 0
        t_s = (t + 1) * dt
        if sc.altimeter is not None:
            ml = se.ml_update(ml, p_vo[2], vo_ok & ok_time, alt_row[0], (alt_row[1] > 0.5) & ok_time, t_s,
                              interval_ticks=m_ml, sigma_x=sig_x, sigma_y=sig_y, tol=es.tol, xp=jnp)
        if sc.imu is not None:
            kf = se.kf_update(kst, kf, p_vo[2], vo_ok & ok_time, acc_row[2], (acc_row[3] > 0.5) & ok_time, t_s,
                              xp=jnp)
        return (s1, sst, buf, ml, kf), None

    (s, _, _, ml, kf), _ = jax.lax.scan(body, carry0, None, length=env.n_steps)
    out = rollout.episode_metrics(env, ep, lp, s)
    lam = ep.scale
    crashed = out["crashed"]
    res = {k: out[k] for k in ("scale", "delay_steps", "scene_distance_m", "vel_sigma_mps", "crashed")}
    res.update(pos_sigma_m=ep.pos_sigma_m, accel_density=sp.accel_density, alt_sigma_m=sp.alt_sigma_m,
               peak_amp_m=out["peak_amp_m"])
    res.update(stability_scale_est=out["scale_est"], stability_t_est_s=out["t_est_s"],
               stability_estimated=out["estimated"])
    res.update(altimeter_ml_scale_est=ml.est_at_t, altimeter_ml_t_est_s=ml.t_est_s,
               altimeter_ml_estimated=jnp.isfinite(ml.t_est_s) & ~crashed, altimeter_ml_final=ml.scale,
               altimeter_ml_intervals=ml.n)
    res.update(inertial_kf_scale_est=kf.est_at_t, inertial_kf_t_est_s=kf.t_est_s,
               inertial_kf_estimated=jnp.isfinite(kf.t_est_s) & ~crashed, inertial_kf_final=se.kf_scale(kst, kf, jnp),
               inertial_kf_rel_sd=jnp.sqrt(jnp.maximum(kf.P[0], 0.0)) / jnp.abs(kf.theta[0]),
               inertial_kf_excitation=kf.sxx * lam * lam,        # Σ (metric second difference)² m²
               inertial_kf_required_excitation=se.kf_required_excitation(kst, lam) * lam * lam)
    for name in ESTIMATORS:
        res[f"{name}_scale_error"] = res[f"{name}_scale_est"] / lam - 1.0
    return res


@functools.lru_cache(maxsize=8)
def _batched(env: rollout.Env, sc: SensorConfig, es: EstimatorSettings, per_episode_params: bool = False):
    rollout.materialize(env)
    return jax.jit(jax.vmap(lambda ep, lp: _episode(env, sc, es, ep, lp),
                            in_axes=(0, 0 if per_episode_params else None)))


def episode_law_params(law: LawConfig, delay_steps, alpha_by_delay) -> L.LawParams:
    """The law's parameters per episode with each episode's own α(N) (a delay-aware calibration's table,
    indexed by the episode's delay in ticks), as :func:`diffscale.montecarlo.evaluate` builds them."""
    tab = np.asarray(alpha_by_delay, float)
    d = np.asarray(delay_steps, int)
    if d.max() >= len(tab):
        raise ConfigError(f"alpha_by_delay: delay_steps up to {int(d.max())}, the table covers 0..{len(tab) - 1}")
    base = L.params_from_config(law)
    lp = L.LawParams(*[np.full(d.shape, float(v)) for v in base])._replace(alpha=tab[d])
    return L.LawParams(*[jnp.asarray(v, jnp.float32) for v in lp])


def evaluate(scenario: ScenarioConfig, law: LawConfig, sc: SensorConfig, es: EstimatorSettings, *,
             episodes: int, seed: int, excitation: str = "oscillation", start: int = 0,
             chunk_size: int = 256, progress=None, alpha_by_delay=None) -> dict:
    """Per-episode results of every estimator (numpy; keys ``<estimator>_scale_error`` ...).

    ``alpha_by_delay``: a delay-aware calibration's α(N) table (``info["alpha_by_delay"]`` of
    :func:`diffscale.montecarlo.resolve_law`, e.g. the shipped envelope law): each episode's stability law then
    uses the α of its own delay, as :func:`diffscale.montecarlo.evaluate` does."""
    if excitation not in EXCITATIONS:
        raise ConfigError(f"excitation = {excitation!r}: expected one of {list(EXCITATIONS)}")
    if sc.altimeter is not None and sc.altimeter.rate_hz > scenario.rate_hz:
        raise ConfigError(f"altimeter.rate_hz = {sc.altimeter.rate_hz!r}: expected <= scenarios.rate_hz "
                          f"({scenario.rate_hz:g})")
    law_x = law if excitation == "oscillation" else hover_law(law)
    impl = ExcitedLaw(es.maneuver_accel_mps2, es.maneuver_freq_hz) if excitation == "maneuver" else None
    env = rollout.make_env(scenario, law_x, law_impl=impl)
    lp = rollout.law_params(law_x)
    fn = _batched(env, sc, es, alpha_by_delay is not None)
    outs = []
    for lo in range(start, start + episodes, chunk_size):
        n = min(chunk_size, start + episodes - lo)
        # every chunk has the same shape (one compile): the last is filled with the stream's next episodes,
        # dropped after (an episode's draws do not depend on the batch)
        ep = scenarios.sample(scenario, seed, min(chunk_size, episodes), start=lo)
        lp_ep = lp if alpha_by_delay is None else episode_law_params(law_x, ep.delay_steps, alpha_by_delay)
        outs.append(jax.tree.map(lambda x: np.asarray(x)[:n], fn(ep, lp_ep)))
        if progress is not None:
            progress(n)
    res = {k: np.concatenate([o[k] for o in outs]) for k in outs[0]}
    if excitation != "oscillation":      # the stability method needs its own oscillation: no estimate here
        res["stability_estimated"] = np.zeros_like(res["stability_estimated"])
        res["stability_scale_est"] = np.full_like(res["stability_scale_est"], np.nan)
        res["stability_scale_error"] = np.full_like(res["stability_scale_error"], np.nan)
        res["stability_t_est_s"] = np.full_like(res["stability_t_est_s"], np.nan)
    res["excitation"] = np.full(len(res["scale"]), EXCITATIONS.index(excitation), np.int32)
    return res


def summarize_estimator(res: dict, name: str, *, seed: int = 0) -> dict:
    """Headline statistics of one estimator; no estimate (or a crash) counts as a failure."""
    from .montecarlo import bootstrap_median
    n = len(res["scale"])
    ok = res[f"{name}_estimated"].astype(bool) & np.isfinite(res[f"{name}_scale_error"])
    err = np.abs(res[f"{name}_scale_error"][ok])
    t = res[f"{name}_t_est_s"][ok]
    q = lambda a, p: float(np.percentile(a, p)) if len(a) else float("nan")
    ci = lambda a: list(bootstrap_median(a, seed=seed)) if len(a) >= 2 else [float("nan")] * 2
    return {"episodes": int(n), "valid_episodes": int(ok.sum()),
            "failure_rate": float(1.0 - ok.mean()) if n else float("nan"),
            "median_abs_scale_error": q(err, 50), "median_abs_scale_error_ci95": ci(err),
            "p90_abs_scale_error": q(err, 90), "mean_abs_scale_error": float(err.mean()) if len(err) else float("nan"),
            "median_scale_error": q(res[f"{name}_scale_error"][ok], 50),
            "median_t_est_s": q(t, 50), "median_t_est_s_ci95": ci(t)}
