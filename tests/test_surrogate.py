"""The surrogate law reproduces the hard law as the temperature goes to zero (and exactly in
straight-through mode), open-loop on input sequences and closed-loop in MJX rollouts."""
import numpy as np
import pytest

jax = pytest.importorskip("jax")
import jax.numpy as jnp  # noqa: E402

from diffscale import config, law as L, rollout, scenarios, surrogate as S  # noqa: E402

LAW = config.LawConfig(alpha=10.0, window_samples=20, n_windows=2, n_windows_stable=2, timeout_s=30.0)
STATIC = L.static_from_config(LAW, control="thrust", dt_s=0.01, mass_kg=0.42, max_thrust_n=10.0,
                              max_tilt_rad=0.35)
LP = rollout.law_params(LAW)


def _sequences():
    """Vertical VO velocities that exercise: silence (K climbs to k_max, timeout), noise only (the rising
    gain makes noise alone cross D_thr), one burst (detect, recover), a growing oscillation, and a short
    burst that straddles window boundaries."""
    rng = np.random.default_rng(0)
    T = 3000
    t = np.arange(T) * 0.01
    noise = 0.02 * rng.standard_normal(T)
    burst = noise + 0.3 * np.sin(2 * np.pi * 3 * t) * ((t > 8) & (t < 14))
    growing = noise + 0.02 * np.exp(0.25 * t).clip(0, 40) * np.sin(2 * np.pi * 2.5 * t) * (t < 16)
    late = noise + 0.5 * np.sin(2 * np.pi * 4 * t) * ((t > 12.1) & (t < 12.9))
    return {"silent": 0.0 * t, "noise": noise, "burst": burst, "growing": growing, "late": late}


def _run(impl, v, temp=None, static=STATIC, lp=LP):
    f = jax.jit(lambda v, temp: S.run_law_sequence(impl, lp, static, v, temp=temp))
    return f(jnp.asarray(v, jnp.float32), jnp.float32(1.0 if temp is None else temp))


@pytest.mark.parametrize("name", list(_sequences()))
@pytest.mark.parametrize("mode,temp,rtol", [("soft", 1e-5, 1e-3), ("st", 0.2, 1e-6)])
@pytest.mark.parametrize("k_up_weight,kappa,boost,det,step2,check", [
    (0.5, 0.0, 0.0, L.MEAN_ABS, L.DECREASE, L.WINDOW), (0.0, 0.0, 0.0, L.MEAN_ABS, L.DECREASE, L.WINDOW),
    (0.5, 1.5, 0.0, L.MEAN_ABS, L.DECREASE, L.WINDOW), (0.0, 0.0, 2.0, L.MEAN_ABS, L.DECREASE, L.WINDOW),
    (0.0, 1.0, 0.0, L.RMS, L.DECREASE, L.WINDOW), (0.0, 0.0, 0.0, L.MEAN_ABS, L.FALLBACK, L.WINDOW),
    (0.5, 1.0, 2.0, L.MEAN_ABS, L.FALLBACK, L.WINDOW), (0.0, 0.0, 0.0, L.COVARIANCE, L.DECREASE, L.WINDOW),
    (0.0, 0.0, 0.0, L.MEAN_ABS, L.DECREASE, L.SLIDING), (0.5, 1.0, 2.0, L.MEAN_ABS, L.FALLBACK, L.SLIDING)])
def test_limit_reproduces_hard_law_open_loop(name, mode, temp, rtol, k_up_weight, kappa, boost, det, step2, check):
    """Also with the noise-floor detector (κ > 0), measured the same way in both laws, with the faster
    decrease while D is above the threshold (fall_boost > 0), with the RMS and covariance detectors, with step
    2's fall back to the last gain without detection and the slow rise to the next detection (step2 "fallback")
    and with step 2's stability tested every tick on a sliding window (stable_check "sliding")."""
    v = _sequences()[name]
    static = STATIC._replace(k_up_weight=k_up_weight, fall_boost=boost, detector=det, step2=step2, stable_check=check)
    lp = LP._replace(noise_floor_gain=jnp.float32(kappa))
    sh, (kh, ph, dh) = _run(None, v, static=static, lp=lp)
    ss, (ks, ps, ds) = _run(S.SurrogateLaw(mode), v, temp, static=static, lp=lp)
    # same phase switches at the same ticks, same gains, same K_cr
    np.testing.assert_array_equal(np.asarray(ph), np.asarray(ps))
    np.testing.assert_allclose(np.asarray(ks), np.asarray(kh), rtol=rtol)
    assert int(ss.phase) == int(sh.phase)
    for a, b in ((ss.k_up, sh.k_up), (ss.k_down, sh.k_down)):
        np.testing.assert_allclose(float(a), float(b), rtol=rtol, atol=1e-6)
    if int(sh.phase) == L.DONE:
        assert abs(float(ss.t_est_s) - float(sh.t_est_s)) < 1e-3
    np.testing.assert_allclose(float(ss.scale_est), float(sh.scale_est), rtol=rtol)
    if int(sh.phase) == L.DONE:       # the estimate is the weighted end gains over alpha, in both laws
        k_cr = k_up_weight * float(sh.k_up) + (1 - k_up_weight) * float(sh.k_down)
        np.testing.assert_allclose(float(sh.scale_est), k_cr / float(LP.alpha), rtol=1e-6)


