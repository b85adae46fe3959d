"""Batched closed-loop rollouts: one vehicle's pure step, ``lax.scan`` over time, ``vmap`` over episodes,
the episode batch sharded over all local devices and streamed in chunks.

The closed loop of one control tick (:func:`env_step`):
true state → VO measurement model (:mod:`sensing`) → estimator law (:mod:`law`) → autopilot and
MJX physics substeps (:mod:`vehicle`) → per-episode metric accumulators.

Only ``qpos``, ``qvel`` and ``act`` of ``mjx.Data`` are carried between ticks; the rest of ``Data`` is
a constant template that ``mjx.step`` recomputes (contacts are off, so there is no warm start to keep).
"""
from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import law as L
from . import sensing
from .config import LawConfig, ScenarioConfig, VehicleConfig
from .scenarios import EpisodeParams, max_delay_steps
from .vehicle import VehicleStatic, autopilot, drag_force, mjcf, vehicle_static

GUST_TAU_S = 1.0
LANE = 16          # episodes per device are padded to a multiple of this (see run_batch)


class Metrics(NamedTuple):
    z_ema: jax.Array        # 1-s running mean of height (to measure oscillation about it)
    peak_amp: jax.Array     # max |z - z_ema| while adapting, m
    max_drift: jax.Array    # max squared horizontal distance from the start while adapting, m²
    rtf_sq: jax.Array       # Σ |p - setpoint|² in RTF after the settling time
    rtf_n: jax.Array
    crashed: jax.Array
    t_rtf: jax.Array        # time in RTF so far


class EnvState(NamedTuple):
    qpos: jax.Array
    qvel: jax.Array
    act: jax.Array
    gust: jax.Array
    sens: sensing.SensingState
    law: L.LawState
    met: Metrics
    tick: jax.Array


@dataclass(frozen=True)
class Env:
    """Everything fixed for a batch of rollouts. Build with :func:`make_env`; hashable."""
    scenario: ScenarioConfig
    vehicle: VehicleConfig
    law_cfg: LawConfig
    n_steps: int
    # estimator implementation: an object with ``init`` and ``estimator_step`` of :mod:`law`'s
    # signatures and a state with LawState's fields (e.g. diffscale.surrogate.SurrogateLaw);
    # None = the hard law. Must be hashable.
    law_impl: object = None
    # ticks per iteration of the time loop (lax.scan's ``unroll``): fewer loop iterations on GPU, at
    # the price of compile time. XLA may fuse the unrolled ticks differently, so float32 results can
    # differ in rounding (and a trajectory on a detection threshold can flip); sweeps/profile_step.py
    # measures speed and agreement
    scan_unroll: int = 1
    # reverse-mode derivative of the physics step: "analytic" differentiates the closed-form free-body
    # step that mjx.step computes for this MJCF (diffscale.freebody; forward is still mjx.step),
    # "mjx" autodiffs through mjx.step itself. Forward results are identical; gradients agree to float32
    # rounding (tests/test_freebody.py)
    physics_grad: str = "analytic"
    # ticks of delay the sensing delay line holds at least (0: the scenario's longest delay). A longer line gives
    # the same results (a ring buffer read at the episode's own delay), so one compiled program serves episodes of
    # several delay ranges (the tuning job's wide-delay comparison runs on its evaluation environment)
    delay_line: int = 0

    @property
    def law(self):
        return L if self.law_impl is None else self.law_impl

    @functools.cached_property
    def vs(self) -> VehicleStatic:
        return vehicle_static(self.vehicle, self.scenario.control)

    @functools.cached_property
    def ls(self) -> L.LawStatic:
        v = self.vehicle
        return L.static_from_config(self.law_cfg, control=self.scenario.control, dt_s=v.ctrl_dt_s,
                                    mass_kg=v.mass_kg, max_thrust_n=4 * v.max_thrust_per_rotor_n,
                                    max_tilt_rad=v.max_tilt_rad)

    @functools.cached_property
    def fm(self) -> sensing.FrameModel:
        return sensing.frame_model(self.scenario)

    @functools.cached_property
    def mj(self):
        import mujoco
        return mujoco.MjModel.from_xml_string(mjcf(self.vehicle))

    @functools.cached_property
    def mx(self):
        from mujoco import mjx
        return mjx.put_model(self.mj, device=jax.local_devices()[0])   # MJX's default, devices()[0], may be
                                                                       # another process's

    @functools.cached_property
    def physics_step(self):
        """``(qpos, qvel, act, ctrl, force_world) -> (qpos, qvel, act)``: one mjx.step (see physics_grad)."""
        from . import freebody
        fb = freebody.from_mjmodel(self.mj) if self.physics_grad == "analytic" else None
        return freebody.step_fn(self.mx, self.template, fb)

    @functools.cached_property
    def template(self):
        from mujoco import mjx
        return mjx.make_data(self.mx, device=jax.local_devices()[0])

    @property
    def max_delay(self) -> int:
        return max(max_delay_steps(self.scenario), int(self.delay_line))


