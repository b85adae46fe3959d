"""Vehicle identification (deploy.identify, deploy.ident_fit): the fits recover a known latency, lag, scale
and noise on synthetic flights generated with the study's vehicle step; one short SITL identification
recovers the configured camera latency to one tick and the VO noise (checked against ground truth, which
only this test reads); bad input fails naming the value."""
from __future__ import annotations

import json
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

from deploy import ident_fit as F

ROOT = Path(__file__).resolve().parents[2]
DT = 0.01
M = 0.42


def synthetic_flight(*, latency_s, fps, tau_s=0.02, scale=1.5, sigma_p_m=3e-5, c2=0.0, tail_mps=0.0, seed=0,
                     spec=F.Excitation(duration_s=12.0, hover_s=3.0), phase_s=0.0013, gain_hf=0.0, control="thrust",
                     motor_tau_s=None):
    """A flight of the identification loop on the study's vehicle step (ident_fit's model is the truth):
    frames captured every 1/fps (from phase_s), delivered latency_s later at the next tick; VO position
    z/λ + white noise (metric σ_p); velocity from the VO's own filter plus a one-sided tail sign(v)·Exp(μ);
    thrust = u + c2 u²; gain_hf adds a VO amplitude error ∝ acceleration (the SITL VO's high-frequency
    overshoot). Returns (FlightSeries, effective latency = mean(arrival − capture))."""
    from vo.velocity import ConstantVelocityFilter
    rng = np.random.default_rng(seed)
    h = 0.005
    Phi, Gam = F._substep_matrices(control, M, tau_s, h, motor_tau_s)
    n = int(spec.total_s / DT)
    x = np.zeros(3)
    zs, vs, accs = [0.0], [0.0], [0.0]
    kf = ConstantVelocityFilter(10.0, 0.002)
    t_next, y, vz, cap = phase_s, np.nan, 0.0, np.nan
    rows = {k: [] for k in ("t", "u", "y", "vz", "nf", "cap")}
    z0, eff = None, []
    for k in range(n):
        t = k * DT
        new = False
        while t_next + latency_s <= t + 1e-9:
            i = int(round(t_next / h))
            zc, vc, ac = zs[min(i, len(zs) - 1)], vs[min(i, len(vs) - 1)], accs[min(i, len(accs) - 1)]
            y = (zc - gain_hf * ac) / scale + sigma_p_m / scale * rng.normal()
            vz = kf.update(np.array([0.0, 0.0, y]), t_next)[2]
            if tail_mps > 0:
                vz = vz + np.sign(vc) * rng.exponential(tail_mps) / scale
            cap, new = t_next, True
            eff.append(t - t_next)
            t_next += 1.0 / fps
        if z0 is None and np.isfinite(y):
            z0 = y
        fb = 0.0
        if z0 is not None:
            fb = (-0.3 * vz - 0.6 * (y - z0)) if control == "thrust" else -0.6 * (y - z0)
        u = F.excitation_signal(t, spec) + fb
        for key, v in zip(rows, (t, u, y, vz, new, cap)):
            rows[key].append(v)
        for _ in range(int(round(DT / h))):
            x = Phi @ x + Gam * (u + c2 * u * u)
            zs.append(x[2])
            vs.append(x[1])
            accs.append(x[0])
    y = np.array(rows["y"])
    fl = F.FlightSeries(t_s=np.array(rows["t"]), u=np.array(rows["u"]), y=y, vz=np.array(rows["vz"]),
                        new_frame=np.array(rows["nf"]), frame_t_s=np.array(rows["cap"]), ok=np.isfinite(y),
                        distance_m=4.0, name="synthetic")
    return fl, float(np.mean(eff))


REF = (1.5, 6.0)       # the chirp below ~3 Hz: where the gain is read as 1/λ


