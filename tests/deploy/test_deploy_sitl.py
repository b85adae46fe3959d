"""Software-in-the-loop acceptance: CPU MuJoCo vehicle, rendered wall, the real VO, the numpy runtime.

Targets (issue 5): estimate within 10 % of the true scale in <= 40 s, then RTF hover RMSE <= 5 cm;
the same flight through the MAVLink loopback autopilot; VO loss and link loss land the vehicle.
The true scale is the VO's map scale measured against ground truth (``summary.scale_true``: robust
3-axis fit of VO vs true positions, deploy/metrics.py) — what RTF flight multiplies by λ̂. The
flights' seeds and scales are not in the α calibration set (see conftest.FLIGHTS).
"""
import numpy as np
import pytest

from deploy.log import read_log


def _ok(res):
    assert res["returncode"] == 0, res["stderr"]
    s = res["summary"]
    assert s is not None and s["refused"] is None
    return s


def _check_estimate(s):
    assert s["estimated"], s
    assert s["failsafes"] == [], s["failsafes"]
    # the VO really carries the requested scale (the SITL works), then λ̂ against it
    assert abs(s["scale_true"] / s["scale_requested"] - 1.0) <= 0.02, (s["scale_true"], s["scale_requested"])
    assert abs(s["scale_est"] / s["scale_true"] - 1.0) <= 0.10, (s["scale_est"], s["scale_true"], s["scale_error"])
    assert s["t_est_s"] <= 40.0
    assert s["rtf_hover_rmse_m"] <= 0.05
    assert s["landed"] and s["ended_by"] == "plan_complete"


@pytest.mark.parametrize("name", ["sitl_lam0.5_d2.5", "sitl_lam1.1_d4.5", "sitl_lam2_d5.5"])
def test_sitl_estimates_scale_then_hovers(flights, name):
    _check_estimate(_ok(flights.get(name)))


def test_same_flight_through_mavlink_loopback(flights):
    res = flights.get("mav_lam2_d5.5")
    s = _ok(res)
    _check_estimate(s)
    ap = res["autopilot"]
    assert ap["landed"] and ap["flown"] and ap["land_reason"] == "commanded" and ap["offboard_losses"] == 0
    assert ap["setpoints"] > 2000 and ap["vision"] > 100          # attitude/thrust stream + scaled VO after RTF
    # issue 15: ODOMETRY in the frames PX4 takes, stamped on the autopilot's clock (never in its future), and its
    # displacements those of the vehicle (the λ̂ scaling); the parameters the flight needs were set (--set-params)
    assert ap["vision_kinds"] == ["ODOMETRY"] and ap["vision_rejected"] == 0 and ap["vision_future_stamp_s"] == 0
    # the waypoints move it 0.5 m: unscaled VO (λ 2) would be off by 0.25 m; scaled by λ̂ the error is the scale's own
    # (|λ̂/λ − 1| of the 0.5 m, the estimate is allowed 10 %) plus the VO's noise (~1 cm)
    assert ap["vision_rms_m"] < abs(s["scale_est"] / s["scale_true"] - 1.0) * 0.5 + 0.01, (ap["vision_rms_m"], s)
    assert any(e["name"] == "waypoint" for e in s["events"])
    assert ap["params"]["COM_OBL_RC_ACT"] == 4 and int(ap["params"]["EKF2_EV_CTRL"]) & 5 == 5
    assert s["autopilot"]["firmware_version"] == "1.14.3" and s["autopilot"]["target"] == [1, 1]