def make_env(scenario: ScenarioConfig, law_cfg: LawConfig | None = None, *, vehicle: VehicleConfig | None = None,
             duration_s: float | None = None, law_impl=None, scan_unroll: int = 1,
             physics_grad: str = "analytic", delay_line: int = 0) -> Env:
    vehicle = vehicle if vehicle is not None else scenario.vehicle_config()
    if abs(vehicle.ctrl_dt_s - scenario.ctrl_dt_s) > 1e-12:
        raise ValueError(f"vehicle.ctrl_dt_s = {vehicle.ctrl_dt_s}: must equal 1 / scenarios.rate_hz "
                         f"({scenario.ctrl_dt_s})")
    if physics_grad not in ("analytic", "mjx"):
        raise ValueError(f"physics_grad = {physics_grad!r}: must be 'analytic' or 'mjx'")
    dur = scenario.duration_s if duration_s is None else duration_s
    return Env(scenario=scenario, vehicle=vehicle, law_cfg=law_cfg or LawConfig(),
               n_steps=int(round(dur * scenario.rate_hz)), law_impl=law_impl, scan_unroll=int(scan_unroll),
               physics_grad=physics_grad, delay_line=int(delay_line))


def env_init(env: Env, ep: EpisodeParams, lp: L.LawParams) -> EnvState:
    """Initial state of one episode: hovering at the start height with a small velocity disturbance."""
    setpoint = jnp.asarray(env.mj.qpos0[0:3], jnp.float32)
    qpos = jnp.asarray(env.mj.qpos0, jnp.float32).at[0:3].add(ep.p0_offset_m)
    qvel = jnp.zeros(6, jnp.float32).at[0:3].set(ep.v0_mps)
    hover = env.vehicle.mass_kg * 9.81 / 4
    act = jnp.full((env.mj.na,), hover, jnp.float32)
    pos, vel = qpos[0:3], qvel[0:3]
    sens = sensing.init(ep, pos, vel, env.max_delay, env.fm)
    law_state = env.law.init(lp, env.ls, jnp, pos0=setpoint / ep.scale)   # the law holds the hover setpoint
    f0 = jnp.float32(0.0)
    met = Metrics(z_ema=pos[2], peak_amp=f0, max_drift=f0, rtf_sq=f0, rtf_n=f0, crashed=jnp.asarray(False),
                  t_rtf=f0)
    return EnvState(qpos=qpos, qvel=qvel, act=act, gust=jnp.zeros(3, jnp.float32), sens=sens, law=law_state,
                    met=met, tick=jnp.asarray(0, jnp.int32))


def _physics(env: Env, qpos, qvel, act, u_z, a_xy, wind):
    vs, step = env.vs, env.physics_step
    for _ in range(vs.n_substeps):          # static, small: unrolled
        ctrl = autopilot(vs, qpos, qvel, u_z, a_xy, jnp)
        f = drag_force(vs, qvel[0:3], wind, jnp)
        qpos, qvel, act = step(qpos, qvel, act, ctrl, f)
    return qpos, qvel, act


