"""Sensor models: the noise, bias walk, rate and dropouts they were configured with (JAX, small and fast)."""
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from diffscale import sensors
from diffscale.sensor_config import AltimeterConfig, ImuConfig, SensorConfig

DT = 0.01


def run(sc, n_ticks=4000, n_ep=64, accel=0.0, z=1.5):
    keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.PRNGKey(0), i))(jnp.arange(n_ep))

    def episode(k):
        sp = sensors.draw(sc, k)

        def body(st, t):
            st, out = sensors.step(sc, sp, st, t, z, accel, dt_s=DT)
            return st, (*out, st.bias)
        _, tr = jax.lax.scan(body, sensors.init(sp, z), jnp.arange(n_ticks))
        return sp, tr
    sp, tr = jax.jit(jax.vmap(episode))(keys)
    return jax.tree.map(np.asarray, sp), [np.asarray(x) for x in tr]


def test_accelerometer_white_noise_and_bias_walk_as_configured():
    imu = ImuConfig(accel_noise_density_mps2_per_sqrt_hz=(2e-3, 2e-3), accel_bias_walk_mps3_per_sqrt_hz=(1e-3, 1e-3),
                    accel_bias_initial_mps2=0.0)
    sp, (acc, acc_ok, *_rest, bias) = run(SensorConfig(imu=imu), accel=0.3)
    assert acc_ok.all()
    resid = acc - 0.3 - np.concatenate([np.zeros((acc.shape[0], 1)), bias[:, :-1]], axis=1)
    np.testing.assert_allclose(resid.std(), 2e-3 / np.sqrt(DT), rtol=0.03)     # per sample N √rate
    # the bias is a random walk: var after t seconds = walk² t (64 episodes: ±25 %)
    t_end = acc.shape[1] * DT
    np.testing.assert_allclose(bias[:, -1].var(), 1e-3 ** 2 * t_end, rtol=0.4)


def test_altimeter_rate_noise_and_dropouts():
    alt = AltimeterConfig(noise_m=(0.01, 0.01), rate_hz=20.0, dropout_prob=0.1)
    sp, (_a, _ok, h, h_ok, _b) = run(SensorConfig(altimeter=alt), n_ticks=2000)
    changes = np.mean(np.diff(h, axis=1) != 0)
    assert 0.2 * 0.85 < changes < 0.2 * 0.95          # new samples at 20 Hz of 100 Hz, 10 % lost
    fresh = np.diff(h, axis=1) != 0
    np.testing.assert_allclose((h[:, 1:][fresh] - 1.5).std(), 0.01, rtol=0.05)
    assert 0.05 < 1 - h_ok.mean() < 0.15


def test_no_sensor_draws_nothing_and_grades_span_the_range():
    sp, (acc, acc_ok, h, h_ok, _b) = run(SensorConfig(), n_ticks=10)
    assert not acc_ok.any() and not h_ok.any()
    sp, _ = run(SensorConfig(imu=ImuConfig()), n_ticks=2, n_ep=512)
    lo, hi = ImuConfig().accel_noise_density_mps2_per_sqrt_hz
    d = np.log(sp.accel_density)
    assert d.min() >= np.log(lo) - 1e-6 and d.max() <= np.log(hi) + 1e-6
    assert abs(np.median(d) - 0.5 * (np.log(lo) + np.log(hi))) < 0.2          # log-uniform


def test_scale_estimators_never_import_jax():
    code = "import sys; import diffscale.scale_estimators; assert 'jax' not in sys.modules, 'jax imported'"
    src = str(Path(__file__).resolve().parents[1] / "src")
    subprocess.run([sys.executable, "-c", code], check=True, env={"PYTHONPATH": src})
