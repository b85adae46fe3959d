"""Ground-truth camera trajectories for rendered test/benchmark sequences (metres, seconds).

Each generator returns a :class:`Trajectory` of body poses in a z-up world; the forward camera's
pose is ``R_wc = R_wb @ R_body_cam``, ``C_w = p_w`` (no lever arm). Motions are sums of
sinusoids, so velocities are analytic.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vo.config import R_BODY_CAM_FORWARD
from vo.geometry import euler_zyx


@dataclass
class Trajectory:
    """t_s (N,), position_m (N,3), velocity_mps (N,3), R_wb (N,3,3) body-to-world."""

    t_s: np.ndarray
    position_m: np.ndarray
    velocity_mps: np.ndarray
    R_wb: np.ndarray

    def camera_pose(self, i: int, R_body_cam: np.ndarray = R_BODY_CAM_FORWARD):
        """(R_wc, C_w) of the camera at sample i."""
        return self.R_wb[i] @ R_body_cam, self.position_m[i]

    def __len__(self):
        return len(self.t_s)


def _sines(t, rng, n, amp, f_lo, f_hi):
    a = amp * rng.uniform(0.5, 1.0, n) / np.sqrt(n)
    w = 2 * np.pi * rng.uniform(f_lo, f_hi, n)
    ph = rng.uniform(0, 2 * np.pi, n)
    x = np.sum(a[:, None] * np.sin(w[:, None] * t[None] + ph[:, None]), 0)
    dx = np.sum((a * w)[:, None] * np.cos(w[:, None] * t[None] + ph[:, None]), 0)
    return x, dx


def hover_trajectory(duration_s: float = 60.0, rate_hz: float = 30.0, amplitude_m: float = 0.1,
                     frequency_hz: float = 1.0, drift_m: float = 0.05, wobble_deg: float = 1.5,
                     seed: int = 0) -> Trajectory:
    """Hover in front of a wall: vertical oscillation + small horizontal drift + attitude wobble.

    Args:
        duration_s, rate_hz: length and frame rate.
        amplitude_m: vertical oscillation amplitude (paper: 5-20 cm).
        frequency_hz: vertical oscillation frequency (paper: 0.5-2 Hz).
        drift_m: RMS-scale of the slow horizontal drift (x toward the wall, y lateral).
        wobble_deg: scale of roll/pitch/yaw wobble.
        seed: drift/wobble/phase randomization.
    """
    if duration_s <= 0 or rate_hz <= 0:
        raise ValueError(f"hover_trajectory duration_s={duration_s}, rate_hz={rate_hz}: expected > 0")
    rng = np.random.default_rng(seed)
    t = np.arange(int(round(duration_s * rate_hz))) / rate_hz
    ph = rng.uniform(0, 2 * np.pi)
    w = 2 * np.pi * frequency_hz
    z = amplitude_m * np.sin(w * t + ph)
    dz = amplitude_m * w * np.cos(w * t + ph)
    x, dx = _sines(t, rng, 3, drift_m, 0.02, 0.15)
    y, dy = _sines(t, rng, 3, drift_m, 0.02, 0.15)
    wob = np.radians(wobble_deg)
    roll, _ = _sines(t, rng, 3, wob, 0.2, 1.5)
    pitch, _ = _sines(t, rng, 3, wob, 0.2, 1.5)
    yaw, _ = _sines(t, rng, 3, wob, 0.05, 0.5)
    R = np.array([euler_zyx(r, p, y_) for r, p, y_ in zip(roll, pitch, yaw)])
    return Trajectory(t, np.column_stack([x, y, z]), np.column_stack([dx, dy, dz]), R)


def driving_trajectory(n_frames: int = 120, rate_hz: float = 10.0, speed_mps: float = 10.0,
                       sway_m: float = 0.3, yaw_deg: float = 2.0, seed: int = 0) -> Trajectory:
    """KITTI-like drive along +x (about ``speed_mps / rate_hz`` metres between frames)."""
    rng = np.random.default_rng(seed)
    t = np.arange(int(n_frames)) / rate_hz
    y, dy = _sines(t, rng, 2, sway_m, 0.05, 0.2)
    z, dz = _sines(t, rng, 2, 0.03, 0.3, 1.0)
    yaw, _ = _sines(t, rng, 2, np.radians(yaw_deg), 0.05, 0.2)
    pitch, _ = _sines(t, rng, 2, np.radians(0.5), 0.3, 1.0)
    R = np.array([euler_zyx(0.0, p, yw) for p, yw in zip(pitch, yaw)])
    pos = np.column_stack([speed_mps * t, y, z])
    vel = np.column_stack([np.full_like(t, speed_mps), dy, dz])
    return Trajectory(t, pos, vel, R)
