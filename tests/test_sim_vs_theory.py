"""The MJX closed loop turns unstable at the gain diffscale.theory predicts.

Noise, motor lag, drag and wind off; a fixed gain (P = 0, D_thr unreachable). For a grid of gains
around the prediction, the growth of the vertical velocity between an early and a late window is
measured; the simulated critical gain is where it changes sign. Tolerance: 3 % (the issue's).
"""
import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest

from diffscale import law as L
from diffscale import rollout, scenarios, theory
from diffscale.config import LawConfig, ScenarioConfig

DELAYS = (0, 3, 8)
GRID = np.linspace(0.933, 1.071, 24)      # relative to the prediction; 1.0 is not a grid point


def simulated_critical_gains(control):
    sc = ScenarioConfig(control=control, duration_s=2.5, vo_velocity_noise_mps=0.0, vo_position_noise_m=0.0,
                        initial_velocity_mps=0.0, delay_steps=(0, max(DELAYS)), scale=(1.0, 1.0))
    veh = dataclasses.replace(sc.vehicle_config(), motor_tau_s=0.0, drag_area_vertical_m2=0.0,
                              drag_area_horizontal_m2=0.0, velocity_loop_tau_s=0.0,
                              hover_height_m=1e-3)   # near 0: float32 resolves the tiny perturbation
    lam = 1.7
    k_th = np.array([theory.critical_gain(lam, mass_kg=veh.mass_kg, ts_s=veh.ctrl_dt_s, delay_steps=n,
                                          mode=control) for n in DELAYS])
    ks = (k_th[:, None] * GRID[None, :]).ravel()
    delays = np.repeat(DELAYS, len(GRID))
    n = len(ks)
    env = rollout.make_env(sc, LawConfig(timeout_s=1e3, k_max=1e6), vehicle=veh)
    ep = scenarios.sample(sc, 0, n)
    ep = ep._replace(scale=jnp.full(n, lam, jnp.float32), delay_steps=jnp.asarray(delays, jnp.int32),
                     v0_mps=jnp.tile(jnp.array([0.0, 0.0, 1e-4]), (n, 1)),
                     p0_offset_m=jnp.tile(jnp.array([0.0, 0.0, 1e-6]), (n, 1)))
    # fixed gain: P = 0 (no adaptation), unreachable threshold, alpha = K/λ so λ' = λ (horizontal loop exact)
    lp = L.LawParams(jnp.full(n, 1e9), jnp.zeros(n), jnp.asarray(ks / lam), jnp.asarray(ks), jnp.zeros(n))
    _, tr = rollout.run_batch(env, ep, lp, record=True)
    vz = np.abs(np.asarray(tr["vz_mps"])).reshape(len(DELAYS), len(GRID), -1)
    growth = np.log(vz[..., 200:250].max(-1) / vz[..., 20:70].max(-1))
    out = []
    for i in range(len(DELAYS)):
        g = growth[i]
        j = int(np.argmax(g > 0))
        assert j > 0 and np.all(g[:j] <= 0) and g[j] > 0, g     # stable below, growing at the first crossing
        # (far above it the oscillation saturates the actuators inside the early window; not used)
        kk = k_th[i] * GRID
        out.append(kk[j - 1] + (kk[j] - kk[j - 1]) * (-g[j - 1]) / (g[j] - g[j - 1]))
    return k_th, np.array(out)


@pytest.mark.parametrize("control", ["thrust", "velocity"])
def test_critical_gain_matches_theory(control):
    k_th, k_sim = simulated_critical_gains(control)
    np.testing.assert_allclose(k_sim, k_th, rtol=0.03)
