"""The fixed-gain stability boundary: what the study and the SITL must agree on before a tuned law can transfer.

With the adaptive law switched off (``P = 0``, an unreachable ``D_thr``) the vertical loop is closed on the
VO velocity with one fixed gain ``K``. Its critical gain ``K_cr`` (where the oscillation neither grows nor
decays) is a property of everything between the physics state and the command — camera rate and latency,
the VO's velocity filter, motor lag, the thrust clamp — and not of the detector. So it is the quantity the
two simulators (this MJX study and ``deploy``'s CPU MuJoCo + rendered camera + real VO) are compared on
(``deploy/twin.py`` measures the SITL side), and the one the delay-aware ``α`` model is built from.

One *probe* (the same protocol in both simulators): from hover, a vertical velocity kick (sized by
:func:`kick_velocity` so that the first command is ``PROBE.kick_fraction`` of the clamp), then
``PROBE.test_s`` seconds at gain ``K``; the growth rate (1/s) of the loop's dominant oscillatory mode comes
from an AR/Prony fit of the true vertical velocity (:func:`growth_rate`); a probe whose command reaches the
clamp counts as unstable (:data:`CLAMPED`). ``K_cr`` is where the growth rate crosses zero, interpolated
linearly in ``log K`` between the two probes around the first sign change of a gain grid.
"""
from __future__ import annotations

import dataclasses
from typing import NamedTuple

import numpy as np

from .config import LawConfig, ScenarioConfig, VehicleConfig


class Probe(NamedTuple):
    kick_fraction: float = 0.2      # the kick makes the probe's first command this fraction of the clamp u_max
    test_s: float = 2.0             # time at the probe gain after the kick
    fit_start_s: float = 0.3        # the growth fit window: fit_start_s .. test_s after the kick


PROBE = Probe()
#: growth value of a probe whose command reached the clamp after the kick: a stable loop's kick response
#: decays, so a clamp-limited oscillation (whose measured growth would read ~0) is an unstable gain
CLAMPED = float("inf")
#: the frequency band (Hz) of the boundary oscillation that :func:`growth_rate` reads, per control mode. The floor
#: must sit below the critical mode of the longest delay probed: velocity mode's position loop (eq. 37: an
#: integrator, the autopilot's velocity lag, the delay) oscillates at ~1.6 Hz at 30 fps / 50 ms (lag 0.1 s), and
#: thrust mode's loop at 25 fps / 100 ms (10 ticks) at <= 1.6 Hz too. Under a 2 Hz floor the fit
#: read a decaying off-band mode at every gain and the boundary became where the kick reached the clamp: velocity
#: mode 1.6x the true K_cr (docs/sitl/velocity_mode.md), thrust mode +10.6 % at 25/100 (4.974 vs 4.497 with the 0.5 Hz floor, where the kicked envelope turns from decay to growth;
#: test_twin) and alpha_0(N) 2.5-28 % high from 8-10 ticks on; alpha_0 up to 7 ticks (30/50 profile) and 9 ticks (the
#: envelope law's scenario) reads the same with 0.5 Hz (docs/sitl/heldout_cameras.md, sitl5 section)
GROWTH_BAND_HZ = {"thrust": (0.5, 45.0), "velocity": (0.5, 45.0)}


def clamped(t_s, u, t_kick_s: float, u_max: float, probe: Probe = PROBE):
    """True where the command reached 98 % of the clamp between the early window and the end of the probe
    (``u`` [..., ticks])."""
    t = np.asarray(t_s, float) - t_kick_s
    m = (t >= probe.fit_start_s) & (t < probe.test_s)
    return np.max(np.abs(np.asarray(u, float)[..., m]), axis=-1) >= 0.98 * u_max


