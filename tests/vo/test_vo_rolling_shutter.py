"""Rolling-shutter compensation (vo.rolling_shutter): exact projections of a turning, moving camera whose
rows are read out one after another; the pose solved from compensated features equals the pose at the
stamp to first order, the uncompensated one does not."""
import dataclasses

import numpy as np
import pytest

from vo.camera import PinholeCamera
from vo.geometry import rodrigues
from vo.pose import solve_pnp, translation_given_rotation
from vo.rolling_shutter import (body_rate_from_attitudes, compensate, derotate, row_time_offsets,
                                window_velocity)

READOUT_S = 0.02


def _rs_observe(cam, X, R0, C0, omega_c, v, readout_s):
    """Pixels of world points X for a camera X_c = R(t)(X - C(t)), R(t) = exp(-[w] t) R0, C(t) = C0 + v t,
    each seen at its own row's time (fixed point of row -> time -> projection)."""
    K = cam.K
    px = np.zeros((len(X), 2))
    for i, x in enumerate(X):
        y = cam.cy_px
        for _ in range(30):
            dt = row_time_offsets(np.array([y]), cam.height_px, readout_s)[0]
            R = rodrigues(-np.asarray(omega_c) * dt) @ R0
            Xc = R @ (x - (C0 + v * dt))
            u = K @ (Xc / Xc[2])
            y = u[1]
        px[i] = u[:2]
    return px


@pytest.fixture(scope="module")
def scene():
    rng = np.random.default_rng(3)
    cam = dataclasses.replace(PinholeCamera.default(320, 240), readout_s=READOUT_S)
    d = 7.0                                   # a wall 7 m ahead (camera z forward)
    uv = rng.uniform([10, 10], [310, 230], size=(200, 2))
    rays = np.column_stack([(uv - cam.K[[0, 1], [2, 2]]) / cam.K[[0, 1], [0, 1]], np.ones(len(uv))])
    X = rays * d
    R0 = rodrigues(np.array([0.01, -0.02, 0.005]))
    C0 = np.array([0.03, -0.05, 0.1])
    omega_c = np.array([1.5, -0.8, 0.4])       # rad/s: a pitching, yawing camera
    v = np.array([0.05, -0.12, 0.08])          # map units / s
    px = _rs_observe(cam, X, R0, C0, omega_c, v, READOUT_S)
    return cam, X, R0, C0, omega_c, v, px


def _centre(R, t):
    return -R.T @ t


def test_pnp_on_compensated_features_gives_the_stamp_pose(scene):
    cam, X, R0, C0, w, v, px = scene
    t0 = -R0 @ C0
    R_raw, t_raw, _ = solve_pnp(cam.K, X, px, R0, t0, 2.0, 10)
    px_c, X_c = compensate(cam.K, px, X, height_px=cam.height_px, readout_s=cam.readout_s, omega_c=w, v_map=v)
    R_c, t_c, inl = solve_pnp(cam.K, X_c, px_c, R0, t0, 2.0, 10)
    assert inl.all()
    err_raw = np.linalg.norm(_centre(R_raw, t_raw) - C0)
    err_c = np.linalg.norm(_centre(R_c, t_c) - C0)
    # uncompensated: the stretch of a 1.5 rad/s pitch over 20 ms at 7 m reads as ~cm of motion
    assert err_raw > 5e-3, err_raw
    assert err_c < 0.05 * err_raw and err_c < 5e-4, (err_c, err_raw)


def test_known_rotation_translation_solve_is_unbiased_after_compensation(scene):
    """The SITL path (an exact attitude gives the rotation, only the translation is solved)."""
    cam, X, R0, C0, w, v, px = scene
    t0 = -R0 @ C0
    t_raw = translation_given_rotation(cam.K, R0, X, px, t0)
    px_c, X_c = compensate(cam.K, px, X, height_px=cam.height_px, readout_s=cam.readout_s, omega_c=w, v_map=v)
    t_c = translation_given_rotation(cam.K, R0, X_c, px_c, t0)
    err_raw = np.linalg.norm(_centre(R0, t_raw) - C0)
    err_c = np.linalg.norm(_centre(R0, t_c) - C0)
    assert err_raw > 5e-3 and err_c < 0.05 * err_raw, (err_c, err_raw)


