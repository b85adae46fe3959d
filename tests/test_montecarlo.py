"""Monte-Carlo harness: the paper's Fig. 7 linearity, determinism, sharding, failure handling."""
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from diffscale import montecarlo
from diffscale.config import LawConfig, ScenarioConfig

ROOT = Path(__file__).resolve().parents[1]


def test_fig7_zero_intercept_r2_over_512_episodes():
    """λ log-uniform in [0.3, 5], fixed delay: K_cr = α λ with centered R² ≥ 0.96 (paper: 0.96 in sim)."""
    sc = ScenarioConfig(duration_s=40.0, delay_steps=(4, 4))
    law = LawConfig(alpha=10.0, timeout_s=38.0)
    ep = montecarlo.evaluate(sc, law, 512, seed=7)
    ok = ep["estimated"].astype(bool)
    assert ok.mean() >= 0.95
    alpha, r2 = montecarlo.fit_alpha(ep["k_cr_est"][ok], ep["scale"][ok])
    assert r2 >= 0.96, r2
    # the uncentered R² would flatter the fit; the centered one must be the smaller
    k, lam = ep["k_cr_est"][ok], ep["scale"][ok]
    r2_uncentered = 1 - np.sum((k - alpha * lam) ** 2) / np.sum(k ** 2)
    assert r2 < r2_uncentered
    assert np.all(ep["scale"] >= 0.3 * (1 - 1e-6)) and np.all(ep["scale"] <= 5.0 * (1 + 1e-6))


def test_fit_alpha_reference_values():
    lam = np.array([1.0, 2.0, 3.0])
    k = np.array([2.0, 4.0, 6.5])
    alpha, r2 = montecarlo.fit_alpha(k, lam)
    assert alpha == pytest.approx((2 + 8 + 19.5) / 14)
    res = np.sum((k - alpha * lam) ** 2)
    assert r2 == pytest.approx(1 - res / np.sum((k - k.mean()) ** 2))


def test_failures_are_flagged_and_excluded():
    ep = {"scale": np.array([1.0, 2.0, 3.0]), "estimated": np.array([True, True, False]),
          "crashed": np.array([False, True, False]), "scale_error": np.array([0.1, np.nan, np.nan]),
          "k_cr_est": np.array([10.0, np.nan, np.nan]), "t_est_s": np.array([20.0, 1.0, np.nan]),
          "peak_amp_m": np.zeros(3), "drift_xy_m": np.zeros(3), "rtf_rmse_m": np.array([0.01, np.nan, np.nan])}
    s = montecarlo.summarize(ep)
    assert s["failure_rate"] == pytest.approx(2 / 3)
    assert s["median_abs_scale_error"] == pytest.approx(0.1)
    assert s["median_t_est_s"] == pytest.approx(20.0)


def test_crash_is_flagged_and_excluded():
    """Episodes that leave the flight envelope (here: start 5 m off the setpoint) are crashes."""
    sc = ScenarioConfig(duration_s=6.0, initial_offset_m=5.0)
    ep = montecarlo.evaluate(sc, LawConfig(timeout_s=5.0), 2, seed=0)
    assert ep["crashed"].all()
    assert not ep["estimated"].any()
    s = montecarlo.summarize(ep)
    assert s["failure_rate"] == 1.0 and s["valid_episodes"] == 0


