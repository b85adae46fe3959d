"""Causal velocity from VO positions: a per-axis constant-velocity linear Kalman filter.

State ``[p, v]`` per axis; process noise is white acceleration with spectral density ``q``
(VO units^2 / s^3), measurement is the VO position with 1-sigma ``r`` (VO units). The filter is
causal (uses only past and current frames) and handles irregular frame intervals. Its steady-state
lag is what ``sweeps/calibrate_vo_noise.py`` reports as ``latency_s``.
"""
from __future__ import annotations

import numpy as np


class ConstantVelocityFilter:
    """Three independent constant-velocity Kalman filters (x, y, z)."""

    def __init__(self, accel_density: float, meas_sigma: float):
        self.q = float(accel_density) ** 2
        self.r = float(meas_sigma) ** 2
        self.reset()

    def reset(self, position: np.ndarray | None = None, t_s: float | None = None):
        self.t_s = t_s
        self.x = np.zeros((3, 2))
        if position is not None:
            self.x[:, 0] = position
        self.P = np.tile(np.diag([self.r, 1.0]), (3, 1, 1))
        self.initialized = position is not None

    def update(self, position: np.ndarray, t_s: float) -> np.ndarray:
        """Fuse one position (VO units) at time ``t_s`` (s); returns the velocity (VO units/s)."""
        position = np.asarray(position, float)
        if not self.initialized or self.t_s is None:
            self.reset(position, t_s)
            return self.x[:, 1].copy()
        dt = max(float(t_s - self.t_s), 1e-6)
        self.t_s = t_s
        F = np.array([[1.0, dt], [0.0, 1.0]])
        Q = self.q * np.array([[dt ** 3 / 3, dt ** 2 / 2], [dt ** 2 / 2, dt]])
        for i in range(3):
            x = F @ self.x[i]
            P = F @ self.P[i] @ F.T + Q
            S = P[0, 0] + self.r
            k = P[:, 0] / S
            x = x + k * (position[i] - x[0])
            P = P - np.outer(k, P[0, :])
            self.x[i], self.P[i] = x, P
        return self.x[:, 1].copy()

    def scale(self, factor: float):
        """Rescale the state (used by ``MonocularVO.rescale_map``)."""
        self.x *= factor
        self.P *= factor ** 2
        self.q *= factor ** 2
        self.r *= factor ** 2