def growth_rate(t_s: np.ndarray, vz: np.ndarray, t_kick_s: float, probe: Probe = PROBE, *, order: int = 8,
                freq_hz: tuple = (2.0, 45.0)) -> float:
    """Growth rate (1/s) of the loop's dominant oscillatory mode after a kick at ``t_kick_s``; positive = unstable.

    An autoregressive model of order ``order`` is fitted by least squares to the vertical velocity from
    ``probe.fit_start_s`` to ``probe.test_s`` after the kick; the growth rate is ``ln|z| / T`` of the complex
    root with a frequency in ``freq_hz`` whose mode carries most of the signal late in the window (Prony). Unlike an amplitude ratio this also reads a stable
    loop correctly when VO noise, not the kick, drives the response near the boundary (a noise-driven
    steady state has an amplitude ratio of 1, i.e. growth 0, at any stable gain)."""
    t = np.asarray(t_s, float) - t_kick_s
    vz = np.asarray(vz, float)
    m = (t >= probe.fit_start_s) & (t < probe.test_s) & np.isfinite(vz)
    x = vz[m]
    if len(x) < 4 * order:
        raise ValueError(f"probe window holds {len(x)} samples (need >= {4 * order})")
    dt = float(np.median(np.diff(t[m])))
    x = x - x.mean()
    X = np.stack([x[order - i - 1: len(x) - i - 1] for i in range(order)], axis=1)
    a, *_ = np.linalg.lstsq(X, x[order:], rcond=None)
    roots = np.roots(np.concatenate([[1.0], -a]))
    f = np.abs(np.angle(roots)) / (2 * np.pi * dt)
    band = (np.abs(roots.imag) > 1e-9) & (f >= freq_hz[0]) & (f <= freq_hz[1])
    if not band.any():
        return float("nan")
    # Prony: the modes' amplitudes by least squares; an over-fitted AR model has spurious roots that carry
    # no energy, so take the in-band mode that carries most of the signal in the second half of the window
    nn = np.arange(len(x))
    V = np.power(roots[None, :].astype(complex), nn[:, None])
    c, *_ = np.linalg.lstsq(V, x.astype(complex), rcond=None)
    late = nn >= len(x) // 2
    energy = np.abs(c) ** 2 * np.sum(np.abs(V[late]) ** 2, axis=0)
    i = int(np.argmax(np.where(band, energy, -1.0)))
    return float(np.log(np.abs(roots[i])) / dt)


def envelope_growth(t_s: np.ndarray, vz: np.ndarray, t_kick_s: float, probe: Probe = PROBE) -> float:
    """A model-free check of :func:`growth_rate`: ``ln(rms_late / rms_early) / Δt`` of the vertical velocity over
    the first and the last third of the fit window (1/s; positive = the oscillation grew). Cruder (noise,
    several modes), but it cannot read a growing oscillation as a decaying one because its mode is off-band."""
    t = np.asarray(t_s, float) - t_kick_s
    vz = np.asarray(vz, float)
    a, b = probe.fit_start_s, probe.test_s
    third = (b - a) / 3.0
    early = (t >= a) & (t < a + third) & np.isfinite(vz)
    late = (t >= b - third) & (t < b) & np.isfinite(vz)
    rms = lambda m: float(np.sqrt(np.mean((vz[m] - vz[m].mean()) ** 2)))          # noqa: E731
    return float(np.log(rms(late) / rms(early)) / (2.0 * third))


def kick_velocity(control: str, gain, scale, u_max: float, probe: Probe = PROBE):
    """Metric vertical velocity of a probe's kick: thrust mode ``|u| = K v / λ = kick_fraction · u_max``;
    velocity mode (position feedback) a tenth of ``kick_fraction · u_max`` m/s."""
    if control == "thrust":
        return probe.kick_fraction * u_max * np.asarray(scale, float) / np.asarray(gain, float)
    return 0.1 * probe.kick_fraction * u_max + 0.0 * np.asarray(gain, float)


def zero_crossing(gains: np.ndarray, growth: np.ndarray) -> float:
    """Gain of the first negative-to-positive sign change of ``growth`` over increasing ``gains``
    (linear in log K); NaN if the grid does not bracket it."""
    k = np.asarray(gains, float)
    g = np.asarray(growth, float)
    order = np.argsort(k)
    k, g = k[order], g[order]
    for i in range(len(k) - 1):
        if np.isfinite(g[i]) and not np.isnan(g[i + 1]) and g[i] <= 0 < g[i + 1]:
            # a clamped probe (CLAMPED) has no growth rate: the crossing is then put half-way in log K
            g1 = g[i + 1] if np.isfinite(g[i + 1]) else max(-g[i], 1e-9)
            lk = np.log(k[i]) + (np.log(k[i + 1]) - np.log(k[i])) * (-g[i]) / (g1 - g[i])
            return float(np.exp(lk))
    return float("nan")


def probe_scenario(scenario: ScenarioConfig, *, noise: bool) -> ScenarioConfig:
    """The scenario of a probe episode: one vehicle, the scenario's camera and VO model; VO noise, wind and
    dropouts kept only with ``noise=True``."""
    kw = dict(duration_s=PROBE.test_s, initial_velocity_mps=0.0, initial_offset_m=0.0, scale_drift_per_min=(0.0, 0.0))
    if not noise:
        kw.update(vo_velocity_noise_mps=0.0, vo_overestimation_mps=0.0, vo_position_noise_m=0.0, vo_noise=None,
                  dropout_rate_per_s=0.0, wind_mps=(0.0, 0.0), vertical_wind_mps=(0.0, 0.0), gust_mps=0.0)
    return dataclasses.replace(scenario, **kw)