@pytest.mark.parametrize("latency_s,fps", [(0.05, 30.0), (0.02, 60.0), (0.10, 20.0)])
def test_fit_recovers_latency_lag_and_scale(latency_s, fps):
    fl, eff = synthetic_flight(latency_s=latency_s, fps=fps, c2=0.05, gain_hf=5e-5, seed=int(fps))
    fit = F.fit_response([fl], dt_s=DT, control="thrust", mass_kg=M, gain_ref_window_s=REF)
    assert abs(fit.latency_s - eff) < 0.006, (fit.latency_s, eff)           # sub-tick
    assert abs(fit.tau_s - 0.02) < (0.008 if fps < 25 else 0.006), (fit.tau_s, fit.tau_sigma_s)   # 20 fps: band to 8 Hz
    assert abs(1.0 / fit.gain[0] / 1.5 - 1.0) < 0.03, 1.0 / fit.gain[0]
    assert abs(fit.extra["quadratic"][0]["c2"] - 0.05) < 0.02
    assert abs(int(round(fit.latency_s / DT)) - int(round(eff / DT))) <= 1


def test_velocity_mode_fit_recovers_latency_and_loop_lag():
    spec = F.Excitation(duration_s=12.0, hover_s=3.0, amp_hi=0.1)
    fl, eff = synthetic_flight(latency_s=0.05, fps=30.0, control="velocity", tau_s=0.1, motor_tau_s=0.02, seed=5,
                               spec=spec)
    fit = F.fit_response([fl], dt_s=DT, control="velocity", mass_kg=M, motor_tau_s=0.02, gain_ref_window_s=REF)
    assert abs(fit.latency_s - eff) < 0.008, (fit.latency_s, eff)
    assert abs(fit.tau_s / 0.1 - 1) < 0.2, fit.tau_s
    assert abs(1.0 / fit.gain[0] / 1.5 - 1.0) < 0.03


def test_noise_and_tail_recovered():
    spec = F.Excitation(duration_s=12.0, hover_s=3.0)
    fl, _ = synthetic_flight(latency_s=0.04, fps=30.0, sigma_p_m=1e-4, tail_mps=0.005, seed=3, spec=spec)
    fit = F.fit_response([fl], dt_s=DT, control="thrust", mass_kg=M, gain_ref_window_s=REF)
    n = F.noise_from_fit(fl, fit, 0, dt_s=DT, control="thrust", mass_kg=M, accel_density=10.0, meas_sigma=0.002,
                         hover_from_s=spec.settle_s + spec.duration_s)
    assert abs(n.position_sigma_m / 1e-4 - 1) < 0.10, n.position_sigma_m
    assert abs(n.position_sigma_hover_m / 1e-4 - 1) < 0.30, n.position_sigma_hover_m     # 3 s: ~90 frames
    # the velocity noise is the VO filter's of white position noise: the filter predicts it
    assert abs(n.velocity_std_mps ** 2 - 2 * n.overestimation_mps ** 2 - n.velocity_from_position_mps ** 2) \
        < 0.15 * n.velocity_std_mps ** 2
    assert n.velocity_extra_sigma_mps < 0.4 * n.velocity_std_mps
    assert abs(n.overestimation_mps / 0.005 - 1) < 0.3, (n.overestimation_raw_mps, n.overestimation_se_mps)
    # no tail -> reported 0 (not significant)
    fl0, _ = synthetic_flight(latency_s=0.04, fps=30.0, sigma_p_m=1e-4, seed=4, spec=spec)
    fit0 = F.fit_response([fl0], dt_s=DT, control="thrust", mass_kg=M, gain_ref_window_s=REF)
    n0 = F.noise_from_fit(fl0, fit0, 0, dt_s=DT, control="thrust", mass_kg=M, accel_density=10.0, meas_sigma=0.002)
    assert n0.overestimation_mps < 0.001


def test_thrust_slope_from_curvature_matches_a_px4_like_curve():
    """f = f_max ((1-κ) x + κ x²) flown by a mixer linear through zero and hover: the small-signal slope at hover
    and the curvature of T(u) give back the slope (the metric scale's correction)."""
    f_max, kappa, T_h = 2.5, 0.4, M * 9.81
    x_h = (-(1 - kappa) + np.sqrt((1 - kappa) ** 2 + 4 * kappa * T_h / 4 / f_max)) / (2 * kappa)
    T = lambda u: 4 * f_max * ((1 - kappa) * x_h * (1 + u / T_h) + kappa * (x_h * (1 + u / T_h)) ** 2)  # noqa: E731
    du = 1e-3
    slope = (T(du) - T(-du)) / (2 * du)
    c2 = (T(du) - 2 * T(0.0) + T(-du)) / du ** 2 / 2 / slope
    assert F.thrust_slope_from_curvature(c2, T_h) == pytest.approx(slope, rel=1e-6)
    assert F.thrust_slope_from_curvature(0.0, T_h) == 1.0
    with pytest.raises(F.IdentError, match="c2 = -0.1"):
        F.thrust_slope_from_curvature(-0.1, T_h)


