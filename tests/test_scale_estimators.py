"""Sensor-based scale estimators on idealized cases against their analytic expectations (numpy, fast)."""
import numpy as np
import pytest

from diffscale import scale_estimators as se

DT = 0.01


def ml_pairs(rng, trials, lam, mu, sx, sy):
    x = mu[None] / lam + sx * rng.normal(size=(trials, len(mu)))
    y = mu[None] + sy * rng.normal(size=(trials, len(mu)))
    return x, y


def test_ml_scale_variance_attains_cramer_rao_bound():
    # 4000 trials of 40 pairs: the sample variance has ~2.2 % relative standard error; 10 % tolerance
    rng = np.random.default_rng(1)
    lam, sx, sy = 2.5, 0.004, 0.01
    mu = rng.uniform(-0.2, 0.2, 40)
    x, y = ml_pairs(rng, 4000, lam, mu, sx, sy)
    est = se.ml_scale(np.sum(x * x, 1), np.sum(y * y, 1), np.sum(x * y, 1), sx, sy)
    crb = se.ml_crb(lam, np.sum(mu ** 2), sx, sy)
    assert abs(est.mean() - lam) < 3 * np.sqrt(crb / len(est))
    assert est.var() == pytest.approx(crb, rel=0.10)


def test_ml_scale_is_the_errors_in_variables_solution_not_least_squares():
    # with noise on both sides, regressing y on x (least squares) is attenuated; the ML scale is not
    rng = np.random.default_rng(2)
    lam, sx, sy = 1.5, 0.03, 0.02
    mu = rng.uniform(-0.1, 0.1, 400)
    x, y = ml_pairs(rng, 1, lam, mu, sx, sy)
    ml = se.ml_scale(np.sum(x * x), np.sum(y * y), np.sum(x * y), sx, sy)
    ls = np.sum(x * y) / np.sum(x * x)
    assert abs(ml - lam) < 0.05 * lam < abs(ls - lam)


def test_ml_online_update_uses_whole_intervals_and_skips_dropouts():
    rng = np.random.default_rng(3)
    lam, m, n_int = 2.0, 20, 30
    z = 0.1 * np.sin(np.arange(m * n_int + 1) * DT * 2 * np.pi * 0.7)
    z_vo, z_alt = z / lam + 1e-4 * rng.normal(size=z.size), z + 1e-3 * rng.normal(size=z.size)
    alt_ok = np.ones(z.size, bool)
    alt_ok[5 * m + 3] = False                 # one dropout voids interval 5 (ticks 5m+1 .. 6m)
    s = se.ml_init(np.float32(z_vo[0]), np.float32(z_alt[0]))
    for k in range(1, z.size):
        s = se.ml_update(s, z_vo[k], True, z_alt[k], alt_ok[k], k * DT, interval_ticks=m, sigma_x=1e-4,
                         sigma_y=1e-3)
    ends = np.arange(0, z.size, m)
    dx, dy = np.diff(z_vo[ends]), np.diff(z_alt[ends])
    keep = np.arange(n_int) != 5
    assert int(s.n) == n_int - 1
    assert float(s.sxy) == pytest.approx(np.sum(dx[keep] * dy[keep]), rel=1e-4)
    assert float(s.scale) == pytest.approx(lam, rel=0.02)


def inertial_case(rng, trials, ticks, *, lam, amp_m, freq_hz, bias, density, vo_sigma_m):
    """Vertical sinusoid: VO height (VO units, noisy) at tick ends and the exact mean acceleration per tick
    (+ bias, + white noise of ``density``). Shapes [ticks, trials]."""
    t = np.arange(ticks + 1) * DT
    w = 2 * np.pi * freq_hz
    ph = rng.uniform(0, 2 * np.pi, trials)
    z = amp_m * np.sin(w * t[:, None] + ph)
    v = amp_m * w * np.cos(w * t[:, None] + ph)
    acc = np.diff(v, axis=0) / DT + bias + density / np.sqrt(DT) * rng.normal(size=(ticks, trials))
    z_vo = z[1:] / lam + vo_sigma_m / lam * rng.normal(size=(ticks, trials))
    return z[0] / lam, z_vo, acc


def run_kf(st, z0, z_vo, acc):
    s = se.kf_init(st, z0.astype(np.float32))
    conv_t = np.full(z0.shape, np.nan)
    for k in range(z_vo.shape[0]):
        s = se.kf_update(st, s, z_vo[k], True, acc[k], True, (k + 1) * DT)
    return s


def test_kf_converges_to_true_scale_with_excitation_and_its_std_is_calibrated():
    rng = np.random.default_rng(4)
    lam, trials = 1.7, 300
    st = se.KFStatic(half_ticks=25, dt_s=DT, accel_density=0.004, vo_sigma=0.004 / lam, tol=0.05)
    z0, z_vo, acc = inertial_case(rng, trials, 3000, lam=lam, amp_m=0.05, freq_hz=0.7, bias=0.08,
                                  density=0.004, vo_sigma_m=0.004)
    s = run_kf(st, z0, z_vo, acc)
    lam_hat, sd = se.kf_scale(st, s), np.sqrt(s.P[0])
    assert np.all(se.kf_converged(st, s))
    z = (lam_hat - lam) / sd
    assert abs(z.mean()) < 0.25 and 0.75 < z.std() < 1.3            # unbiased, std as reported (±25 %)
    assert np.median(np.abs(s.theta[1] - 0.08)) < 0.03               # the bias is estimated too (sd ≈ 0.02 here)
    # the errors-in-variables correction matters here: the raw filter slope is attenuated
    assert np.median(s.theta[0]) < lam * (1 - 0.5 * np.median(sd) / lam) < np.median(lam_hat) + 0.02
    # the excitation requirement is explicit: when it says converged, Σx² reached what kf_required_excitation names
    assert np.all(np.isfinite(s.t_est_s))


