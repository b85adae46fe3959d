"""Rotation prediction (vo.prediction): the attitude increment and constant velocity, each weighted by
its recent accuracy."""
import numpy as np

from vo.geometry import rodrigues, rotvec
from vo.prediction import RotationPredictor


def _angle(A, B):
    return float(np.linalg.norm(rotvec(A @ B.T)))


def _simulate(att_noise_rad, n=60, seed=0):
    """Smooth rotation (constant rate plus a slow wobble); the attitude has white noise of the given
    RMS angle per frame. Returns (RMS error of the blended prediction, of the attitude increment
    alone, of constant velocity alone, final attitude weight)."""
    rng = np.random.default_rng(seed)
    p = RotationPredictor()
    R = [np.eye(3), rodrigues([0.0, 0.02, 0.0])]
    A = [rodrigues(rng.normal(0, att_noise_rad / np.sqrt(3), 3)) @ Ri for Ri in R]
    e_blend, e_att, e_cv = [], [], []
    for k in range(2, n):
        w = np.array([0.003 * np.sin(0.1 * k), 0.02, 0.001])
        R.append(rodrigues(w) @ R[-1])
        A.append(rodrigues(rng.normal(0, att_noise_rad / np.sqrt(3), 3)) @ R[-1])
        R_cv = (R[-2] @ R[-3].T) @ R[-2]                  # last increment applied once more
        R_att = (A[-1] @ A[-2].T) @ R[-2]                 # attitude increment applied to the last pose
        R_hat = p.predict(R_cv, R_att)
        if k >= 25:
            e_blend.append(_angle(R_hat, R[-1]))
            e_att.append(_angle(R_att, R[-1]))
            e_cv.append(_angle(R_cv, R[-1]))
        p.score(R[-1], R_cv, R_att)
    rms = lambda e: float(np.sqrt(np.mean(np.square(e))))
    return rms(e_blend), rms(e_att), rms(e_cv), p.weight()


def test_exact_attitude_is_used_alone():
    blend, att, cv, w = _simulate(0.0)
    assert w > 0.99 and blend <= att + 1e-9 < cv


def test_noisy_attitude_gives_way_to_constant_velocity_on_smooth_motion():
    """1 deg white attitude noise: its increments are ~1.4 deg off, constant velocity far less on this
    smooth motion; the blend follows the better predictor."""
    blend, att, cv, w = _simulate(np.radians(1.0))
    assert w < 0.2
    assert blend < 0.5 * att and blend <= 1.2 * cv


def test_without_scores_or_attitude():
    p = RotationPredictor()
    R_cv, R_att = rodrigues([0.0, 0.1, 0.0]), rodrigues([0.0, 0.2, 0.0])
    assert np.allclose(p.predict(R_cv, R_att), R_att)       # no statistics yet: the attitude increment
    assert np.allclose(p.predict(R_cv, None), R_cv)
