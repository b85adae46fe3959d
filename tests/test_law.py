"""The hard estimator law (eqs. 25-30) on hand-made |u| sequences, in plain numpy."""
import numpy as np
import pytest

from diffscale import law as L
from diffscale.config import LawConfig

DT = 0.01


def make(control="thrust", mass=2.0, **kw):
    cfg = LawConfig(**{"window_samples": 10, "n_windows": 3, "n_windows_stable": 2, "p_gain": 0.5,
                       "d_thr": 1.5, "alpha": 4.0, "k0": 2.0, "decrease_rate_per_s": 0.5, **kw})
    p = L.params_from_config(cfg)
    st = L.static_from_config(cfg, control=control, dt_s=DT, mass_kg=mass, max_thrust_n=8 * mass * 9.81,
                              max_tilt_rad=0.3)
    return p, st, L.init(p, st, np)


def feed(p, st, s, values):
    for v in values:
        s = L.detector_update(p, st, s, np.float64(v), np)
    return s


def test_eq29_update_at_end_of_main_window():
    p, st, s = make(mass=2.0)
    c = 1.0                                   # |u| = 1 N, m = 2 kg -> D = 0.5 m/s^2 (eq. 25)
    s = feed(p, st, s, [c] * 29)
    assert s.k == 2.0 and s.count == 29 and s.d == pytest.approx(0.5)
    s = feed(p, st, s, [c])
    d = 0.5
    assert s.k == pytest.approx(2.0 + 0.5 * 2.0 * (1.5 - d) / d)      # eq. 29
    assert s.count == 0 and s.d == 0.0 and s.n_adapt == 1 and s.phase == L.RISING
    assert s.scale_est == pytest.approx(s.k / 4.0)                      # eq. 30


def test_step_is_limited_when_d_is_tiny():
    p, st, s = make()
    s = feed(p, st, s, [1e-9] * 30)
    assert s.k == pytest.approx(2.0 * (1 + 1.0))


def test_window_max_only_counts_samples_of_the_current_window():
    p, st, s = make(mass=1.0)
    s = feed(p, st, s, [0.0] * 5 + [1.0] * 4)
    assert s.d == 0.0                        # fewer than W samples in the window: no D yet
    s = feed(p, st, s, [1.0])
    assert s.d == pytest.approx(0.5)         # 5 ones in the last 10 samples
    s = feed(p, st, s, [0.0] * 10)
    assert s.d == pytest.approx(0.5)         # D is the running maximum (eq. 25)


def test_detection_then_slow_decrease_then_stable_gives_mean_of_end_gains():
    p, st, s = make(mass=1.0)
    s = feed(p, st, s, [2.0] * 10)           # D = 2 > 1.5 at the 10th sample
    assert s.phase == L.FALLING and s.k_up == 2.0 and s.count == 0
    k = s.k
    s = feed(p, st, s, [2.0] * 20)           # still oscillating: window restarts, K keeps decaying
    assert s.phase == L.FALLING
    assert s.k == pytest.approx(k * np.exp(-0.5 * DT * 20))
    s = feed(p, st, s, [0.1] * 19)
    assert s.phase == L.FALLING
    s2 = feed(p, st, s, [0.1])
    assert s2.phase == L.DONE
    assert s2.k_down == pytest.approx(s.k)   # gain at which stability returned
    assert s2.scale_est == pytest.approx(0.5 * (2.0 + s.k) / 4.0)
    assert np.isfinite(s2.t_est_s) and s2.t_est_s == pytest.approx(DT * 50)
    s3 = feed(p, st, s2, [5.0] * 50)         # after the estimate nothing changes any more
    assert s3.phase == L.DONE and s3.k == s2.k and s3.scale_est == s2.scale_est


def test_velocity_mode_has_no_mass():
    p, st, s = make(control="velocity", mass=3.0)
    s = feed(p, st, s, [1.0] * 10)
    assert s.d == pytest.approx(1.0)         # eq. 28