def env_step(env: Env, ep: EpisodeParams, lp: L.LawParams, s: EnvState, record: bool = False):
    """One control tick of one vehicle. Pure; returns ``(state, trace or None)``."""
    dt = env.vehicle.ctrl_dt_s
    pos, vel = s.qpos[0:3], s.qvel[0:3]
    sens, (p_vo, v_vo, valid), lam_t = sensing.step(ep, s.sens, s.tick, pos, vel, dt_s=dt, fm=env.fm)
    meas = L.Measurement(pos=p_vo, vel=v_vo, valid=valid)
    law_state, cmd = env.law.estimator_step(lp, env.ls, s.law, meas, jnp)

    kg = jax.random.fold_in(jax.random.fold_in(ep.key, s.tick), 7)
    phi = np.exp(-dt / GUST_TAU_S)
    gust = phi * s.gust + ep.gust_mps * np.sqrt(1 - phi ** 2) * jax.random.normal(kg, (3,))
    qpos, qvel, act = _physics(env, s.qpos, s.qvel, s.act, cmd.u_z, cmd.a_xy, ep.wind_mps + gust)

    # metrics (true state after the tick)
    m = s.met
    adapting = s.law.phase < L.DONE
    in_rtf = ~adapting
    a = dt / 1.0
    z = qpos[2]
    z_ema = (1 - a) * m.z_ema + a * z
    z0 = env.vehicle.hover_height_m
    peak = jnp.where(adapting, jnp.maximum(m.peak_amp, jnp.abs(z - z_ema)), m.peak_amp)
    drift = jnp.where(adapting, jnp.maximum(m.max_drift, _sq_norm(qpos[0:2] - jnp.asarray(env.mj.qpos0[0:2], jnp.float32))),
                      m.max_drift)
    # RTF setpoint in world units: the VO-unit references times the true scale
    sp = lam_t * jnp.concatenate([law_state.xy_ref, (law_state.z_hold / law_state.scale_est)[None]])
    t_rtf = jnp.where(in_rtf, m.t_rtf + dt, m.t_rtf)
    settled = in_rtf & (t_rtf > env.law_cfg.rtf_settle_s)
    err2 = _sq_norm(qpos[0:3] - sp)
    roll_pitch_bad = (qpos[4] ** 2 + qpos[5] ** 2) > 0.25    # tilt beyond ~60 degrees
    crashed = m.crashed | (jnp.abs(z - z0) > env.vehicle.crash_height_deviation_m) | roll_pitch_bad
    met = Metrics(z_ema=z_ema, peak_amp=peak, max_drift=drift,
                  rtf_sq=m.rtf_sq + jnp.where(settled, err2, 0.0), rtf_n=m.rtf_n + jnp.where(settled, 1.0, 0.0),
                  crashed=crashed, t_rtf=t_rtf)
    new = EnvState(qpos=qpos, qvel=qvel, act=act, gust=gust, sens=sens, law=law_state, met=met, tick=s.tick + 1)
    trace = None
    if record:
        trace = dict(t_s=s.tick * dt, z_m=z, vz_mps=qvel[2], x_m=qpos[0], y_m=qpos[1], k=cmd.k, d=cmd.d,
                     phase=cmd.phase, u_z=cmd.u_z, scale_est=s.law.scale_est, vz_vo=v_vo[2], valid=valid,
                     scale_t=lam_t)
    return new, trace


def _sq_norm(v):
    return jnp.sum(v * v)