def test_global_shutter_and_zero_motion_are_identities(scene):
    cam, X, R0, C0, w, v, px = scene
    a, b = compensate(cam.K, px, X, height_px=cam.height_px, readout_s=0.0, omega_c=w, v_map=v)
    assert np.array_equal(a, px) and np.array_equal(b, X)
    a, b = compensate(cam.K, px, X, height_px=cam.height_px, readout_s=READOUT_S, omega_c=np.zeros(3),
                      v_map=np.zeros(3))
    np.testing.assert_allclose(a, px, atol=1e-9)
    np.testing.assert_allclose(b, X, atol=1e-12)


def test_derotate_inverts_a_pure_rotation():
    cam = PinholeCamera.default(320, 240)
    rng = np.random.default_rng(0)
    px = rng.uniform([0, 0], [320, 240], size=(50, 2))
    w, dt = np.array([0.3, -2.0, 1.0]), rng.uniform(-0.01, 0.01, 50)
    # the same bearings as seen by the camera turned by exp(-[w] dt): X_c' = exp(-[w]dt) X_c
    b = np.column_stack([(px - cam.K[[0, 1], [2, 2]]) / cam.K[[0, 1], [0, 1]], np.ones(50)])
    seen = np.array([cam.K @ (rodrigues(-w * d) @ bi) for bi, d in zip(b, dt)])
    seen = seen[:, :2] / seen[:, 2:3]
    np.testing.assert_allclose(derotate(cam.K, seen, w, dt), px, atol=1e-6)


def test_body_rate_from_attitudes():
    w = np.array([0.4, -1.2, 2.5])
    R_a = rodrigues(np.array([0.1, 0.2, -0.3]))
    R_b = R_a @ rodrigues(w * 0.02)             # dR/dt = R [w]: body-frame rate
    np.testing.assert_allclose(body_rate_from_attitudes(R_a, 1.0, R_b, 1.02), w, rtol=1e-9)
    with pytest.raises(ValueError, match="t_b - t_a"):
        body_rate_from_attitudes(R_a, 1.0, R_b, 1.0)


def test_camera_readout_validated():
    with pytest.raises(ValueError, match="readout_s"):
        PinholeCamera(200, 200, 160, 120, 320, 240, (), -0.01)
    assert PinholeCamera(200, 200, 160, 120, 320, 240, (), 0.02).scaled(0.5).readout_s == 0.02


# ---------------------------------------------------------------- the translation term's velocity
def _noisy_track(fps, duration_s, sigma, v, seed=0):
    rng = np.random.default_rng(seed)
    t = np.arange(int(duration_s * fps)) / fps
    return t, np.asarray(v) * t[:, None] + rng.normal(0.0, sigma, (len(t), 3))


@pytest.mark.parametrize("fps", [25.0, 60.0])
def test_window_velocity_has_a_lower_noise_gain_than_the_filter(fps):
    """On a constant-velocity track with white position noise (the VO filter's own sigma), the windowed
    slope's velocity error is well below the constant-velocity filter's, and near the least-squares bound
    sqrt(12 / (n (n^2 - 1))) sigma / dt; the filter's is above the one-step difference's sqrt(2)."""
    from vo.config import VOConfig
    from vo.velocity import ConstantVelocityFilter
    c = VOConfig()
    sigma, v, window_s = c.velocity_meas_sigma, np.array([0.05, -0.1, 0.02]), 0.3
    t, P = _noisy_track(fps, 40.0, sigma, v)
    filt = ConstantVelocityFilter(c.velocity_process_accel, c.velocity_meas_sigma)
    e_f, e_w = [], []
    for i in range(len(t)):
        vf = filt.update(P[i], t[i])
        if t[i] < 1.0:
            continue
        e_f.append(vf - v)
        e_w.append(window_velocity(t[:i + 1], P[:i + 1], window_s) - v)
    dt = 1.0 / fps
    gain_f = np.std(e_f) * dt / sigma
    gain_w = np.std(e_w) * dt / sigma
    n = int(round(window_s * fps)) + 1
    bound = np.sqrt(12.0 / (n * (n * n - 1)))
    assert gain_f > np.sqrt(2.0), gain_f
    assert gain_w < 1.3 * bound and gain_w < 0.15 * gain_f, (gain_w, bound, gain_f)
    assert abs(np.mean(e_w)) < 3 * np.std(e_w) / np.sqrt(len(e_w) / n)      # unbiased