def test_timeout_fails_and_keeps_last_pseudo_scale():
    p, st, s = make(timeout_s=0.2)
    s = feed(p, st, s, [0.01] * 25)
    assert s.phase == L.FAILED
    assert s.scale_est == pytest.approx(s.k / 4.0)


def _meas(z=0.0, vz=0.0, valid=True, xy=(0.0, 0.0), vxy=(0.0, 0.0)):
    return L.Measurement(pos=np.array([xy[0], xy[1], z]), vel=np.array([vxy[0], vxy[1], vz]),
                         valid=np.bool_(valid))


def test_commands_adaptive_and_clamped():
    p, st, s = make(mass=1.0)
    u, a = L.command(p, st, s, _meas(vz=0.3, xy=(0.1, 0.0)), np)
    assert u == pytest.approx(-2.0 * 0.3)                              # eq. 5 on unscaled velocity
    lam = 2.0 / 4.0
    assert a[0] == pytest.approx(lam * (-st.xy_kp * 0.1))              # PID output scaled by λ' (eq. 30)
    u, a = L.command(p, st, s, _meas(vz=1e6, xy=(-1e6, 1e6)), np)
    assert abs(u) == pytest.approx(st.u_max) and np.all(np.abs(a) <= st.a_xy_max + 1e-12)
    pv, stv, sv = make(control="velocity")
    u, _ = L.command(pv, stv, sv, _meas(z=0.05), np)
    assert u == pytest.approx(2.0 * (0.0 - 0.05))                      # eq. 37


def test_rms_detector_removes_the_noise_power_the_mean_abs_detector_cannot():
    """A sine of amplitude A on the command plus white noise of RMS σ: with the measured noise removed the RMS
    detector reads the sine's RMS A/√2 (within sampling error); mean |u| less the same floor stays biased
    (E|s + n| − E|n| is far below E|s| when σ is comparable to A)."""
    rng = np.random.default_rng(1)
    m, A, sigma, W = 2.0, 1.0, 1.5, 4000
    t = np.arange(W) * DT
    u = A * np.sin(2 * np.pi * 3.0 * t) + sigma * rng.standard_normal(W)
    for det, expect in (("rms", A / np.sqrt(2)), ("mean_abs", 2 * A / np.pi)):
        p, st, s = make(mass=m, detector=det, window_samples=W, noise_floor_gain=1.0)
        # the floor as the law measures it at K = 1: ν̂ = E|n| of the command noise (fl_sum / fl_n / √2)
        s = s._replace(k=1.0, fl_sum=np.sqrt(2) * sigma * np.sqrt(2 / np.pi) * 1000.0, fl_n=1000.0)
        d = L.detector_value(p, st, s, np.sum(L.detector_sample(p, st, s, u, np)), np)
        if det == "rms":
            assert d * m == pytest.approx(expect, rel=0.05)
        else:
            assert d * m < 0.6 * expect            # the paper's floor subtraction loses most of the sine
    with pytest.raises(Exception, match="law.detector = 'power'"):
        LawConfig(detector="power")


def _detector_after(u, **kw):
    """The hard law's D after one sub-window of commands ``u`` (K = k0 = 1 held: no detection, no window end),
    stepped through ``estimator_step`` so that the covariance detector's delay line runs as in flight."""
    W = len(u)
    p, st, s = make(mass=1.0, k0=1.0, d_thr=1e9, window_samples=W, n_windows=2, **kw)
    for v in u:
        s, _ = L.estimator_step(p, st, s, _meas(vz=-v), np)        # u = K (−v_z) = v at K = 1
    return float(s.d), p, st