def test_mavlink_lockstep_flight_matches_in_process_flight(flights):
    """Lockstep makes the MAVLink flight the in-process flight (same seed, same clock in whole ms), up to
    MAVLink's float32 fields (camera pose and attitude for the VO, thrust and attitude setpoints), which the
    VO amplifies. It used to depend on machine load (λ̂ 1.76 idle vs 1.93-1.97 loaded against 1.745
    in-process): the loopback autopilot ran in real time until the first setpoint, and the companion took
    a reply's attitude without waiting for its LOCAL_POSITION_NED, so at random ticks the SITL camera
    rendered the previous step. Measured now (idle and with the CPU loaded, bit-identical MAVLink logs):
    λ̂ identical for λ 0.5 @ 2.5 m and 1.1 @ 4.5 m; for this flight identical or one k_down quantum apart
    depending on α (k_cr 88.85 vs 86.90, t_est 26.52 vs 27.52 s: one 1-s stability window at 5 %/s decay).
    The bounds allow that one quantum, far below what the load effect was."""
    a = _ok(flights.get("sitl_lam2_d5.5"))
    b = _ok(flights.get("mav_lam2_d5.5"))
    assert a["estimated"] and b["estimated"]
    assert b["scale_est"] == pytest.approx(a["scale_est"], rel=0.03)
    assert b["t_est_s"] == pytest.approx(a["t_est_s"], abs=1.05)


def test_vo_lost_mid_adaptation_holds_level_then_lands(flights):
    res = flights.get("vo_lost")
    s = _ok(res)
    names = [e["name"] for e in s["failsafes"]]
    assert names[:2] == ["vo_lost_level_hold", "vo_lost_land"], names
    assert not s["estimated"] and s["landed"] and s["ended_by"] == "vo_lost_land"
    L = read_log(res["log"])
    hold = L["flight_mode"] == "level_hold"
    assert hold.sum() > 100
    assert np.all(L["cmd_a_x"][hold] == 0) and np.all(L["cmd_a_y"][hold] == 0) and np.all(L["cmd_u_z"][hold] == 0)
    # the loss began during the adaptation (after take-over, before any estimate)
    first_hold = L["t_s"][hold][0]
    assert (L["flight_mode"][L["t_s"] < first_hold] == "adapt").any()
    assert L["true_z_m"][-1] == pytest.approx(0.0, abs=1e-6)


def test_link_lost_lands(flights):
    res = flights.get("link_lost")
    s = _ok(res)
    assert [e["name"] for e in s["failsafes"]][:1] == ["link_lost"]
    ap = res["autopilot"]
    assert ap["landed"] and ap["land_reason"] == "offboard_loss" and not ap["link_up"]
    assert ap["touchdown_speed_mps"] < 1.0


def _check_pipeline_estimate(s):
    assert s["estimated"] and s["failsafes"] == [], s
    assert s["camera"] == {"rate_hz": 30.0, "latency_s": 0.05}, s["camera"]
    assert abs(s["scale_true"] / s["scale_requested"] - 1.0) <= 0.02, (s["scale_true"], s["scale_requested"])
    # issue 12: every held-out flight within 10 % of the VO map scale, an estimate within 30 s
    assert abs(s["scale_error"]) <= 0.10, (s["scale_est"], s["scale_true"], s["scale_error"])
    assert s["t_est_s"] <= 30.0
    assert s["landed"] and s["ended_by"] == "plan_complete"


def _true_peak_oscillation_m(log_dir) -> float:
    """The true |z − z_ema| peak while adapting (the safety monitor's 1-s EMA, on the true height: test-only truth)."""
    L = read_log(log_dir)
    z = L["true_z_m"][L["flight_mode"] == "adapt"]
    ema, peak = z[0], 0.0
    for v in z:
        ema = 0.99 * ema + 0.01 * v
        peak = max(peak, abs(v - ema))
    return peak


@pytest.mark.parametrize("name", ["pipe_lam0.9_d3", "pipe_lam2.6_d4"])
def test_pipeline_artifact_flies_the_default_sitl(flights, name):
    """The study's own artifact (identify -> tune -> freeze, no flight-fitted α) on the SITL with a 30 fps /
    50 ms camera and every realism effect on."""
    res = flights.get(name)
    s = _ok(res)
    _check_pipeline_estimate(s)
    # issue 12 (the 45 fps abort): the oscillation limit reads the amplitude with K/α_0, which is ≥ λ while the law's
    # own oscillation grows and ≈ λ at its peak: the reading is the true amplitude in metres up to the twin's few-%
    # disagreement on α_0, and well under λ' = K/α's (1.5-2.4x the true peak on 37 SITL flights)
    true_peak = _true_peak_oscillation_m(res["log"])
    assert 0.9 * true_peak <= s["peak_oscillation_m"] < 1.5 / 0.9 * true_peak, (s["peak_oscillation_m"], true_peak)


