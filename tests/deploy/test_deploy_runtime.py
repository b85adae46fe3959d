"""deploy.runtime: numpy-only imports, and parity with the study's law under JAX (float64)."""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from diffscale import law as L
from diffscale.config import LawConfig
from deploy.artifact import build_artifact, vehicle_block
from deploy.runtime import Estimator, law_static

HERE = Path(__file__).resolve().parent


def test_runtime_imports_no_jax_no_mujoco():
    code = ("import sys, json; import deploy.runtime, deploy.artifact, deploy.safety, deploy.log; "
            "print(json.dumps(sorted(m for m in sys.modules if m.split('.')[0] in ('jax', 'jaxlib', 'mujoco', 'optax'))))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert json.loads(out.strip().splitlines()[-1]) == []


def _parity_artifact(step2="decrease", detector="mean_abs", stable_check="window"):
    law = LawConfig(window_samples=10, n_windows=2, n_windows_stable=2, timeout_s=3.5, k0=1.0, step2=step2,
                    detector=detector, stable_check=stable_check)
    return build_artifact(law, control="thrust", rate_hz=100.0, vehicle=vehicle_block("ardrone"),
                          limits={"scale_min": 1e-3, "scale_max": 1e9})


def _inputs(n_seq=120, n_t=400, seed=0):
    """Random VO sequences whose oscillation grows at random rates, with random dropouts."""
    rng = np.random.default_rng(seed)
    t = np.arange(n_t) * 0.01
    vel = np.zeros((n_seq, n_t, 3))
    growth = rng.uniform(0.05, 3.0, n_seq)
    freq = rng.uniform(3.0, 20.0, n_seq)
    vel[:, :, 2] = (rng.uniform(0.001, 0.02, (n_seq, 1)) * np.exp(growth[:, None] * t[None])
                    * np.sin(2 * np.pi * freq[:, None] * t[None]) + 0.005 * rng.normal(size=(n_seq, n_t)))
    vel[:, :, :2] = 0.01 * rng.normal(size=(n_seq, n_t, 2))
    pos = np.cumsum(vel, axis=1) * 0.01 + rng.normal(0, 0.1, (n_seq, 1, 3))
    valid = rng.uniform(size=(n_seq, n_t)) > 0.05
    params = np.stack([rng.uniform(0.05, 1.5, n_seq), rng.uniform(0.1, 0.6, n_seq), rng.uniform(5, 60, n_seq),
                       rng.uniform(0.5, 5.0, n_seq), rng.uniform(0.05, 0.5, n_seq)], axis=1)
    return pos, vel, valid, params


@pytest.mark.parametrize("step2,detector,stable_check", [("decrease", "mean_abs", "window"),
                                                         ("fallback", "mean_abs", "window"),
                                                         ("decrease", "covariance", "window"),
                                                         ("decrease", "mean_abs", "sliding"),
                                                         ("fallback", "mean_abs", "sliding")])
def test_runtime_matches_jax_law(tmp_path, step2, detector, stable_check):
    pytest.importorskip("jax", reason="the parity reference is the study's JAX law ([sim]); .[deploy] has no JAX")
    art = _parity_artifact(step2, detector, stable_check)
    static = law_static(art)
    pos, vel, valid, params = _inputs()
    np.savez(tmp_path / "in.npz", pos=pos, vel=vel, valid=valid, params=params, static=np.array(static, float))
    subprocess.run([sys.executable, str(HERE / "parity_jax_law.py"), str(tmp_path / "in.npz"), str(tmp_path / "out.npz")],
                   check=True, capture_output=True, text=True)
    ref = np.load(tmp_path / "out.npz")
    assert bool(ref["x64"])
    n_switch_seqs = 0
    for b in range(len(params)):
        est = Estimator(art)
        est.params = L.LawParams(*[float(x) for x in params[b]])
        est.reset(pos[b, 0])
        ks, phs = [], []
        for i in range(pos.shape[1]):
            c = est.step(pos[b, i], vel[b, i], valid[b, i])
            ks.append(c.k)
            phs.append(c.phase)
            assert c.clamped == ()
        np.testing.assert_allclose(ks, ref["k"][b], rtol=1e-6, err_msg=f"gain sequence {b}")
        np.testing.assert_array_equal(phs, ref["phase"][b], err_msg=f"mode switches {b}")
        n_switch_seqs += len(set(phs)) > 1
    # the inputs exercise detection, RTF entry and time-outs, not just the rising phase
    all_phases = set(np.unique(ref["phase"]).tolist())
    assert {L.RISING, L.FALLING, L.DONE, L.FAILED} <= all_phases
    assert n_switch_seqs >= 100


def test_runtime_clamps_scale_and_reports_it():
    law = LawConfig(k0=1.0, alpha=100.0)
    art = build_artifact(law, control="thrust", rate_hz=100.0, vehicle=vehicle_block("ardrone"),
                         limits={"scale_min": 0.05, "scale_max": 50.0})
    est = Estimator(art)
    est.reset()
    c = est.step(np.zeros(3), np.zeros(3), True)
    assert c.scale == pytest.approx(0.05) and "scale" in c.clamped      # λ' = 1/100 clamped up to 0.05
    assert abs(c.u_z) <= est.static.u_max and np.all(np.abs(c.a_xy) <= est.static.a_xy_max)


def test_oscillation_limit_scale_is_the_fixed_gain_boundary():
    """issue 12: while adapting the flight's oscillation limit reads the VO amplitude with K/α_0(N), the fixed-gain
    boundary (≥ λ while the law's own oscillation grows), not λ' = K/α: α = alpha_factor·α_0 is
    calibrated on where the law ends (k_down), so λ' reads λ k/k_down (2-3x) too high near the detection. An
    artifact without a delay calibration keeps λ'; after the estimate the limit is not applied (RTF: λ̂)."""
    from deploy.artifact import boundary_alpha
    law = LawConfig(k0=2.0, alpha=3.0)
    veh = vehicle_block("ardrone")
    plain = build_artifact(law, control="thrust", rate_hz=100.0, vehicle=veh)
    delay = build_artifact(law, control="thrust", rate_hz=100.0, vehicle=veh, provenance={"alpha_model": {
        "mode": "delay", "alpha_factor": 0.6, "delay_steps": 1, "alpha_by_delay_steps": [4.0, 3.0]}})
    assert boundary_alpha(plain) == pytest.approx(3.0) and boundary_alpha(delay) == pytest.approx(5.0)
    for art, want in ((plain, 2.0 / 3.0), (delay, 2.0 / 5.0)):
        est = Estimator(art)
        est.reset()
        est.step(np.zeros(3), np.zeros(3), True)
        assert est.scale == pytest.approx(2.0 / 3.0)               # λ' = K/α is what the law flies
        assert est.monitor_scale == pytest.approx(want)