@pytest.mark.parametrize("name", list(_sequences()))
@pytest.mark.parametrize("step2,check", [(L.FALLBACK, L.SLIDING), (L.FALLBACK, L.WINDOW), (L.DECREASE, L.WINDOW)])
def test_limit_reproduces_hard_law_with_a_quieter_stable_test(name, step2, check):
    """``stable_fraction`` < 1 (step 2's stable test at a share of D_thr): the zero-temperature limit still switches
    at the hard law's ticks with its gains."""
    static = STATIC._replace(step2=step2, stable_check=check, stable_fraction=0.4, k_up_weight=0.0)
    sh, (kh, ph, _) = _run(None, _sequences()[name], static=static)
    ss, (ks, ps, _) = _run(S.SurrogateLaw("soft"), _sequences()[name], 1e-5, static=static)
    np.testing.assert_array_equal(np.asarray(ph), np.asarray(ps))
    np.testing.assert_allclose(np.asarray(ks), np.asarray(kh), rtol=1e-3)
    np.testing.assert_allclose(float(ss.scale_est), float(sh.scale_est), rtol=1e-3)


def test_sequences_cover_both_outcomes():
    """The sequences above hit detection + recovery and also a timeout (so the test means something)."""
    phases = {name: int(_run(None, v)[0].phase) for name, v in _sequences().items()}
    assert phases["silent"] == L.FAILED
    assert phases["burst"] == L.DONE and phases["noise"] == L.DONE


def test_fallback_sequences_rise_again_to_the_next_detection():
    """step2 "fallback": after a detection the gain drops to the last gain without detection and, once a window
    there is stable, rises slowly until D exceeds D_thr again; that gain is k_down."""
    static = STATIC._replace(step2=L.FALLBACK)
    for name in ("noise", "burst"):
        sh, (kh, ph, _) = _run(None, _sequences()[name], static=static)
        kh, ph = np.asarray(kh), np.asarray(ph)
        assert int(sh.phase) == L.DONE, name
        i = int(np.argmax(ph == L.FALLING))                 # first tick after the detection
        rungs = np.unique(kh[:i][ph[:i] == L.RISING])
        assert kh[i] == pytest.approx(rungs[-2]) and kh[i] < kh[i - 1], name   # at once, to the rung before
        fall = kh[i:][ph[i:] == L.FALLING]
        assert fall[-1] > fall.min() and float(sh.k_down) == pytest.approx(fall[-1]), name   # rose to k_down
        assert float(sh.k_down) > kh[i], name


def test_soft_weights_are_a_partition_and_smooth():
    v = _sequences()["burst"]
    ss, _ = _run(S.SurrogateLaw("soft"), v, 0.3)
    total = float(ss.w_rise + ss.w_fall + ss.w_done)
    assert abs(total - 1.0) < 1e-5
    sf, _ = _run(S.SurrogateLaw("soft"), v, 0.3, static=STATIC._replace(step2=L.FALLBACK))
    assert abs(float(sf.w_rise + sf.w_fall + sf.w_creep + sf.w_done) - 1.0) < 1e-5
    # at a finite temperature the end gains are averages over several ticks, not the hard picks
    sh, _ = _run(None, v)
    assert float(ss.k_up) != float(sh.k_up)


def test_gradient_flows_through_latches():
    v = jnp.asarray(_sequences()["burst"], jnp.float32)

    def k_cr(theta):
        lp = LP._replace(d_thr=jnp.exp(theta[0]), decrease_rate_per_s=jnp.exp(theta[1]))
        s, _ = S.run_law_sequence(S.SurrogateLaw("soft"), lp, STATIC, v, temp=0.2)
        return L.critical_gain(STATIC, s.k_up, s.k_down)

    g = jax.grad(k_cr)(jnp.log(jnp.array([LAW.d_thr, LAW.decrease_rate_per_s], jnp.float32)))
    assert np.all(np.isfinite(np.asarray(g)))
    assert float(jnp.abs(g[1])) > 0          # a faster decrease lowers k_down


def test_rollout_metrics_match_hard_law_at_zero_temperature():
    sc = config.ScenarioConfig(duration_s=8.0)
    law = config.LawConfig(alpha=10.0, window_samples=20, n_windows=2, n_windows_stable=2, timeout_s=8.0)
    ep = scenarios.sample(sc, 3, 4)
    hard = rollout.run_batch(rollout.make_env(sc, law), ep, law)
    soft = rollout.run_batch(rollout.make_env(sc, law, law_impl=S.SurrogateLaw("soft", 1e-6)), ep, law)
    assert np.isfinite(hard["k_cr_est"]).sum() >= 2          # some episodes estimate within 8 s
    for k in ("k_up", "k_down", "k_cr_est", "scale_error", "t_est_s", "peak_amp_m", "n_adapt"):
        np.testing.assert_allclose(soft[k], hard[k], rtol=2e-3, atol=1e-4, err_msg=k)
    np.testing.assert_array_equal(soft["estimated"], hard["estimated"])