def test_pipeline_artifact_far_wall(flights):
    """6.5 m with the rolling shutter on: the VO's compensation (gyro + filter velocity) keeps the horizontal
    hold's pitch rate out of the depth (it read λ 25-35 % low there without it)."""
    _check_pipeline_estimate(_ok(flights.get("pipe_lam1.4_d6.5")))


def _check_inertial(s):
    """Issue 18: the inertial estimator's flight. The tolerance is the filter's own: 3 of its reported
    standard deviations at the estimate (which must itself be below its 5 % convergence criterion)."""
    assert s["estimator"] == "inertial" and s["estimated"], (s.get("inertial"), s["events"])
    i = s["inertial"]
    assert s["failsafes"] == [], s["failsafes"]
    assert abs(s["scale_true"] / s["scale_requested"] - 1.0) <= 0.02, (s["scale_true"], s["scale_requested"])
    sd = i["kf_rel_sd_at_estimate"]
    assert 0 < sd < i["config"]["tol"]
    assert abs(s["scale_est"] / s["scale_true"] - 1.0) <= 3.0 * sd, (s["scale_est"], s["scale_true"], sd)
    assert i["windows"] >= i["config"]["min_windows"] and i["excitation_vo2"] >= i["required_excitation_vo2"]
    assert i["imu_source"] == "HIGHRES_IMU" and i["imu_invalid"] == 0 and i["imu_missing_ticks"] == 0
    assert s["t_est_s"] <= i["config"]["timeout_s"]
    names = [e["name"] for e in s["events"]]
    assert names.index("inertial_excite") < names.index("inertial_estimate")
    assert s["rtf_hover_rmse_m"] <= 0.05
    assert s["landed"] and s["ended_by"] == "plan_complete"


def test_sitl_inertial_estimator_flight(flights):
    s = _ok(flights.get("inertial_lam1.6_d3"))
    _check_inertial(s)
    amp_n = s["inertial"]["accel_amp_mps2"] * 0.42               # the excitation's thrust amplitude (ardrone 0.42 kg)
    log = read_log(flights.get("inertial_lam1.6_d3")["log"])
    adapt = log["flight_mode"] == "adapt"
    # every tick of the estimate is logged: the filter's relative std (d), the excitation thrust (k), its λ̂
    assert adapt.sum() > 500 and np.isfinite(log["k"][adapt]).all()
    assert amp_n * 0.98 <= np.nanmax(np.abs(log["k"][adapt])) <= amp_n + 1e-6
    assert np.nanmin(log["d"][adapt]) < 0.05


def test_mavlink_inertial_estimator_flight_reads_highres_imu(flights):
    res = flights.get("mav_inertial_lam0.8_d5")
    _check_inertial(_ok(res))
    assert res["autopilot"]["landed"] and res["autopilot"]["offboard_losses"] == 0


def test_sitl_inertial_estimator_without_enough_excitation_holds_and_lands(flights):
    """0.01 m/s² of excitation cannot make the scale observable in 7 s: the estimator says so, stops exciting,
    claims no scale (so --send-vision sends nothing: InertialEstimator.vision_ok), and the flight lands."""
    res = flights.get("inertial_not_excited")
    s = _ok(res)
    assert s["estimator"] == "inertial" and not s["estimated"] and s["scale_est"] is None
    assert s["inertial"]["failure"].startswith("not enough excitation")
    assert s["inertial"]["excitation_vo2"] < s["inertial"]["required_excitation_vo2"]
    names = [e["name"] for e in s["events"]]
    assert "not_enough_excitation" in names and "inertial_estimate" not in names
    assert [f["name"] for f in s["failsafes"]] == ["estimate_failed"]
    assert s["landed"]
    log = read_log(res["log"])
    after = log["t_s"] >= s["t_takeover_s"] + s["inertial"]["config"]["timeout_s"] + 0.05
    assert after.sum() > 50 and (np.nan_to_num(log["k"][after]) == 0.0).all()     # no excitation after the failure