def probe_growth(scenario: ScenarioConfig, gains, scales, delays, distances, *, noise: bool = False, seed: int = 0,
                 vehicle: VehicleConfig | None = None, envelope: bool = False) -> np.ndarray:
    """Growth rates (1/s) of probes at fixed gains, batched in one MJX run (arrays broadcast together);
    ``envelope=True``: :func:`envelope_growth` instead (no clamp test), the check of the first."""
    import jax.numpy as jnp

    from . import law as L
    from . import rollout, scenarios
    gains, scales, delays, distances = np.broadcast_arrays(np.asarray(gains, float), np.asarray(scales, float),
                                                           np.asarray(delays, int), np.asarray(distances, float))
    shape = gains.shape
    gains, scales, delays, distances = (a.ravel() for a in (gains, scales, delays, distances))
    n = len(gains)
    sc = probe_scenario(scenario, noise=noise)
    sc = dataclasses.replace(sc, delay_steps=(int(delays.min()), int(delays.max())))
    env = rollout.make_env(sc, LawConfig(timeout_s=1e3, k_max=1e7), vehicle=vehicle)
    ep = scenarios.sample(sc, seed, n)
    # the noise of each probe follows its own scene distance
    vel_sigma, over, _, _ = scenarios.noise_at_distance(sc, distances)
    pos_sigma = scenarios.position_sigma_at_distance(sc, distances)
    z = np.zeros(n)
    kick = kick_velocity(sc.control, gains, scales, env.ls.u_max)
    f32 = lambda a: jnp.asarray(a, jnp.float32)                         # noqa: E731
    ep = ep._replace(scale=f32(scales), delay_steps=jnp.asarray(delays, jnp.int32), scene_distance_m=f32(distances),
                     vel_sigma_mps=f32(vel_sigma if noise else z), over_mean_mps=f32(over if noise else z),
                     pos_sigma_m=f32(pos_sigma if noise else z),
                     v0_mps=f32(np.stack([z, z, kick], -1)), p0_offset_m=f32(np.zeros((n, 3))))
    # fixed gain: P = 0, unreachable threshold, alpha = K/λ so that λ' = λ (the horizontal loop is exact)
    lp = L.LawParams(f32(np.full(n, 1e9)), f32(z), f32(gains / scales), f32(gains), f32(z))
    _, tr = rollout.run_batch(env, ep, lp, record=True)
    vz = np.asarray(tr["vz_mps"], float)                                # [n, ticks]
    t = np.arange(vz.shape[1]) * sc.ctrl_dt_s
    uz = np.asarray(tr["u_z"], float)
    if envelope:
        return np.array([envelope_growth(t, v, 0.0) for v in vz]).reshape(shape)
    g = np.array([growth_rate(t, v, 0.0, freq_hz=GROWTH_BAND_HZ[sc.control]) for v in vz])
    g = np.where(clamped(t, uz, 0.0, env.ls.u_max), CLAMPED, g)
    return g.reshape(shape)


def critical_gain_ratio(scenario: ScenarioConfig, scales, delays, distances, *, noise: bool = False, seed: int = 0,
                        vehicle: VehicleConfig | None = None, guess=None, coarse: int = 24, fine: int = 12) -> np.ndarray:
    """Fixed-gain ``K_cr / λ`` of the MJX closed loop for each (scale, delay, distance), by a coarse log grid
    (0.05–4× ``guess``, default the free-body theory without motor lag, filter or frame hold) and a fine
    one (±12 % around the coarse crossing)."""
    from .theory import critical_gain
    scales, delays, distances = np.broadcast_arrays(np.asarray(scales, float), np.asarray(delays, int),
                                                    np.asarray(distances, float))
    shape = scales.shape
    scales, delays, distances = scales.ravel(), delays.ravel(), distances.ravel()
    veh = vehicle or scenario.vehicle_config()
    if guess is None:
        tau = veh.velocity_loop_tau_s if scenario.control == "velocity" else 0.0
        guess = np.array([critical_gain(s, mass_kg=veh.mass_kg, ts_s=veh.ctrl_dt_s, delay_steps=int(d),
                                        mode=scenario.control, tau_s=tau) for s, d in zip(scales, delays)])
    guess = np.broadcast_to(np.asarray(guess, float), scales.shape)
    out = np.full(len(scales), np.nan)
    grid = np.exp(np.linspace(np.log(0.05), np.log(4.0), coarse))
    k = guess[:, None] * grid[None]
    g = probe_growth(scenario, k, scales[:, None], delays[:, None], distances[:, None], noise=noise, seed=seed,
                     vehicle=vehicle)
    k1 = np.array([zero_crossing(k[i], g[i]) for i in range(len(scales))])
    ok = np.isfinite(k1)
    if ok.any():
        fg = np.exp(np.linspace(np.log(0.88), np.log(1.12), fine))
        kk = np.where(ok, k1, guess)[:, None] * fg[None]
        gg = probe_growth(scenario, kk, scales[:, None], delays[:, None], distances[:, None], noise=noise,
                          seed=seed + 1, vehicle=vehicle)
        for i in np.nonzero(ok)[0]:
            kf = zero_crossing(kk[i], gg[i])
            out[i] = (kf if np.isfinite(kf) else k1[i]) / scales[i]
    return out.reshape(shape)