def test_covariance_detector_reads_the_critical_oscillation_and_not_broadband_noise():
    """``covariance``: −u(t)·u(t − L) at the critical half period L. White noise alone reads far below its RMS
    (only the sampling spread of the products is left); a sine at the critical period reads its RMS A/√2 with or
    without the noise; the RMS detector (no floor) reads the noise power as well."""
    rng = np.random.default_rng(3)
    W, A, sigma, alpha = 2000, 1.0, 1.0, 8.0
    lag = int(L.covariance_lag(L.LawParams(1.0, 0.1, alpha, 1.0, 0.1), make(mass=1.0)[1], np))
    assert lag == round(np.pi / (alpha * DT)) == 39
    noise = sigma * rng.standard_normal(W)
    sine = A * np.sin(np.pi * np.arange(W) / lag)                  # period 2 L
    d_noise, *_ = _detector_after(noise, detector="covariance", alpha=alpha)
    d_rms, *_ = _detector_after(noise, detector="rms", alpha=alpha)
    d_sine, *_ = _detector_after(sine + noise, detector="covariance", alpha=alpha)
    assert d_rms == pytest.approx(sigma, rel=0.05)
    assert d_noise < 0.25 * sigma
    assert d_sine == pytest.approx(A / np.sqrt(2), rel=0.1)


def test_covariance_lag_is_the_theory_critical_half_period():
    """For a pure delay of N ticks the critical pole sits at angle π/(2N + 1) (its half period 2N + 1 ticks):
    the lag from the fixed-gain α = K_cr/λ of the theory is that, in thrust and velocity mode (m = 1)."""
    from diffscale import theory
    for n in (1, 2, 5, 8):
        p, st, _ = make(mass=0.42, detector="covariance")
        a = theory.critical_gain(1.0, mass_kg=0.42, ts_s=DT, delay_steps=n)
        assert int(L.covariance_lag(p._replace(alpha=a), st, np)) == 2 * n + 1
    p, st, _ = make(control="velocity", detector="covariance")
    assert int(L.covariance_lag(p._replace(alpha=1e-3), st, np)) == L.HIST_TICKS      # clipped to the history


def test_covariance_detector_ignores_the_previous_windows_commands():
    """Products reach back L ticks only inside the current main window: at a window's start the delay line holds
    the previous gain's commands, which never enter D."""
    p, st, s = make(mass=1.0, k0=1.0, detector="covariance", alpha=0.5, window_samples=200, n_windows=1)
    s = s._replace(hist=np.full(L.HIST_TICKS, 5.0))       # a large oscillation before the window
    s2, _ = L.estimator_step(p, st, s, _meas(vz=-1.0), np)
    assert L.detector_sample(p, st, s, 1.0, np) == 0.0 and s2.hist[0] == 1.0 and s2.hist[1] == 5.0


def test_lost_vo_commands_hover_not_the_held_sample():
    # a held sample during a tracking loss would hold one peak of the provoked oscillation (u_max for the whole
    # loss: a fall); with the VO lost the command is hover thrust / zero velocity and a level attitude
    for control in ("thrust", "velocity"):
        p, st, s = make(control=control)
        u, a = L.command(p, st, s, _meas(z=0.3, vz=1e3, xy=(0.5, -0.5)), np)
        assert abs(u) > 0 and np.all(np.abs(a) > 0)
        u, a = L.command(p, st, s, _meas(z=0.3, vz=1e3, xy=(0.5, -0.5), valid=False), np)
        assert u == 0.0 and np.all(a == 0.0)


def test_lost_vo_skips_the_detector_and_entering_rtf_holds_position():
    p, st, s = make(mass=1.0)
    s1, _ = L.estimator_step(p, st, s, _meas(vz=1.0, valid=False), np)
    assert s1.count == 0 and s1.d == 0.0 and s1.t_s == pytest.approx(DT)
    # drive to DONE, then check the RTF hold point is the measured position in λ̂-scaled units
    for _ in range(10):
        s, _ = L.estimator_step(p, st, s, _meas(vz=1.0), np)            # |u| = 2 -> detection
    assert s.phase == L.FALLING
    while s.phase == L.FALLING:
        s, _ = L.estimator_step(p, st, s, _meas(z=0.25, vz=0.0, xy=(0.1, -0.2)), np)
    assert s.phase == L.DONE
    assert s.z_hold == pytest.approx(s.scale_est * 0.25)
    np.testing.assert_allclose(s.xy_ref, [0.1, -0.2])
    u, _ = L.command(p, st, s, _meas(z=0.25, xy=(0.1, -0.2)), np)
    assert u == pytest.approx(0.0, abs=1e-12)                          # at the hold point: no correction


