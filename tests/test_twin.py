"""The study's camera/VO model and its fixed-gain stability boundary.

* the velocity filter of the study (``sensing.kf_update``, JAX) is the flight VO's filter
  (``vo.velocity.ConstantVelocityFilter``, numpy) to float32 rounding;
* frames at a rate that does not divide the control rate arrive at the right ticks;
* the probe protocol of :mod:`diffscale.twin` recovers the exact critical gain of the free-body theory
  (motor lag, drag and the filter off) within 2 %, and the filter's lag lowers it.
"""
import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest

from diffscale import sensing, theory, twin
from diffscale.config import ConfigError, ScenarioConfig, scenarios_from_dict


def test_filter_parity_with_flight_vo():
    from vo.velocity import ConstantVelocityFilter
    rng = np.random.default_rng(3)
    q, r = 10.0, 0.002
    ts = np.cumsum(rng.uniform(0.02, 0.05, 60))
    z = np.cumsum(rng.normal(size=(60, 3)), 0) * 0.01
    f = ConstantVelocityFilter(q, r)
    f.reset(z[0], ts[0])
    x = jnp.stack([jnp.asarray(z[0], jnp.float32), jnp.zeros(3)], -1)
    P = jnp.tile(jnp.array([r * r, 0.0, 1.0], jnp.float32)[None], (3, 1))
    for i in range(1, 60):
        v = f.update(z[i], ts[i])
        x, P = sensing.kf_update(x, P, jnp.asarray(z[i], jnp.float32), ts[i] - ts[i - 1], q * q, r * r)
        np.testing.assert_allclose(np.asarray(x[:, 1]), v, rtol=2e-4, atol=2e-4 * np.abs(v).max())


@pytest.mark.parametrize("fps, expect", [(30.0, [0, 4, 7, 10, 14, 17, 20, 24, 27, 30]),
                                         (50.0, [0, 2, 4, 6, 8, 10, 12, 14, 16, 18]),
                                         (100.0, list(range(10)))])
def test_frames_at_non_dividing_rates(fps, expect):
    fm = sensing.frame_model(ScenarioConfig(vo_rate_hz=fps))
    ticks = np.arange(40)
    got = ticks[np.asarray(sensing.new_frame(fm, jnp.asarray(ticks)))]
    assert got[: len(expect)].tolist() == expect
    assert len(got) == int(np.ceil(40 * fps / 100.0 - 1e-9))


def test_profile_keys_validated():
    sc = scenarios_from_dict({"scenarios": {"vo_rate_hz": 30.0, "vo_velocity": "filter"},
                              "vehicle": {"motor_tau_s": 0.03}})
    assert sc.vehicle_config().motor_tau_s == 0.03 and sc.frame_rate_hz == 30.0
    with pytest.raises(ConfigError, match="vo_velocity = 'kalman'"):
        ScenarioConfig(vo_velocity="kalman")
    with pytest.raises(ConfigError, match="vehicle.motor_tau = "):
        scenarios_from_dict({"vehicle": {"motor_tau": 0.03}})
    with pytest.raises(ConfigError, match="position_sigma_m"):
        scenarios_from_dict({"vo_noise": {"distance_m": [2, 4], "velocity_sigma_mps": [0.1, 0.1],
                                          "overestimation_mps": [0, 0], "dropout_rate_per_s": [0, 0],
                                          "dropout_duration_s": [0.3, 0.3], "position_sigma_m": [0.01]}})


def test_probe_recovers_theory_and_filter_lowers_it():
    sc = ScenarioConfig(delay_steps=(0, 3))
    veh = dataclasses.replace(sc.vehicle_config(), motor_tau_s=0.0, drag_area_vertical_m2=0.0,
                              drag_area_horizontal_m2=0.0, max_thrust_per_rotor_n=50.0)
    delays = np.array([1, 3])
    got = twin.critical_gain_ratio(sc, 1.5, delays, 4.0, vehicle=veh)
    want = np.array([theory.alpha_prediction(mass_kg=veh.mass_kg, ts_s=veh.ctrl_dt_s, delay_steps=int(n))
                     for n in delays])
    np.testing.assert_allclose(got, want, rtol=0.02)
    filt = twin.critical_gain_ratio(dataclasses.replace(sc, vo_velocity="filter"), 1.5, delays, 4.0, vehicle=veh)
    assert np.all(filt < 0.97 * got), (filt, got)


def test_velocity_mode_boundary_is_where_the_oscillation_starts_to_grow():
    """Velocity mode (30 fps, 50 ms): the position loop oscillates at ~1.6 Hz at its boundary. The probe's
    K_cr must be where the kicked oscillation's envelope turns from decaying to growing (a 2 Hz floor of the
    fit's band read a decaying off-mode at every gain: K_cr came out 1.6x too high, where the kick reached
    the clamp)."""
    sc = ScenarioConfig(control="velocity", vo_rate_hz=30.0, delay_steps=(5, 5), vo_velocity="filter")
    k_cr = float(twin.critical_gain_ratio(sc, 1.0, 5, 4.0))
    env = twin.probe_growth(sc, np.array([0.85, 1.18]) * k_cr, 1.0, 5, 4.0, envelope=True)
    assert env[0] < 0 < env[1], (k_cr, env)
    # the fitted growth and the envelope agree in sign away from the boundary
    g = twin.probe_growth(sc, np.array([0.85, 1.18]) * k_cr, 1.0, 5, 4.0)
    assert g[0] < 0 < g[1], (k_cr, g)


def test_thrust_boundary_at_long_delay_is_where_the_oscillation_starts_to_grow():
    """Thrust mode at 25 fps / 100 ms (10 ticks): the critical mode is below 2 Hz (~1.6 Hz). The probe's K_cr must
    be where the kicked oscillation's envelope turns from decaying to growing, within ±5 % (a 2 Hz floor of the
    fit's band read decaying off-band modes up to the clamp: K_cr came out ~10 % high, docs/sitl/heldout_cameras.md)."""
    sc = ScenarioConfig(control="thrust", vo_rate_hz=25.0, delay_steps=(10, 10), vo_velocity="filter")
    k_cr = float(twin.critical_gain_ratio(sc, 1.0, 10, 4.0))
    env = twin.probe_growth(sc, np.array([0.95, 1.05]) * k_cr, 1.0, 10, 4.0, envelope=True)
    assert env[0] < 0 < env[1], (k_cr, env)