def episode_metrics(env: Env, ep: EpisodeParams, lp: L.LawParams, s: EnvState) -> dict:
    """Per-episode outputs from the final state."""
    ls = s.law
    done = ls.phase == L.DONE
    k_cr = L.critical_gain(env.ls, ls.k_up, ls.k_down)
    finite = jnp.all(jnp.isfinite(s.qpos)) & jnp.isfinite(ls.k)
    nan = ~finite
    scale_est = jnp.where(done, L.scale_estimate(lp, env.ls, ls, k_cr, jnp), jnp.nan)
    rtf_rmse = jnp.where(s.met.rtf_n > 0, jnp.sqrt(s.met.rtf_sq / jnp.maximum(s.met.rtf_n, 1.0)), jnp.nan)
    return dict(
        scale=ep.scale, delay_steps=ep.delay_steps, scene_distance_m=ep.scene_distance_m,
        vel_sigma_mps=ep.vel_sigma_mps, over_mean_mps=ep.over_mean_mps, drift_per_s=ep.drift_per_s,
        k_up=jnp.where(ls.k_up > 0, ls.k_up, jnp.nan), k_down=jnp.where(done, ls.k_down, jnp.nan),
        k_cr_est=jnp.where(done, k_cr, jnp.nan), noise_ratio=L.noise_ratio(lp, env.ls, ls, k_cr, jnp),
        scale_est=scale_est, scale_error=scale_est / ep.scale - 1.0,
        t_est_s=jnp.where(done, ls.t_est_s, jnp.nan), n_adapt=ls.n_adapt,
        peak_amp_m=s.met.peak_amp, drift_xy_m=jnp.sqrt(s.met.max_drift), rtf_rmse_m=rtf_rmse,
        crashed=s.met.crashed | nan, nan=nan, estimated=done & ~s.met.crashed & finite)


def run_episode(env: Env, ep: EpisodeParams, lp: L.LawParams, record: bool = False):
    """One episode: ``lax.scan`` of :func:`env_step`; returns metrics (and the per-tick trace)."""
    s0 = env_init(env, ep, lp)
    body = lambda s, _: env_step(env, ep, lp, s, record)
    s, trace = jax.lax.scan(body, s0, None, length=env.n_steps, unroll=env.scan_unroll)
    out = episode_metrics(env, ep, lp, s)
    return (out, trace) if record else out


def materialize(env: Env) -> Env:
    """Build the MJX model/data template outside any trace (a cached_property first touched under
    ``jit`` would cache tracers and leak them into the next trace). Call before tracing env_step."""
    env.mx, env.template, env.physics_step, env.vs, env.ls, env.fm  # noqa: B018
    return env


def _law_axes(lp: L.LawParams):
    return L.LawParams(*[0 if jnp.ndim(v) > 0 else None for v in lp])


@functools.lru_cache(maxsize=32)
def _batched_fn(env: Env, law_axes: tuple, record: bool, devices: tuple = ()):
    """jit(vmap(episode)); over several devices a ``shard_map`` along the episode axis, so each device
    runs the single-device program on its shard. On CPU, XLA's thread partitioning of loops can still
    change float32 results in the last bit between device counts (see tests/test_montecarlo.py)."""
    materialize(env)
    f = lambda ep, lp: run_episode(env, ep, lp, record)
    batched = jax.vmap(f, in_axes=(0, L.LawParams(*law_axes)))
    if len(devices) <= 1:
        return jax.jit(batched)
    P = jax.sharding.PartitionSpec
    mesh = jax.sharding.Mesh(np.array(devices), ("batch",))
    lp_spec = L.LawParams(*[P("batch") if a == 0 else P() for a in law_axes])
    sm = jax.shard_map(batched, mesh=mesh, in_specs=(P("batch"), lp_spec), out_specs=P("batch"), check_vma=False)
    if _spans_processes(devices):   # every process gets the whole result (all-gather over the collectives)
        return jax.jit(sm, out_shardings=jax.sharding.NamedSharding(mesh, P()))
    return jax.jit(sm)


def _spans_processes(devices) -> bool:
    return len({d.process_index for d in devices}) > 1


def law_params(cfg: LawConfig | L.LawParams) -> L.LawParams:
    lp = L.params_from_config(cfg) if isinstance(cfg, LawConfig) else cfg
    return L.LawParams(*[jnp.asarray(v, jnp.float32) for v in lp])