def test_camera_rate_and_noise_law():
    t = np.arange(0, 10, DT)
    cap = np.arange(0, 10, 1 / 30.0)
    nf = np.zeros(t.size, bool)
    nf[np.searchsorted(t, cap + 0.05 - 1e-9)[:-3]] = True
    stamps = np.full(t.size, np.nan)
    stamps[nf] = cap[:nf.sum()]
    assert abs(F.camera_rate(t, nf)["rate_hz"] - 30.0) < 0.2
    assert abs(F.camera_rate(t, nf, stamps)["rate_hz"] - 30.0) < 1e-6
    law = F.fit_noise_law([2, 4, 6], [1e-4 * (d / 2) ** 1.5 for d in (2, 4, 6)])
    assert abs(law["sigma_2m"] - 1e-4) < 1e-9 and abs(law["exponent"] - 1.5) < 1e-9


def test_identification_gains_are_safe_for_any_scale():
    from deploy.identify import SAFE_SCALE, check_gains
    assert check_gains(0.3, 0.6, control="thrust", mass_kg=M, tau_s=0.02, dt_s=DT, camera_rate_hz=30.0,
                       latency_s=0.1) == []
    bad = check_gains(20.0, 0.6, control="thrust", mass_kg=M, tau_s=0.02, dt_s=DT, camera_rate_hz=30.0,
                      latency_s=0.05)
    assert bad and bad[0][0] == pytest.approx(SAFE_SCALE[0])


def test_bad_input_names_the_value(tmp_path):
    with pytest.raises(F.IdentError, match="ticks in the identification window"):
        F.FlightSeries(t_s=np.arange(10) * DT, u=np.zeros(10), y=np.zeros(10), vz=np.zeros(10),
                       new_frame=np.ones(10, bool), frame_t_s=np.zeros(10), ok=np.ones(10, bool), name="short")
    with pytest.raises(F.IdentError, match="control = 'altitude'"):
        F.simulate(np.zeros(5), DT, control="altitude", mass_kg=M, tau_s=0.02)
    py = str(ROOT / ".venv" / "bin" / "python") if (ROOT / ".venv" / "bin" / "python").exists() else sys.executable
    p = subprocess.run([py, "-m", "deploy.identify", "--from-logs", str(tmp_path / "nope"), "--out",
                        str(tmp_path / "o")], capture_output=True, text=True, cwd=ROOT)
    assert p.returncode == 1 and "nope" in p.stderr
    p = subprocess.run([py, "-m", "deploy.identify", "--distances", "0.2", "--out", str(tmp_path / "o")],
                       capture_output=True, text=True, cwd=ROOT)
    assert p.returncode == 1 and "0.2" in p.stderr
    assert not (tmp_path / "o" / "vehicle_profile.toml").exists()


def _truth_noise(flight_dir: Path) -> tuple:
    """Ground-truth metric VO noise of a SITL flight (test only): ``e = λ_map × VO − true height`` at each
    frame's capture, high-passed like the estimate (the fit band's low edge): ``(robust σ of e, std of the VO
    velocity against the VO's own filter run on the true heights)``, over the window the estimate uses."""
    from deploy.identify import load_flight
    from deploy.log import read_log
    fl, info = load_flight(flight_dir)
    L = read_log(flight_dir)
    m = (L["t_s"] >= info["t0_s"]) & (L["t_s"] <= info["t1_s"])
    nf = fl.new_frame & fl.ok
    cap = fl.frame_t_s[nf]
    lam = info["summary"]["scale_true"]
    fps = (cap.size - 1) / (cap[-1] - cap[0])
    zt = np.interp(cap, fl.t_s, L["true_z_m"][m])
    sos = F._butter_sos(fps, F.BAND_LO_HZ, None)
    keep = (cap > cap[0] + 2.5) & (cap < cap[-1] - 1)
    e = F.zero_phase(lam * fl.y[nf] - zt, sos)[keep]
    ev = F.zero_phase(lam * fl.vz[nf] - lam * F._kf_velocity(zt / lam, cap, 10.0, 0.002), sos)[keep]
    return F.robust_sigma(e), float(np.std(ev))


