"""Side-by-side throughput benchmark: MJX closed loop vs ``mujoco.rollout`` vs a pure-JAX linear model.

An *env-step* is one control tick (``ctrl_dt_s``) with all its physics substeps. Rows:

* ``mjx_forward``: the full closed loop of :mod:`diffscale.rollout` (physics + VO model + detector +
  law + horizontal control), ``jit(vmap(scan))``, episodes of ``duration_s``; compile time separate.
* ``grad_analytic`` / ``grad_mjx``: forward + backward of the tuning objective (surrogate law,
  ``jax.checkpoint`` over time chunks) and the device's peak memory; the physics step's backward pass
  by the closed-form free body (:mod:`diffscale.freebody`) or by autodiff through ``mjx.step``.
* ``mujoco_rollout``: the same MJCF stepped open-loop by MuJoCo's multithreaded C ``rollout`` on all
  CPU cores (same horizon in physics steps, constant hover controls) — the CPU peer.
* ``linear_jax``: the linearized vertical model of :mod:`diffscale.theory` (double integrator, delay,
  P-control on unscaled velocity, noise) in pure JAX — an upper bound for what the GPU can do.
"""
from __future__ import annotations

import dataclasses
import os
import platform
import time

import numpy as np


def _block(x):
    import jax
    return jax.tree.map(lambda a: a.block_until_ready() if hasattr(a, "block_until_ready") else a, x)


def device_info() -> dict:
    import jax
    import mujoco
    d = jax.devices()[0]
    return {"platform": d.platform, "device_kind": getattr(d, "device_kind", str(d)), "device_count": jax.device_count(),
            "jax": jax.__version__, "mujoco": mujoco.__version__, "python": platform.python_version(),
            "cpu_count": os.cpu_count()}


def peak_memory_bytes() -> int | None:
    import jax
    try:
        stats = jax.devices()[0].memory_stats() or {}
    except Exception:  # CPU backends may not implement it
        return None
    return stats.get("peak_bytes_in_use")


def mjx_forward(scenario, law, batch: int, *, devices=None, repeats: int = 2, vehicle=None,
                scan_unroll: int = 1, env=None) -> dict:
    """Closed-loop MJX rollouts of ``batch`` episodes: compile time and steady-state throughput.
    ``env``: a prepared :class:`~diffscale.rollout.Env` (e.g. a model variant) instead of building one
    from ``scenario``, ``law``, ``vehicle`` and ``scan_unroll``; episodes are sampled from ``scenario``."""
    import jax
    from . import rollout, scenarios
    if env is None:
        env = rollout.make_env(scenario, law, vehicle=vehicle, scan_unroll=scan_unroll)
    env = rollout.materialize(env)
    devices = list(devices) if devices is not None else jax.local_devices()
    ep = scenarios.sample(scenario, 0, batch)
    lp = rollout.law_params(law)
    axes = tuple(rollout._law_axes(lp))
    fn = rollout._batched_fn(env, axes, False, tuple(devices))
    nd = len(devices)
    ep, lp = rollout.place_chunk(ep, lp, axes, devices, 0, batch, batch + (-batch % (nd * rollout.LANE)))
    t0 = time.perf_counter()
    compiled = fn.lower(ep, lp).compile()
    t_compile = time.perf_counter() - t0
    _block(compiled(ep, lp))                       # warm-up (first execution)
    times = []
    out = None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = _block(compiled(ep, lp))
        times.append(time.perf_counter() - t0)
    t = min(times)
    steps = batch * env.n_steps
    return {"row": "mjx_forward", "batch": batch, "devices": nd, "horizon_steps": env.n_steps,
            "n_substeps": env.vehicle.n_substeps, "scan_unroll": env.scan_unroll, "compile_s": t_compile, "run_s": t,
            "env_steps_per_s": steps / t, "episodes_per_s": batch / t,
            "out": {k: np.asarray(v)[:batch] for k, v in out.items()}}


def mjx_gradient(scenario, law, batch: int, *, remat_ticks: int = 300, temp: float = 0.1, vehicle=None,
                 physics_grad: str = "analytic") -> dict:
    """Forward + backward of the tuning objective (surrogate law) over ``batch`` episodes.
    ``physics_grad``: the physics step's backward pass (``rollout.Env.physics_grad``)."""
    import jax.numpy as jnp
    from . import rollout, scenarios, tune
    from .surrogate import SurrogateLaw
    tc = tune.TuneConfig(remat_ticks=remat_ticks)
    env = rollout.materialize(rollout.make_env(scenario, law, vehicle=vehicle,
                                               law_impl=SurrogateLaw("soft", temp), physics_grad=physics_grad))
    space = tune.make_space(scenario, law, tc)
    g = tune._grad_fn(env, space, tc.weights, scenario.duration_s, remat_ticks)
    ep = scenarios.sample(scenario, 1, batch)
    theta = jnp.asarray(space.theta0(law), jnp.float32)
    t0 = time.perf_counter()
    compiled = g.lower(theta, ep, temp).compile()
    t_compile = time.perf_counter() - t0
    _block(compiled(theta, ep, temp))
    t0 = time.perf_counter()
    (val, _), grad = _block(compiled(theta, ep, temp))
    t = time.perf_counter() - t0
    mem = None
    try:
        mem = compiled.memory_analysis()
        mem = int(mem.temp_size_in_bytes + mem.argument_size_in_bytes + mem.output_size_in_bytes)
    except Exception:
        mem = None
    steps = batch * env.n_steps
    return {"row": f"grad_{physics_grad}", "physics_grad": physics_grad, "batch": batch, "devices": 1,
            "horizon_steps": env.n_steps,
            "remat_ticks": remat_ticks, "compile_s": t_compile, "run_s": t, "env_steps_per_s": steps / t,
            "episodes_per_s": batch / t, "peak_bytes": peak_memory_bytes(), "compiled_bytes": mem,
            "objective": float(val), "grad_finite": bool(np.all(np.isfinite(np.asarray(grad))))}