def test_same_seed_same_episodes_csv_and_resume(tmp_path):
    sc = ScenarioConfig(duration_s=8.0)
    law = LawConfig(alpha=10.0, timeout_s=7.0)
    a = montecarlo.run_to_dir(tmp_path / "a", sc, law, episodes=6, seed=3, chunk_size=4)
    b = montecarlo.run_to_dir(tmp_path / "b", sc, law, episodes=6, seed=3, chunk_size=4)
    ca, cb = (tmp_path / "a" / "episodes.csv").read_text(), (tmp_path / "b" / "episodes.csv").read_text()
    assert ca == cb and len(ca.splitlines()) == 7
    assert a["episodes_per_s"] is not None
    # resume: a rerun into the same folder reuses the finished chunks and gives the same file
    c = montecarlo.run_to_dir(tmp_path / "a", sc, law, episodes=6, seed=3, chunk_size=4)
    assert c["episodes_per_s"] is None
    assert (tmp_path / "a" / "episodes.csv").read_text() == ca
    for f in ("summary.json", "config.json", "provenance.json", "report.html", "fig7_kcr_vs_scale.png"):
        assert (tmp_path / "a" / f).exists(), f
    prov = json.loads((tmp_path / "a" / "provenance.json").read_text())
    assert prov["git_rev"] and prov["config_hash"]
    # a different seed gives different episodes
    d = montecarlo.evaluate(sc, law, 6, seed=4)
    e = montecarlo.evaluate(sc, law, 6, seed=3)
    assert not np.allclose(d["scale"], e["scale"])
    del b


def test_sharded_over_4_cpu_devices_gives_the_same_numbers():
    """4 forced CPU devices, with and without chunking, against 1 device in the same process."""
    code = textwrap.dedent("""
        import os, json, numpy as np, jax
        from diffscale import rollout, scenarios
        from diffscale.config import LawConfig, ScenarioConfig
        assert len(jax.devices()) == 4, jax.devices()
        sc = ScenarioConfig(duration_s=6.0)
        law = LawConfig(alpha=10.0, timeout_s=5.0)
        env = rollout.make_env(sc, law)
        ep = scenarios.sample(sc, 11, 10)
        one = rollout.run_batch(env, ep, law, devices=jax.devices()[:1])
        four = rollout.run_batch(env, ep, law)
        four_chunked = rollout.run_batch(env, ep, law, chunk_size=4)
        # discrete outcomes must be identical; continuous ones to float32 rounding: XLA's CPU thread
        # partitioning of loops differs with the number of host devices (measured: <= 2 ulp)
        exact = ("estimated", "crashed", "nan", "n_adapt", "delay_steps", "scale", "scene_distance_m")
        bad = []
        for k in one:
            for other in (four, four_chunked):
                if k in exact:
                    ok = np.array_equal(one[k], other[k], equal_nan=True)
                else:
                    ok = np.allclose(one[k], other[k], rtol=1e-5, atol=1e-7, equal_nan=True)
                if not ok:
                    bad.append(k)
        print(json.dumps({"bad": bad, "n": int(one["scale"].shape[0])}))
    """)
    env = dict(os.environ, XLA_FLAGS=(os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4").strip(),
               JAX_PLATFORMS="cpu")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads(r.stdout.strip().splitlines()[-1])
    assert res == {"bad": [], "n": 10}


def test_bootstrap_median_interval_and_pairing():
    from diffscale.montecarlo import abs_errors_with_failures, bootstrap_median
    rng = np.random.default_rng(3)
    a = np.abs(rng.normal(0.0, 0.05, 2000))            # median of |N(0, s)| = 0.6745 s
    lo, hi = bootstrap_median(a, seed=1)
    assert lo < 0.6745 * 0.05 < hi and hi - lo < 0.006
    assert bootstrap_median(a, seed=1) == (lo, hi)     # same seed, same interval
    assert bootstrap_median(a, a) == (0.0, 0.0)        # paired: identical methods differ by exactly 0
    lo, hi = bootstrap_median(a + 0.01, a)             # a uniform shift is recovered
    assert lo == pytest.approx(0.01, abs=1e-9) and hi == pytest.approx(0.01, abs=1e-9)
    with pytest.raises(ValueError, match="differ in length"):
        bootstrap_median(a, a[:10])
    ep = {"estimated": np.array([1, 1, 0]), "crashed": np.array([0, 1, 0]), "scale_error": np.array([-0.1, 0.2, np.nan])}
    np.testing.assert_array_equal(abs_errors_with_failures(ep), [0.1, np.inf, np.inf])
