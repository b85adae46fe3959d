"""Rolling-shutter compensation of tracked features before the pose solve (gyro + constant velocity).

A rolling-shutter camera reads its rows out one after another over ``readout_s``: row ``y`` of a frame
stamped ``t`` (the stamp is the *middle* row's time, as :class:`deploy.vehicles.sim_camera.SimCamera`
stamps) is seen at ``t + δ(y)``, ``δ(y) = readout_s · ((y + 0.5) / H - 0.5)``. A camera that turns at
``ω`` during the readout stretches or shears the image by ``ω·δ``; over a distant wall a vertical
stretch reads as a change of depth of ``d·ω·readout/2`` — 7 mm at 7 m for 0.1 rad/s and 20 ms, enough
to close a loop from the horizontal hold's pitch commands back onto the measured position.

First order in ``δ`` (exact enough for ``|ω δ| ≪ 1``), the row's camera is the stamp's camera turned by
``exp([ω_c] δ)`` and moved by ``v δ``: a feature's bearing is turned back into the stamp's camera
(:func:`derotate`) and its map point is moved by ``-v δ`` (:func:`compensate`), after which the
ordinary global-shutter PnP gives the pose at the stamp. ``ω_c`` is the camera-frame angular velocity
(a gyro: :func:`body_rate_from_attitudes`), ``v`` the camera centre's velocity in map units.

Where ``v`` comes from matters at slow cameras: the VO's constant-velocity filter velocity is one-step
differenced position noise (its noise gain is ~1.3 position-sigmas per frame interval), and the term puts
``−δ·v`` back into the positions the filter reads next, a loop inside the VO (at 25 fps / 100 ms it read a
+32 % scale on a held-out flight, docs/sitl/heldout_cameras.md). :func:`window_velocity` is the
least-squares slope of the recent VO positions over a window given in seconds (so it means the same at any
frame rate): for ``n`` evenly spaced samples its noise gain is ``sqrt(12 / (n (n² − 1)))`` per interval,
0.11 for 10 samples, at a lag of half the window.
"""
from __future__ import annotations

import numpy as np

from vo.geometry import rotvec


def row_time_offsets(py: np.ndarray, height_px: int, readout_s: float) -> np.ndarray:
    """Readout time of pixel rows ``py`` relative to the frame stamp (the middle row), seconds."""
    return float(readout_s) * ((np.asarray(py, float) + 0.5) / float(height_px) - 0.5)


def _rotate(vecs: np.ndarray, rotvecs: np.ndarray) -> np.ndarray:
    """Rotate each row of ``vecs`` by the matching rotation vector (Rodrigues, vectorized)."""
    th = np.linalg.norm(rotvecs, axis=1, keepdims=True)
    safe = np.where(th > 1e-12, th, 1.0)
    k = rotvecs / safe
    c, s = np.cos(th), np.sin(th)
    kxv = np.cross(k, vecs)
    kdv = np.sum(k * vecs, axis=1, keepdims=True)
    out = vecs * c + kxv * s + k * kdv * (1.0 - c)
    return np.where(th > 1e-12, out, vecs)


def derotate(K: np.ndarray, px: np.ndarray, omega_c: np.ndarray, dt_s: np.ndarray) -> np.ndarray:
    """Pixels ``px`` (N x 2, seen at ``dt_s`` after the stamp by a camera turning at ``omega_c`` rad/s,
    camera frame) as the camera at the stamp would have seen them (pure rotation, no depth needed)."""
    px = np.asarray(px, float)
    Kinv = np.linalg.inv(K)
    b = np.hstack([px, np.ones((len(px), 1))]) @ Kinv.T
    b = _rotate(b, np.outer(np.asarray(dt_s, float), np.asarray(omega_c, float)))
    h = b @ K.T
    with np.errstate(divide="ignore", invalid="ignore"):
        out = h[:, :2] / h[:, 2:3]
    return np.where(np.isfinite(out) & (h[:, 2:3] > 0), out, px)


def compensate(K, px, X, *, height_px: int, readout_s: float, omega_c=None, v_map=None):
    """Features of a rolling-shutter frame as a global-shutter camera at the stamp: returns (px, X).

    Args:
        K: 3x3 intrinsics; px: N x 2 undistorted pixels; X: N x 3 map points (map units).
        height_px, readout_s: the camera's rows and readout time (top to bottom), s.
        omega_c: camera-frame angular velocity at the stamp, rad/s (None: no rotation correction).
        v_map: camera-centre velocity in the map frame, map units/s (None: no translation correction).
    """
    px = np.asarray(px, float)
    X = np.asarray(X, float)
    if readout_s <= 0 or len(px) == 0:
        return px, X
    dt = row_time_offsets(px[:, 1], height_px, readout_s)
    if omega_c is not None and np.all(np.isfinite(omega_c)):
        px = derotate(K, px, omega_c, dt)
    if v_map is not None and np.all(np.isfinite(v_map)):
        X = X - np.outer(dt, np.asarray(v_map, float))
    return px, X


def window_velocity(t_s, positions, window_s: float, *, min_span_fraction: float = 0.5):
    """Least-squares slope of ``positions`` (N x 3, map units) against ``t_s`` (N, seconds) over the samples
    within ``window_s`` of the newest one: a velocity, map units/s, or None when those samples span less than
    ``min_span_fraction · window_s`` (too few to average the position noise: right after an initialization
    or relocalization; no translation correction is better than a noisy one there)."""
    if not (np.isfinite(window_s) and window_s > 0):
        raise ValueError(f"window_velocity: window_s = {window_s!r}, expected a positive number of seconds")
    t = np.asarray(t_s, float).reshape(-1)
    P = np.asarray(positions, float).reshape(len(t), 3)
    if len(t) < 2:
        return None
    sel = t >= t[-1] - window_s - 1e-9
    t, P = t[sel], P[sel]
    if len(t) < 2 or t[-1] - t[0] < min_span_fraction * window_s:
        return None
    tc = t - t.mean()
    den = float(tc @ tc)
    if not den > 0:
        return None
    v = tc @ (P - P.mean(axis=0)) / den
    return v if np.all(np.isfinite(v)) else None


def body_rate_from_attitudes(R_wb_a, t_a_s: float, R_wb_b, t_b_s: float) -> np.ndarray:
    """Body-frame angular velocity (rad/s) between two body-to-world attitudes (``dR/dt = R [ω]``)."""
    dt = float(t_b_s - t_a_s)
    if not dt > 0:
        raise ValueError(f"body_rate_from_attitudes: t_b - t_a = {dt!r} s, expected > 0")
    return rotvec(np.asarray(R_wb_a, float).T @ np.asarray(R_wb_b, float)) / dt