def mujoco_rollout(vehicle, batch: int, horizon_ctrl_steps: int, *, nthread: int | None = None) -> dict:
    """The same MJCF stepped open-loop by ``mujoco.rollout`` on ``nthread`` CPU threads."""
    import mujoco
    from mujoco import rollout as mjr
    from .vehicle import mjcf
    m = mujoco.MjModel.from_xml_string(mjcf(vehicle))
    nthread = nthread or os.cpu_count() or 1
    datas = [mujoco.MjData(m) for _ in range(nthread)]
    nstep = horizon_ctrl_steps * vehicle.n_substeps
    d = mujoco.MjData(m)
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    state0 = np.zeros((1, mujoco.mj_stateSize(m, spec)))
    mujoco.mj_getState(m, d, state0[0], spec)
    ctrl = np.full((1, 1, m.nu), vehicle.mass_kg * 9.81 / 4)
    state = np.empty((batch, nstep, state0.shape[1]))
    sens = np.empty((batch, nstep, max(m.nsensordata, 0)))
    t0 = time.perf_counter()
    with mjr.Rollout(nthread=nthread) as r:
        r.rollout(m, datas, np.repeat(state0, batch, 0), ctrl, nstep=nstep, state=state, sensordata=sens)
    t = time.perf_counter() - t0
    return {"row": "mujoco_rollout", "batch": batch, "threads": nthread, "horizon_steps": horizon_ctrl_steps,
            "n_substeps": vehicle.n_substeps, "run_s": t, "env_steps_per_s": batch * horizon_ctrl_steps / t,
            "episodes_per_s": batch / t}


def linear_jax(mass_kg: float, ts_s: float, batch: int, horizon: int, *, delay: int = 4) -> dict:
    """Pure-JAX linear vertical loop (eq. 15 plant, P-control on unscaled velocity, noise)."""
    import jax
    import jax.numpy as jnp
    key = jax.random.PRNGKey(0)
    lam = jnp.exp(jax.random.uniform(key, (batch,), minval=np.log(0.3), maxval=np.log(5.0)))
    k = 10.0 * lam

    def episode(lam, k, key):
        def step(c, i):
            v, buf = c
            y = buf[(i - delay) % (delay + 1)]
            u = -k * y
            v = v + ts_s * u / mass_kg
            n = 0.02 * jax.random.normal(jax.random.fold_in(key, i))
            buf = buf.at[i % (delay + 1)].set((v + n) / lam)
            return (v, buf), None
        (v, _), _ = jax.lax.scan(step, (jnp.float32(0.01), jnp.zeros(delay + 1)), jnp.arange(horizon))
        return v
    keys = jax.random.split(key, batch)
    f = jax.jit(jax.vmap(episode))
    t0 = time.perf_counter()
    c = f.lower(lam, k, keys).compile()
    tc = time.perf_counter() - t0
    _block(c(lam, k, keys))
    t0 = time.perf_counter()
    _block(c(lam, k, keys))
    t = time.perf_counter() - t0
    return {"row": "linear_jax", "batch": batch, "horizon_steps": horizon, "compile_s": tc, "run_s": t,
            "env_steps_per_s": batch * horizon / t, "episodes_per_s": batch / t}


def format_table(rows: list[dict], ref: float | None) -> str:
    head = f"{'row':<16}{'batch':>8}{'dev':>5}{'compile s':>11}{'run s':>9}{'Menv-steps/s':>14}{'episodes/s':>12}" \
           f"{'x rollout':>11}{'peak GiB':>10}"
    lines = [head, "-" * len(head)]
    for r in rows:
        ratio = r["env_steps_per_s"] / ref if ref else float("nan")
        peak = r.get("peak_bytes")
        lines.append(f"{r['row']:<16}{r['batch']:>8}{r.get('devices', r.get('threads', 1)):>5}"
                     f"{r.get('compile_s', float('nan')):>11.1f}{r['run_s']:>9.3f}{r['env_steps_per_s'] / 1e6:>14.2f}"
                     f"{r['episodes_per_s']:>12.1f}{ratio:>11.1f}"
                     f"{(peak / 2**30 if peak else float('nan')):>10.2f}")
    return "\n".join(lines)


def scenario_for(duration_s: float, **kw):
    from .config import ScenarioConfig
    return dataclasses.replace(ScenarioConfig(), duration_s=duration_s, **kw)


def vehicle_with_substeps(scenario, substeps: int | None):
    v = scenario.vehicle_config()
    if not substeps:
        return v
    return dataclasses.replace(v, sim_dt_s=v.ctrl_dt_s / substeps)