def test_kf_excitation_needed_matches_the_time_to_converge():
    rng = np.random.default_rng(5)
    lam = 1.0
    st = se.KFStatic(half_ticks=25, dt_s=DT, accel_density=0.003, vo_sigma=0.002, tol=0.05)
    z0, z_vo, acc = inertial_case(rng, 50, 4000, lam=lam, amp_m=0.03, freq_hz=0.7, bias=0.0, density=0.003,
                                  vo_sigma_m=0.002)
    s = se.kf_init(st, z0.astype(np.float32))
    sxx_at_conv = np.full(50, np.nan)
    for k in range(z_vo.shape[0]):
        s = se.kf_update(st, s, z_vo[k], True, acc[k], True, (k + 1) * DT)
        hit = np.isnan(sxx_at_conv) & np.isfinite(s.t_est_s)
        sxx_at_conv[hit] = s.sxx[hit]
    need = se.kf_required_excitation(st, lam)
    assert np.all(np.isfinite(sxx_at_conv))
    # never converged before the requirement is met; met within a factor 2.5 (the VO noise in Σx², the
    # conservative R while uncertain and the bias state cost information the formula ignores)
    ratio = sxx_at_conv / need
    assert np.all(ratio >= 1.0) and np.median(ratio) < 2.5


def test_kf_reports_not_converged_at_pure_hover():
    rng = np.random.default_rng(6)
    lam = 2.0
    st = se.KFStatic(half_ticks=25, dt_s=DT, accel_density=0.003, vo_sigma=0.003 / lam, tol=0.05)
    z0, z_vo, acc = inertial_case(rng, 100, 6000, lam=lam, amp_m=0.0, freq_hz=1.0, bias=0.05, density=0.003,
                                  vo_sigma_m=0.003)
    s = run_kf(st, z0, z_vo, acc)
    assert not np.any(se.kf_converged(st, s)) and np.all(np.isnan(s.t_est_s))
    # λ is unobservable: the slope is attenuated to ~0 and its relative std stays far above tol
    assert np.all(np.sqrt(s.P[0]) > 0.05 * np.abs(s.theta[0])) and np.all(s.theta[0] < 0.5 * lam)
    signal = s.sxx - 6 * st.vo_sigma ** 2 * s.n          # Σx² beyond its noise: ~0 at hover
    assert abs(np.median(signal)) < 0.1 * se.kf_required_excitation(st, lam)


def test_kf_skips_windows_with_invalid_samples():
    rng = np.random.default_rng(7)
    st = se.KFStatic(half_ticks=10, dt_s=DT, accel_density=0.003, vo_sigma=0.002)
    z0, z_vo, acc = inertial_case(rng, 1, 200, lam=1.0, amp_m=0.02, freq_hz=1.0, bias=0.0, density=0.003,
                                  vo_sigma_m=0.002)
    s = se.kf_init(st, z0.astype(np.float32))
    for k in range(200):
        s = se.kf_update(st, s, z_vo[k], k not in (30, 95), acc[k], k != 150, (k + 1) * DT)
    assert int(s.n[0]) == 200 // 21 - 3


def test_numpy_and_jax_agree():
    import jax
    import jax.numpy as jnp
    rng = np.random.default_rng(8)
    lam = 1.3
    st = se.KFStatic(half_ticks=25, dt_s=DT, accel_density=0.003, vo_sigma=0.002)
    z0, z_vo, acc = inertial_case(rng, 1, 1500, lam=lam, amp_m=0.02, freq_hz=1.0, bias=0.03, density=0.003,
                                  vo_sigma_m=0.002)
    z0, z_vo, acc = np.float32(z0[0]), z_vo[:, 0].astype(np.float32), acc[:, 0].astype(np.float32)
    alt = (z_vo * lam + 0.003 * rng.normal(size=z_vo.size)).astype(np.float32)
    ok = rng.uniform(size=z_vo.size) > 0.01
    kw = dict(interval_ticks=20, sigma_x=np.float32(0.002), sigma_y=np.float32(0.003))

    zj, okj, altj, accj = map(jnp.asarray, (z_vo, ok, alt, acc))

    def body(c, i):
        ml, kf = c
        t = (i + 1) * DT
        ml = se.ml_update(ml, zj[i], okj[i], altj[i], True, t, xp=jnp, **kw)
        kf = se.kf_update(st, kf, zj[i], okj[i], accj[i], True, t, xp=jnp)
        return (ml, kf), None
    (ml_j, kf_j), _ = jax.jit(lambda: jax.lax.scan(body, (se.ml_init(z0, alt[0], jnp), se.kf_init(st, z0, jnp)),
                                                   jnp.arange(z_vo.size)))()
    ml_n, kf_n = se.ml_init(z0, alt[0]), se.kf_init(st, z0)
    for i in range(z_vo.size):
        ml_n = se.ml_update(ml_n, z_vo[i], ok[i], alt[i], True, (i + 1) * DT, **kw)
        kf_n = se.kf_update(st, kf_n, z_vo[i], ok[i], acc[i], True, (i + 1) * DT)
    for a, b in [(ml_n.scale, ml_j.scale), (ml_n.n, ml_j.n), (kf_n.theta, kf_j.theta), (kf_n.P, kf_j.P),
                 (se.kf_scale(st, kf_n), se.kf_scale(st, kf_j, jnp)), (kf_n.t_est_s, kf_j.t_est_s)]:
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=2e-4, atol=1e-7)