def test_window_velocity_exact_on_constant_velocity_any_spacing():
    rng = np.random.default_rng(1)
    t = np.cumsum(rng.uniform(0.02, 0.06, 40))                  # irregular frame intervals
    v = np.array([0.3, -0.2, 0.7])
    P = np.array([1.0, 2.0, 3.0]) + v * t[:, None]
    np.testing.assert_allclose(window_velocity(t, P, 0.4), v, rtol=1e-9)
    # only the window counts: a jump long before it changes nothing
    P2 = P.copy()
    P2[:10] += 5.0
    np.testing.assert_allclose(window_velocity(t, P2, 0.4), v, rtol=1e-9)


def test_window_velocity_refuses_short_spans_and_bad_windows():
    t = np.array([0.0, 0.04])
    P = np.zeros((2, 3))
    assert window_velocity(t[:1], P[:1], 0.3) is None             # one sample
    assert window_velocity(t, P, 0.3) is None                     # 40 ms of a 300 ms window
    assert window_velocity(t, P, 0.06) is not None
    for bad in (0.0, -0.1, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="window_s"):
            window_velocity(t, P, bad)


def test_compensation_with_the_window_velocity_removes_the_shift(scene):
    """At constant velocity the windowed slope of past (noisy) positions is the velocity, and the compensated
    solve removes the rolling-shutter shift as with the true velocity."""
    cam, X, R0, C0, w, v, px = scene
    t0 = -R0 @ C0
    t_hist, P_hist = _noisy_track(25.0, 1.0, 2e-4, v, seed=5)
    P_hist = P_hist + (C0 - v * 1.0)                              # the track ends (t = 1 s) at the stamp's C0
    v_w = window_velocity(t_hist, P_hist, 0.4)
    np.testing.assert_allclose(v_w, v, atol=0.1 * np.linalg.norm(v))
    px_rot = derotate(cam.K, px, w, row_time_offsets(px[:, 1], cam.height_px, cam.readout_s))
    t_raw = translation_given_rotation(cam.K, R0, X, px_rot, t0)
    px_c, X_c = compensate(cam.K, px, X, height_px=cam.height_px, readout_s=cam.readout_s, omega_c=w, v_map=v_w)
    t_c = translation_given_rotation(cam.K, R0, X_c, px_c, t0)
    err_rot_only = np.linalg.norm(_centre(R0, t_raw) - C0)        # rotation compensated, translation not
    err_c = np.linalg.norm(_centre(R0, t_c) - C0)
    assert err_rot_only > 5e-4 and err_c < 0.05 * err_rot_only, (err_c, err_rot_only)


def test_vo_config_rs_velocity_window_validated():
    from vo.config import VOConfig
    assert VOConfig(rs_velocity_window_s=0.0).rs_velocity_window_s == 0.0
    assert VOConfig(rs_velocity_window_s=0.3).rs_velocity_window_s == 0.3
    for bad in (-0.1, float("nan"), 2.5, True, "0.3"):
        with pytest.raises(ValueError, match="rs_velocity_window_s"):
            VOConfig(rs_velocity_window_s=bad)


def test_vo_uses_the_window_velocity_and_rescales_its_history():
    """MonocularVO's translation-term velocity: the filter's with window 0, the windowed slope otherwise;
    none right after a reset; the history follows a map rescale (the SITL's imposed scale)."""
    from vo.config import VOConfig
    from vo.odometry import MonocularVO
    cam = dataclasses.replace(PinholeCamera.default(320, 240), readout_s=READOUT_S)
    v = np.array([0.1, 0.0, -0.2])
    t, P = _noisy_track(25.0, 2.0, 0.002, v, seed=2)
    out = {}
    for w in (0.0, 0.4):
        vo = MonocularVO(cam, VOConfig(rs_velocity_window_s=w))
        if w > 0:
            vo._vel_update(P[0], t[0])
            assert vo._rs_velocity_out() is None                   # one sample: no term
        for ti, p in zip(t, P):
            vo._vel_update(p, ti)
        out[w] = vo._rs_velocity_out()
        if w > 0:
            vo.rescale_map(2.0)
            np.testing.assert_allclose(vo._rs_velocity_out(), 2.0 * out[w], rtol=1e-9)
            vo._vel_reset()
            assert vo._rs_velocity_out() is None
    from vo.velocity import ConstantVelocityFilter
    filt = ConstantVelocityFilter(VOConfig().velocity_process_accel, VOConfig().velocity_meas_sigma)
    for ti, p in zip(t, P):
        v_f = filt.update(p, ti)
    np.testing.assert_allclose(out[0.0], v_f, rtol=1e-12)          # window 0: the filter's velocity
    assert np.linalg.norm(out[0.4] - v) < 0.3 * np.linalg.norm(out[0.0] - v), (out[0.4], out[0.0])
