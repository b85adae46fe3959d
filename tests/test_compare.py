"""The head-to-head harness: the law's episodes are untouched, the sensor estimators behave as theory says."""
import dataclasses

import numpy as np
import pytest

from diffscale import compare, compare_report, rollout, scenarios
from diffscale.config import ConfigError, LawConfig, ScenarioConfig, load_scenarios
from diffscale.sensor_config import AltimeterConfig, ImuConfig, SensorConfig, load_sensors

SC = ScenarioConfig(duration_s=20.0, scale=(0.5, 3.0))
SENS = SensorConfig(imu=ImuConfig(), altimeter=AltimeterConfig())
ES = compare.EstimatorSettings(maneuver_accel_mps2=2.0)
LAW = LawConfig(alpha=18.8)


def test_law_outputs_equal_the_plain_rollout_on_the_same_episodes():
    # the wrapper re-evaluates the VO model and draws sensor noise from its own stream: the law's episode,
    # and so every existing number, is unchanged
    res = compare.evaluate(SC, LAW, SENS, ES, episodes=4, seed=3, excitation="oscillation", chunk_size=4)
    ref = rollout.run_batch(rollout.make_env(SC, LAW), scenarios.sample(SC, 3, 4), LAW)
    np.testing.assert_array_equal(res["stability_estimated"], ref["estimated"])
    np.testing.assert_allclose(res["stability_scale_est"], ref["scale_est"], rtol=1e-5)
    np.testing.assert_allclose(res["stability_t_est_s"], ref["t_est_s"], rtol=1e-5)


def test_delay_aware_law_flies_each_episodes_alpha_as_monte_carlo_does():
    """The shipped envelope law is delay-aware (α(N)): the harness's stability row must equal sweeps/monte_carlo.py's
    evaluation of the same episodes with the same table (issue 18: the comparison's default law)."""
    from diffscale import montecarlo
    tab = [30.0 - 2.0 * n for n in range(12)]
    res = compare.evaluate(SC, LAW, SENS, ES, episodes=4, seed=5, excitation="oscillation", chunk_size=4,
                           alpha_by_delay=tab)
    ref = montecarlo.evaluate(SC, LAW, 4, 5, alpha_by_delay=tab)
    np.testing.assert_array_equal(res["stability_estimated"], ref["estimated"])
    np.testing.assert_allclose(res["stability_scale_est"], ref["scale_est"], rtol=1e-5)
    lp = compare.episode_law_params(LAW, np.array([3, 0, 7]), tab)
    np.testing.assert_allclose(lp.alpha, [24.0, 30.0, 16.0])
    np.testing.assert_allclose(lp.d_thr, [LAW.d_thr] * 3)
    with pytest.raises(ConfigError, match="delay_steps up to 12"):
        compare.episode_law_params(LAW, np.array([12]), tab)


