"""Rolling-shutter compensation (vo.rolling_shutter): exact projections of a turning, moving camera whose
rows are read out one after another; the pose solved from compensated features equals the pose at the
stamp to first order, the uncompensated one does not."""
import dataclasses

import numpy as np
import pytest

from vo.camera import PinholeCamera
from vo.geometry import rodrigues
from vo.pose import solve_pnp, translation_given_rotation
from vo.rolling_shutter import (body_rate_from_attitudes, compensate, derotate, row_time_offsets)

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