@pytest.fixture(scope="module")
def sitl_ident(tmp_path_factory):
    """One short SITL identification (one wall distance, realism on) with a latency the defaults do not use."""
    out = tmp_path_factory.mktemp("ident") / "ident"
    py = str(ROOT / ".venv" / "bin" / "python") if (ROOT / ".venv" / "bin" / "python").exists() else sys.executable
    p = subprocess.run([py, "-m", "deploy.identify", "--vehicle", "sim", "--distances", "3", "--sim-camera-fps", "30",
                        "--sim-camera-latency-ms", "70", "--seed", "31", "--chirp-s", "12", "--hover-s", "3",
                        "--out", str(out)], capture_output=True, text=True, cwd=ROOT)
    assert p.returncode == 0, p.stderr[-3000:]
    return out, json.loads((out / "identification.json").read_text())


def test_sitl_identification_recovers_latency(sitl_ident):
    out, ident = sitl_ident
    lat = ident["latency"]
    assert abs(lat["delay_steps"] - 7) <= 1, lat
    assert abs(lat["latency_s"] - 0.070) < 0.010, lat         # the camera's latency (the wait for the tick taken off)
    assert abs(lat["effective_latency_s"] - lat["tick_wait_s"] - lat["latency_s"]) < 1e-9
    prof = tomllib.loads((out / "vehicle_profile.toml").read_text())
    lo, hi = prof["scenarios"]["delay_steps"]
    assert lo <= 7 <= hi
    assert abs(prof["scenarios"]["vo_rate_hz"] - 30.0) < 0.1
    from diffscale.config import scenarios_from_dict
    sc = scenarios_from_dict(prof)
    assert sc.vo_velocity == "filter" and sc.vo_noise.position_sigma_m
    # the law starts from the hover's own (VO-measured) velocity, not the default 0.05 m/s kick
    assert sc.initial_velocity_mps == pytest.approx(ident["per_flight"][0]["noise"]["velocity_std_hover_mps"], rel=1e-3)
    assert sc.initial_velocity_mps < 0.01
    law = prof["law"]
    assert law["timeout_s"] == 30.0 and law["n_windows"] == ident["law"]["n_windows"] and law["max_step_ratio"] == 0.3
    assert law["k_up_weight"] == 0.0
    from diffscale.config import law_from_dict
    assert law["stable_check"] == "sliding" and law_from_dict(law).stable_check == "sliding"
    # the SITL's thrust slope at hover (realism thrust curve; test-only truth): the metric scale's correction
    from deploy.vehicles.realism import RealismConfig, rotor_forces
    f_max, f_h = 2.5, M * 9.81 / 4
    k = RealismConfig().thrust_curve_kappa
    slope = float(rotor_forces(f_h + 1e-4, f_max_n=f_max, f_hover_n=f_h, kappa=k, thrust_scale=1.0)
                  - rotor_forces(f_h - 1e-4, f_max_n=f_max, f_hover_n=f_h, kappa=k, thrust_scale=1.0)) / 2e-4
    assert abs(prof["vehicle"]["thrust_gain"] / slope - 1) < 0.06, (prof["vehicle"]["thrust_gain"], slope)
    assert (out / "report.html").stat().st_size > 10000
    assert ident["provenance"]["git_rev"] and ident["config"]["sim_camera_latency_ms"] == 70.0


def test_sitl_identification_recovers_position_noise(sitl_ident):
    out, ident = sitl_ident
    truth_p, _ = _truth_noise(Path(ident["per_flight"][0]["dir"]))
    noise = ident["per_flight"][0]["noise"]
    assert abs(noise["position_sigma_m"] / truth_p - 1) < 0.35, (noise["position_sigma_m"], truth_p)