def test_comparison_defaults_to_the_shipped_envelope_law():
    import importlib.util
    from pathlib import Path
    from diffscale import montecarlo
    root = Path(__file__).resolve().parents[1]
    spec = importlib.util.spec_from_file_location("compare_estimators", root / "sweeps" / "compare_estimators.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.ENVELOPE_LAW == root / "deploy" / "calibration" / "envelope_tuned_params.json"
    heldout = load_scenarios(root / "sweeps" / "scenarios" / "sensors_heldout.toml")
    law, info = montecarlo.resolve_law(str(mod.ENVELOPE_LAW), heldout, 7)
    assert len(info["alpha_by_delay"]) > heldout.delay_steps[1]      # every held-out delay has its α


def test_kf_converges_with_the_maneuver_and_not_at_hover():
    man = compare.evaluate(SC, LAW, SENS, ES, episodes=8, seed=1, excitation="maneuver", chunk_size=8)
    hov = compare.evaluate(SC, LAW, SENS, ES, episodes=8, seed=1, excitation="hover", chunk_size=8)
    assert man["inertial_kf_estimated"].mean() >= 0.75
    ok = man["inertial_kf_estimated"]
    # converged at relative std tol = 5 %: errors within 4 sd
    assert np.all(np.abs(man["inertial_kf_scale_error"][ok]) < 4 * ES.tol)
    assert np.all(man["inertial_kf_excitation"][ok] > man["inertial_kf_required_excitation"][ok])
    assert not hov["inertial_kf_estimated"].any() and not hov["stability_estimated"].any()
    assert np.all(hov["inertial_kf_excitation"] < man["inertial_kf_excitation"])
    res = {k: np.concatenate([man[k], hov[k]]) for k in man}
    s = compare_report.summarize(res)["estimators"]
    assert s["inertial_kf"]["excitation"] == "maneuver" and s["inertial_kf"]["by_excitation"]["hover"]["failure_rate"] == 1.0
    assert s["inertial_kf"]["failure_rate"] == pytest.approx(1 - ok.mean())


def test_sensor_tables_leave_the_scenario_and_its_stream_unchanged(tmp_path):
    base = "[scenarios]\nduration_s = 10.0\n"
    (tmp_path / "a.toml").write_text(base)
    (tmp_path / "b.toml").write_text(base + "[imu]\naccel_noise_density_mps2_per_sqrt_hz = [1e-3, 2e-3]\n"
                                            "[altimeter]\nnoise_m = 0.3\nbias_walk_m_per_sqrt_s = 0.01\n")
    assert load_scenarios(tmp_path / "a.toml") == load_scenarios(tmp_path / "b.toml")
    s = load_sensors(tmp_path / "b.toml")
    assert s.imu.accel_noise_density_mps2_per_sqrt_hz == (1e-3, 2e-3) and s.altimeter.noise_m == (0.3, 0.3)
    assert load_sensors(tmp_path / "a.toml") == SensorConfig()


@pytest.mark.parametrize("table, body, key", [
    ("imu", "accel_noise_density_mps2_per_sqrt_hz = [2e-3, 1e-3]", "imu.accel_noise_density_mps2_per_sqrt_hz"),
    ("imu", "accel_bias_initial_mps2 = -1.0", "imu.accel_bias_initial_mps2"),
    ("imu", "noise = 1.0", "imu.noise"),
    ("altimeter", "dropout_prob = 1.5", "altimeter.dropout_prob"),
    ("altimeter", "rate_hz = 0", "altimeter.rate_hz"),
    ("altimeter", "noise_m = 'sonar'", "altimeter.noise_m"),
])
def test_sensor_config_errors_name_the_key(tmp_path, table, body, key):
    f = tmp_path / "s.toml"
    f.write_text(f"[{table}]\n{body}\n")
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        load_sensors(f)


def test_estimator_settings_and_rates_are_validated():
    with pytest.raises(ConfigError, match="estimators.tol"):
        compare.EstimatorSettings(tol=0.0)
    fast = SensorConfig(altimeter=AltimeterConfig(rate_hz=500.0))
    with pytest.raises(ConfigError, match="altimeter.rate_hz"):
        compare.evaluate(SC, LAW, fast, ES, episodes=1, seed=0)
    with pytest.raises(ConfigError, match="excitation"):
        compare.evaluate(SC, LAW, SENS, ES, episodes=1, seed=0, excitation="shake")


def test_cli_writes_summary_report_and_provenance(tmp_path):
    import importlib.util
    import json
    from pathlib import Path
    root = Path(__file__).resolve().parents[1]
    spec = importlib.util.spec_from_file_location("_cmp_cli", root / "sweeps" / "compare_estimators.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    # the settings of the tests above: the compiled harness is reused
    (tmp_path / "s.toml").write_text("[scenarios]\nduration_s = 20.0\nscale = [0.5, 3.0]\n[imu]\n[altimeter]\n")
    (tmp_path / "law.toml").write_text("[law]\nalpha = 18.8\n")
    out = tmp_path / "out"
    argv = ["--scenarios", str(tmp_path / "s.toml"), "--params", str(tmp_path / "law.toml"), "--episodes", "8", "--chunk-size", "8",
            "--seed", "1", "--excitations", "maneuver", "--maneuver-accel-mps2", "2.0", "--out", str(out),
            "--no-progress"]
    assert mod.main(argv) == 0
    s = json.loads((out / "summary.json").read_text())
    kf = s["estimators"]["inertial_kf"]
    for k in ("median_abs_scale_error", "p90_abs_scale_error", "failure_rate", "median_t_est_s",
              "median_abs_scale_error_ci95", "by_excitation"):
        assert k in kf
    # no oscillation flown: the stability method has no view (it only estimates on its own oscillation)
    assert kf["excitation"] == "maneuver" and set(s["estimators"]) == {"altimeter_ml", "inertial_kf"}
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["sensors"]["altimeter"]["rate_hz"] == 25.0 and cfg["sensors"]["imu"]["gravity_mps2"] == 9.81
    assert "git_rev" in json.loads((out / "provenance.json").read_text())
    assert "<img" in (out / "report.html").read_text()
    assert mod.main(argv[:-3] + ["--out", str(out), "--no-progress", "--excitations", "shake"]) == 2