def run_batch(env: Env, ep: EpisodeParams, lp, *, record: bool = False, devices=None,
              chunk_size: int | None = None, progress=None) -> dict:
    """Roll out every episode of ``ep`` (leading axis) and return numpy metrics.

    ``lp`` leaves may be scalars (shared) or arrays with the episode axis. The batch is sharded over
    ``devices`` (default: all local devices; with several processes, every process's: the global mesh of
    :mod:`diffscale.distributed`, where every process must make the same call) along the episode axis, padded to a multiple of the
    device count times ``LANE``, and processed in chunks of ``chunk_size`` episodes (default: all at once) so a
    sweep larger than device memory streams through. ``progress`` is called with the number of
    episodes finished after each chunk. Results do not depend on device count or chunking beyond
    float32 rounding (discrete outcomes identical; continuous ones to ~1e-6 relative on CPU).
    """
    lp = law_params(lp)
    axes = tuple(_law_axes(lp))
    n = int(ep.scale.shape[0])
    if devices is None:
        from .distributed import default_devices
        devices = default_devices()
    devices = list(devices)
    nd = len(devices)
    key = (env, axes, record, tuple(devices))
    fn = _batched_fn(*key)
    chunk, full = _chunking(key, n, chunk_size)     # every chunk, the last one too, has shape ``full``
    wait_ahead((key, full))
    outs = []
    for lo in range(0, n, chunk):
        hi = min(n, lo + chunk)
        ep_c, lp_c = place_chunk(ep, lp, axes, devices, lo, hi, full)
        res = fn(ep_c, lp_c)
        res = jax.tree.map(lambda x: np.asarray(x)[: hi - lo], res)
        outs.append(res)
        if progress is not None:
            progress(hi - lo)
    return jax.tree.map(lambda *xs: np.concatenate(xs, axis=0), *outs)


def _chunking(key: tuple, n: int, chunk_size: int | None) -> tuple[int, int]:
    """``(episodes per chunk, compiled chunk shape)`` of a batch of ``n`` for program ``key``: every device gets a
    whole number of LANE episodes (padding episodes are copies, dropped after), one compiled shape for all chunks,
    and no vector-remainder code paths on CPU."""
    unit = len(key[3]) * LANE
    chunk = n if chunk_size is None else int(chunk_size)
    chunk = max(1, min(chunk, n))
    return chunk, _chunk_shape(key, -(-chunk // unit) * unit)


#: compiles started ahead of their first call (:func:`compile_ahead`), by (program, chunk shape) or any other key
_AHEAD: dict = {}


def wait_ahead(key) -> None:
    """Wait for the compile started ahead under ``key``, if any (the call then finds the executable compiled);
    one that failed is left to the call to compile (and to fail) again."""
    fut = _AHEAD.pop(key, None)
    if fut is not None:
        try:
            fut.result()
        except Exception as e:  # noqa: BLE001 - the call compiles (and reports) it itself
            import warnings
            warnings.warn(f"compile ahead failed ({type(e).__name__}: {e}); compiling at the call")


def clear_ahead() -> None:
    """Forget the compiles started ahead (a job's pool is shut down: its pending ones are cancelled)."""
    _AHEAD.clear()


def start_ahead(key, submit, compile_fn) -> bool:
    """Run ``compile_fn`` through ``submit`` (an executor's) under ``key`` unless already started."""
    if key in _AHEAD:
        return False
    _AHEAD[key] = submit(compile_fn)
    return True


def compile_ahead(env: Env, n: int, submit, *, chunk_size: int | None = None, devices=None) -> bool:
    """Start compiling, through ``submit`` (e.g. a ThreadPoolExecutor's, off the main thread), the program that
    ``run_batch(env, <n episodes>, <per-episode law parameters>, chunk_size=chunk_size)`` will run; that call waits
    for it instead of compiling it again. The same executable either way: results are unchanged. Not over several
    processes (their programs run collectives); False when nothing was started."""
    if devices is None:
        from .distributed import default_devices
        devices = default_devices()
    devices = tuple(devices)
    if _spans_processes(devices) or n < 1:
        return False
    materialize(env)
    key = (env, (0,) * len(L.LawParams._fields), False, devices)
    fn = _batched_fn(*key)
    _, full = _chunking(key, int(n), chunk_size)
    ep, lp = episode_structs(env.scenario, full), L.LawParams(*[jax.ShapeDtypeStruct((full,), jnp.float32)
                                                                 for _ in L.LawParams._fields])
    if len(devices) > 1:
        shard = jax.sharding.NamedSharding(jax.sharding.Mesh(np.array(devices), ("batch",)),
                                           jax.sharding.PartitionSpec("batch"))
        ep, lp = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=shard), (ep, lp))
    return start_ahead((key, full), submit, lambda: fn.lower(ep, lp).compile())