def test_sitl_identification_recovers_velocity_noise_within_25_percent(sitl_ident):
    """issue 12: the fit's own latency / lag error (a fraction of its uncertainty) used to be read as VO noise and
    put the velocity noise +28 % high here; noise_from_fit now takes the model's first and second derivatives out
    of the residual with the slow terms (it was a strict xfail blamed on the rolling-shutter compensation, whose
    effect the ground truth holds too)."""
    out, ident = sitl_ident
    _, truth_v = _truth_noise(Path(ident["per_flight"][0]["dir"]))
    noise = ident["per_flight"][0]["noise"]
    assert abs(noise["velocity_std_mps"] / truth_v - 1) < 0.25, (noise["velocity_std_mps"], truth_v)


def test_law_structure_fits_the_rise_over_the_envelope_into_the_time_limit():
    from deploy.identify import RISE_SHARE, law_structure
    from deploy.ident_fit import IdentError
    s = law_structure((0.3, 5.0), 100.0, 30.0)
    # ceil(ln(16.7)/ln(1.3)) = 11 capped rises of n x 0.5 s within 0.6 x 30 s -> n = 3
    assert (s["rise_windows"], s["n_windows"], s["timeout_s"], s["max_step_ratio"], s["k_up_weight"]) == (11, 3, 30.0, 0.3, 0.0)
    assert s["stable_check"] == "sliding"           # k_down to one tick's decrease, not one stable window's
    assert s["rise_s"] <= RISE_SHARE * 30.0
    assert law_structure((0.3, 5.0), 100.0, 30.0 * 4)["n_windows"] == 4          # never longer than the default
    assert law_structure((1.0, 2.0), 100.0, 30.0)["n_windows"] == 4
    with pytest.raises(IdentError, match="cannot be estimated within 10 s"):
        law_structure((0.1, 10.0), 100.0, 10.0)
    with pytest.raises(IdentError, match="--estimate-within-s"):
        law_structure((0.3, 5.0), 100.0, float("nan"))


def test_velocity_law_structure_falls_back_and_starts_below_the_envelope():
    """Velocity mode: step 2 falls back to the last gain without detection (the paper's slow decrease from the
    detected gain ends at K_cr/2-K_cr/4 once the velocity loop saturates) and K0 sits one capped step below the
    smallest K_cr of the envelope (theory's alpha of the identified loop at the largest delay); thrust mode keeps
    the paper's step 2 and K0."""
    from deploy.identify import law_structure
    from diffscale.config import LawConfig
    from diffscale.theory import alpha_prediction
    thrust = law_structure((0.3, 5.0), 100.0, 30.0)
    assert "step2" not in thrust and "k0" not in thrust
    v = law_structure((0.3, 5.0), 100.0, 30.0, control="velocity", velocity_tau_s=0.08, delay_steps_max=6)
    a = alpha_prediction(ts_s=0.01, delay_steps=6, mode="velocity", tau_s=0.08)
    assert v["step2"] == "fallback" and v["fall_boost"] > 0
    assert 0 < v["stable_fraction"] < 1 and "stable_fraction" not in thrust   # the settling ends on a quiet loop
    assert v["amp_free_m"] > 0 and "amp_free_m" not in thrust     # the objective's free amplitude (its [objective])
    assert v["k0"] == pytest.approx(a * 0.3 / (1 + v["max_step_ratio"]), rel=1e-3)
    # k_down comes from the slow rise: a coarser ladder, in the x1.3 ladder's main window, so the rise is shorter
    assert v["max_step_ratio"] > thrust["max_step_ratio"]
    assert v["n_windows"] == thrust["n_windows"] and v["rise_s"] < thrust["rise_s"]
    assert v["stable_check"] == thrust["stable_check"] == "sliding"   # the fall back's slow rise tested every tick
    LawConfig(**{k: v[k] for k in ("step2", "k0", "decrease_rate_per_s", "fall_boost", "max_step_ratio", "n_windows",
                                   "stable_check", "stable_fraction")})
