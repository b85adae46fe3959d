"""Noise-model fit recovers known parameters; the TOML has the study's schema."""
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np

from vo.noise_fit import DEFAULT_SCENARIOS, estimate_latency_s, fit_noise_model, noise_toml

REPO = Path(__file__).resolve().parents[2]


def synthetic_raw(sigma, over, latency_s, lam=4.0, seed=0, duration_s=60.0, rate_hz=30.0, loss_at=()):
    """A fake VO run following the study's model exactly (VO units = metres / lam)."""
    rng = np.random.default_rng(seed)
    t = np.arange(int(duration_s * rate_hz)) / rate_hz
    w = 2 * np.pi * 1.0
    p = np.column_stack([0.02 * np.sin(0.1 * t), 0.02 * np.cos(0.13 * t), 0.1 * np.sin(w * t)])
    v = np.column_stack([0.002 * np.cos(0.1 * t), -0.0026 * np.sin(0.13 * t), 0.1 * w * np.cos(w * t)])
    v_lag = 0.1 * w * np.cos(w * (t - latency_s))
    vz = v_lag + rng.normal(0, sigma, len(t)) + np.sign(v_lag) * rng.exponential(over, len(t))
    v_meas = np.column_stack([v[:, 0], v[:, 1], vz]) / lam
    ok = np.ones(len(t), bool)
    lost, init = [], [0.0]
    for tl in loss_at:
        k = np.searchsorted(t, tl)
        ok[k:k + 15] = False
        lost.append(t[k])
        init.append(t[k + 15])
    return dict(t_s=t, ok=ok, position=p / lam, velocity=v_meas, map_id=np.zeros(len(t), int), gt_position=p,
                gt_velocity=v, lost_t_s=np.array(lost), init_t_s=np.array(init))


def test_latency_from_cross_correlation():
    t = np.arange(0, 30, 0.01)
    x = np.sin(2 * np.pi * 0.7 * t) + 0.3 * np.sin(2 * np.pi * 1.9 * t)
    y = np.interp(t - 0.083, t, x)
    assert abs(estimate_latency_s(y, x, 0.01) - 0.083) < 0.005


def test_fit_recovers_known_parameters():
    raw = {2.0: synthetic_raw(0.01, 0.005, 0.05, seed=1),
           6.0: synthetic_raw(0.03, 0.02, 0.05, seed=2, loss_at=(20.0, 40.0))}
    fit = fit_noise_model(raw)
    a, b = fit["per_distance"]
    assert abs(fit["latency_s"] - 0.05) < 0.01
    assert abs(a["velocity_sigma_mps"] - 0.01) < 0.003 and abs(b["velocity_sigma_mps"] - 0.03) < 0.008
    assert abs(a["overestimation_mps"] - 0.005) < 0.003 and abs(b["overestimation_mps"] - 0.02) < 0.005
    assert a["dropout_rate_per_s"] == 0 and abs(b["dropout_rate_per_s"] - 2 / (len(raw[6.0]["t_s"]) / 30 - 1)) < 1e-3
    assert abs(b["dropout_duration_s"] - 0.5) < 0.05


def test_toml_schema_and_scenario_base(tmp_path):
    fit = fit_noise_model({d: synthetic_raw(0.01 * d, 0.002 * d, 0.03, seed=int(d)) for d in (2.0, 4.0, 6.0, 8.0, 10.0)})
    doc = tomllib.loads(noise_toml(fit))
    assert doc["scenarios"] == DEFAULT_SCENARIOS
    vn = doc["vo_noise"]
    assert vn["distance_m"] == [2.0, 4.0, 6.0, 8.0, 10.0]
    for k in ("velocity_sigma_mps", "overestimation_mps", "dropout_rate_per_s", "dropout_duration_s"):
        assert len(vn[k]) == 5 and all(isinstance(x, float) and x >= 0 for x in vn[k])
    assert isinstance(vn["latency_s"], float)
    assert vn["velocity_sigma_mps"] == sorted(vn["velocity_sigma_mps"])  # noise grows with distance here
    base = {"scenarios": dict(DEFAULT_SCENARIOS, control="velocity", rate_hz=50.0), "vo_noise": {"old": 1}}
    doc2 = tomllib.loads(noise_toml(fit, base))
    assert doc2["scenarios"]["control"] == "velocity" and doc2["scenarios"]["rate_hz"] == 50.0
    assert "old" not in doc2["vo_noise"]


def test_calibrate_cli_reads_benchmark_raw(tmp_path):
    sys.path.insert(0, str(REPO / "sweeps"))
    from vo_benchmark import save_raw
    save_raw(tmp_path / "raw.npz", {d: synthetic_raw(0.02, 0.01, 0.0, seed=int(d), duration_s=20) for d in (2.0, 6.0)})
    base = tmp_path / "base.toml"
    base.write_text('[scenarios]\ncontrol = "thrust"\nrate_hz = 200.0\nscale = [0.5, 2.0]\n')
    out = tmp_path / "noise.toml"
    r = subprocess.run([sys.executable, "sweeps/calibrate_vo_noise.py", "--benchmark", str(tmp_path), "--out", str(out),
                        "--scenario-base", str(base)], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    doc = tomllib.loads(out.read_text())
    assert doc["scenarios"]["rate_hz"] == 200.0 and doc["vo_noise"]["distance_m"] == [2.0, 6.0]
    r = subprocess.run([sys.executable, "sweeps/calibrate_vo_noise.py", "--benchmark", str(tmp_path / "nope"), "--out",
                        str(out)], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and r.stderr.startswith("error:") and "Traceback" not in r.stderr