def episode_structs(scenario: ScenarioConfig, n: int) -> EpisodeParams:
    """Shapes and dtypes of ``scenarios.sample(scenario, seed, n)`` (the compiled draw's, evaluated abstractly)."""
    from .scenarios import _sampler, draw_numbers, draw_structure
    num = draw_numbers(scenario)
    out = jax.eval_shape(_sampler(draw_structure(scenario)), jax.ShapeDtypeStruct((2,), jnp.uint32),
                         jax.ShapeDtypeStruct((n,), jnp.int32), num)
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), out)


#: chunk shapes each program (``_batched_fn``'s arguments) was called with in this process (:func:`_chunk_shape`)
_SHAPES: dict = {}


#: padding episodes per device that run_batch adds to reuse a compiled shape (_chunk_shape): 512 episodes of 30 s
#: are about one compile on a 2-core CPU, a fraction of one (~8 s) on an H100
REUSE_PAD_MAX = 512


def _chunk_shape(key: tuple, size: int) -> int:
    """The chunk shape for ``size`` episodes: the smallest shape this program already ran with that holds them
    with at most as many padding episodes as real ones and at most :data:`REUSE_PAD_MAX` per device (padding costs
    less than a compile; the α_0(N) table's fine probes, 252 episodes, run in its 504-episode coarse probes'
    program), else ``size`` itself. Episodes do not see each other: results do not depend on the padding."""
    seen = _SHAPES.setdefault(key, set())
    top = min(2 * size, size + REUSE_PAD_MAX * max(len(key[3]), 1))
    fits = [s for s in seen if size <= s <= top]
    size = min(fits) if fits else size
    seen.add(size)
    return size


def place_chunk(ep: EpisodeParams, lp: L.LawParams, axes: tuple, devices: list, lo: int, hi: int, size: int):
    """Episodes ``lo:hi`` padded (copies of the last one) to ``size`` and, over several devices, sharded
    along the episode axis; law-parameter leaves with an episode axis (``axes``) likewise."""
    take = lambda x: _pad(x[lo:hi], size - (hi - lo))
    ep_c = jax.tree.map(take, ep)
    lp_c = L.LawParams(*[take(v) if a == 0 else v for v, a in zip(lp, axes)])
    if len(devices) > 1:
        mesh = jax.sharding.Mesh(np.array(devices), ("batch",))
        shard = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("batch"))
        if _spans_processes(devices):
            # every process holds the whole chunk (sampled from the seed) and hands each of its own devices
            # its slice; shared leaves become host values, the same on every process
            put = lambda x: jax.make_array_from_callback(np.shape(x), shard, lambda i, x=np.asarray(x): x[i])
            ep_c = jax.tree.map(put, ep_c)
            lp_c = L.LawParams(*[put(v) if a == 0 else np.asarray(v) for v, a in zip(lp_c, axes)])
        else:
            ep_c = jax.device_put(ep_c, shard)
            lp_c = L.LawParams(*[jax.device_put(v, shard) if a == 0 else v for v, a in zip(lp_c, axes)])
    return ep_c, lp_c


def _pad(x, pad: int):
    if pad <= 0:
        return x
    return jnp.concatenate([x, jnp.repeat(x[-1:], pad, axis=0)], axis=0)