def _fly_open_loop(p, st, v_frames, hold):
    """estimator_step on VO velocities ``v_frames`` held for ``hold`` ticks each (a camera slower than the
    loop); returns the final state and the per-tick detector value of the state before each tick."""
    s = L.init(p, st, np)
    ds = []
    for v in np.repeat(v_frames, hold):
        meas = L.Measurement(pos=np.zeros(3), vel=np.array([0.0, 0.0, v]), valid=True)
        s, cmd = L.estimator_step(p, st, s, meas, np)
        ds.append(cmd.d)
    return s, np.array(ds)


@pytest.mark.parametrize("hold", [1, 3])
def test_noise_floor_is_the_mean_abs_noise_measured_on_new_frames(hold):
    """ν̂ = mean |Δe| / √2 over the frames of the first W ticks equals E|n| = σ √(2/π) for white frame noise,
    whatever the camera's rate (frames held for `hold` ticks): 6 % at 400 frames (sampling error ~3.5 %)."""
    rng = np.random.default_rng(3)
    sigma = 0.05
    W = 1200
    p, st, _ = make(window_samples=W, n_windows=1, noise_floor_gain=1.0)
    s, _ = _fly_open_loop(p, st, sigma * rng.standard_normal(W // hold + 5), hold)
    assert s.fl_ticks == W                    # measured over the first W ticks only, then frozen
    nu = s.fl_sum / s.fl_n / np.sqrt(2.0)
    assert nu == pytest.approx(sigma * np.sqrt(2 / np.pi), rel=0.06)
    assert s.fl_n == pytest.approx(W / hold - 1, abs=1)   # one difference per new frame, not per tick
    floor = L.noise_floor(p, st, s, np)
    assert floor == pytest.approx(1.0 * min(float(s.k) * nu, st.u_max) / st.mass_kg)


def test_noise_floor_detector_ignores_noise_that_fires_the_paper_detector_and_still_sees_oscillation():
    """VO noise alone whose D (K E|n| / m) exceeds D_thr: the paper's detector (κ = 0) detects in the first
    window; with κ = 1.5 it does not. A growing oscillation on top of the same noise is detected by both."""
    rng = np.random.default_rng(4)
    T, W = 600, 20
    noise = 0.05 * rng.standard_normal(T)        # K0 = 80, m = 2: D_noise = 80 * 0.04 / 2 = 1.6 > D_thr 1.5
    t = np.arange(T) * DT
    growing = noise + 0.01 * np.exp(1.2 * t) * np.sin(2 * np.pi * 3 * t) * (t > 0.5)
    for kappa, v, detects in ((0.0, noise, True), (1.5, noise, False), (0.0, growing, True), (1.5, growing, True)):
        p, st, _ = make(window_samples=W, n_windows=3, k0=80.0, max_step_ratio=1e-3, noise_floor_gain=kappa)
        s, d = _fly_open_loop(p, st, v, 1)
        fell = s.phase != L.RISING or float(s.k_up) > 0
        assert fell == detects, f"kappa {kappa}, {'noise' if v is noise else 'growing'}: detected={fell}"


def test_fall_boost_leaves_a_large_oscillation_faster_and_keeps_the_rate_near_the_threshold():
    """Step 2 with a full sub-window at D = 3 D_thr: fall_boost 2 decreases K at 1 + 2 (3 − 1) = 5× the tuned
    rate; at or below D_thr the rate is the tuned one, as in the paper's law (fall_boost 0)."""
    for d_ratio, boost, speed in ((3.0, 2.0, 5.0), (3.0, 0.0, 1.0), (1.0, 2.0, 1.0), (0.5, 2.0, 1.0)):
        p, st, s = make(fall_boost=boost)
        u = d_ratio * p.d_thr * st.mass_kg               # |u| whose sub-window mean is D = d_ratio D_thr
        W = st.window_samples
        s = s._replace(phase=L.FALLING, k=np.float64(10.0), ring=np.full(W, u), count=W)
        s = feed(p, st, s, [u])
        assert float(s.k) == pytest.approx(10.0 * np.exp(-p.decrease_rate_per_s * speed * DT), rel=1e-12), \
            (d_ratio, boost)
        assert L.fall_speedup(st, d_ratio * p.d_thr, p.d_thr, np) == pytest.approx(speed)


def _fall_end(n_osc, **kw):
    """Detect (10 samples of |u| = 2 > D_thr at m = 1), oscillate on for ``n_osc`` samples, then go quiet: the
    state at the stable tick and the quiet samples it took."""
    p, st, s = make(mass=1.0, **kw)
    s = feed(p, st, s, [2.0] * 10 + [2.0] * n_osc)
    assert s.phase == L.FALLING
    for j in range(1, 200):
        prev = s
        s = feed(p, st, s, [0.1])
        if s.phase == L.DONE:
            return prev, s, j
    raise AssertionError("no stable window")


def test_sliding_stability_check_ends_the_fall_once_the_last_windows_are_quiet():
    # W = 10, n_windows_stable = 2: stable once every 10-sample window of the last 20 samples has D < 1.5; after 23
    # oscillating samples the window of the last 10 drops below 1.5 at the 3rd quiet sample ((2·7 + 0.1·3)/10 =
    # 1.43), so the 11th such window (the 13th quiet sample) ends the fall
    prev, s, j = _fall_end(23, stable_check="sliding")
    assert j == 13
    assert s.k_down == pytest.approx(prev.k) and s.k_down == pytest.approx(2.0 * np.exp(-0.5 * DT * (23 + 12)))
    # the window check waits for the end of its aligned 20-sample window: 20 - 3 = 17 quiet samples
    _, _, j = _fall_end(23)
    assert j == 17


def test_sliding_stability_check_resolves_k_down_to_a_tick():
    # the oscillation outlasts the detection by 21..39 samples: with the window check k_down takes one value per
    # 20-sample window, with the sliding check one value per sample (one tick's decrease, e^(r T_s), apart)
    win = {round(float(_fall_end(n)[1].k_down), 9) for n in range(21, 40)}
    sli = [float(_fall_end(n, stable_check="sliding")[1].k_down) for n in range(21, 40)]
    assert len(win) <= 2
    assert len(set(np.round(sli, 9))) == 19
    np.testing.assert_allclose(np.diff(np.log(sli)), -0.5 * DT, rtol=1e-9)


def _creep_detection(n_quiet, **kw):
    """step2 "fallback": detect, settle, then ``n_quiet`` quiet samples of the slow rise and loud ones (|u| = 2 at
    m = 1) after them: how many loud samples the second detection (the estimate) took, and the slow rise's gain at
    its start and at k_down."""
    p, st, s = make(mass=1.0, step2="fallback", **kw)
    s = feed(p, st, s, [2.0] * 10)
    assert s.phase == L.FALLING
    for _ in range(200):
        s = feed(p, st, s, [0.1])
        if int(s.creep) == 1:
            break
    assert int(s.creep) == 1 and s.phase == L.FALLING
    k_start = float(s.k)
    s = feed(p, st, s, [0.1] * n_quiet)
    for j in range(1, 100):
        s = feed(p, st, s, [2.0])
        if s.phase == L.DONE:
            return j, k_start, float(s.k_down), p
    raise AssertionError("no detection in the slow rise")


def test_sliding_check_tests_the_slow_rise_every_tick():
    # W = 10: the last 10 samples' mean passes D_thr 1.5 at the 8th loud one ((2·8 + 0.1·2)/10 = 1.62); the sliding
    # check detects there wherever the slow rise is, so k_down is one tick's rise further per quiet sample
    n = range(2, 42)
    sli = [_creep_detection(q, stable_check="sliding") for q in n]
    assert [j for j, *_ in sli] == [8] * len(n)
    p = sli[0][3]
    for q, (j, k0, kd, _) in zip(n, sli):
        assert kd == pytest.approx(k0 * np.exp(p.decrease_rate_per_s * DT * (q + j - 1)), rel=1e-9)
    # the window check restarts the detector every n_windows_stable W = 20 samples and reads D only once a window
    # holds W samples: a loud start in a window's first W samples is detected up to 9 ticks late
    win = [_creep_detection(q)[0] for q in n]
    assert min(win) == 8 and max(win) > 8 and len(set(win)) > 2


def test_sliding_fallback_rise_sees_an_oscillation_across_the_end_of_a_rising_window():
    # W = 10, 3 sub-windows: a window ends with D = 1.4 just below D_thr 1.5 (eq. 29 raises K), then |u| = 2: with
    # step2 "fallback" and the sliding check the last 10 samples pass D_thr at the 2nd loud one ((1.4·8 + 2·2)/10 =
    # 1.52); the window check's restart waits for 10 new samples
    for check, want in (("sliding", 2), ("window", 10)):
        p, st, s = make(mass=1.0, step2="fallback", stable_check=check)
        s = feed(p, st, s, [0.1] * 20 + [1.4] * 10)
        assert s.phase == L.RISING and int(s.n_adapt) == 1, check
        k_new, k_prev = float(s.k), float(s.k_last)
        for j in range(1, 30):
            s = feed(p, st, s, [2.0])
            if s.phase == L.FALLING:
                break
        assert j == want, check
        assert float(s.k_up) == pytest.approx(k_new) and float(s.k) == pytest.approx(k_prev), check


@pytest.mark.parametrize("check", ["sliding", "window"])
def test_stable_fraction_ends_the_settling_only_once_the_residual_is_below_that_share_of_d_thr(check):
    # step2 "fallback", W = 10, D_thr 1.5: after the detection the settling sees |u| = 1.0 (D = 1.0 < D_thr, a
    # residual); with stable_fraction 1 that is quiet and the slow rise starts from it; with 0.5 (threshold 0.75) the
    # decrease goes on until |u| = 0.3 (D 0.3 < 0.75), so the slow rise starts lower and from a quiet loop
    ends = {}
    for frac in (1.0, 0.5):
        p, st, s = make(mass=1.0, step2="fallback", stable_check=check, stable_fraction=frac)
        s = feed(p, st, s, [2.0] * 10)
        assert s.phase == L.FALLING
        s = feed(p, st, s, [1.0] * 60)
        if frac == 1.0:
            assert int(s.creep) == 1, check
        else:
            assert int(s.creep) == 0 and s.phase == L.FALLING, check
            for j in range(1, 100):
                s = feed(p, st, s, [0.3])
                if int(s.creep) == 1:
                    break
            assert int(s.creep) == 1, check
            assert j >= (10 if check == "sliding" else 1), (check, j)
        ends[frac] = float(s.k)
    assert ends[0.5] < ends[1.0]


def test_stable_fraction_one_is_the_paper_test_and_others_are_validated():
    for frac in (0.0, -0.1, 1.5, float("nan")):
        with pytest.raises(Exception, match="stable_fraction"):
            LawConfig(stable_fraction=frac)
    assert LawConfig().stable_fraction == 1.0


def test_sliding_check_is_validated():
    with pytest.raises(Exception, match="stable_check"):
        LawConfig(stable_check="every_tick")
