"""Rotation prediction of the next frame: constant velocity and attitude increments, each weighted by
how well it has predicted recently.

The pose prediction seeds KLT (map points projected with it) and the PnP refinement. Two rotation
predictors exist:

* constant angular velocity (the last frame-to-frame rotation applied once more): good on a car or
  a smooth hand-held pan, wrong at every jerk or reversal;
* the attitude increment since the previous frame (a gyro's): exact in a simulator and on a real
  autopilot whose attitude is gyro-integrated, but an attitude with independent per-frame noise of
  ``s`` degrees gives increments that are ``sqrt(2) s`` off -- at 1 deg and f = 700 px that is a
  17 px error in every KLT seed, far worse than constant velocity on smooth motion.

Which is better is a property of the platform and the attitude source, not known in advance, so
both are scored against the tracked rotation of every frame (the angle of ``R_tracked R_pred^T``),
and the prediction is their minimum-variance combination on the rotation manifold:
``R = Exp(w Log(R_att R_cv^T)) R_cv`` with ``w = v_cv / (v_cv + v_att)``, ``v`` the mean squared
error over the last ``history`` frames (errors of the two taken as independent). Until both have
``min_samples`` scores the attitude increment is used alone (the behaviour with an exact attitude,
where ``v_att`` stays ~0 and ``w`` ~1 for ever).
"""
from __future__ import annotations

from collections import deque

import numpy as np

from vo.geometry import rodrigues, rotvec


class RotationPredictor:
    """Blend of the constant-velocity and the attitude-increment rotation predictions.

    Args:
        history: frames of the error statistics (count).
        min_samples: scored frames of each predictor before the blend is used (count).
    """

    def __init__(self, history: int = 20, min_samples: int = 5):
        self._cv = deque(maxlen=int(history))
        self._att = deque(maxlen=int(history))
        self.min_samples = int(min_samples)

    def reset(self):
        self._cv.clear()
        self._att.clear()

    def weight(self) -> float:
        """Weight of the attitude increment in the blend, in [0, 1]."""
        if len(self._cv) < self.min_samples or len(self._att) < self.min_samples:
            return 1.0
        v_cv, v_att = float(np.mean(self._cv)), float(np.mean(self._att))
        if v_cv + v_att <= 0:
            return 1.0
        return v_cv / (v_cv + v_att)

    def predict(self, R_cv: np.ndarray, R_att: np.ndarray | None) -> np.ndarray:
        """Predicted world-to-camera rotation from the two predictions (``R_att`` None: ``R_cv``)."""
        if R_att is None:
            return R_cv
        w = self.weight()
        if w >= 1.0:
            return R_att
        return rodrigues(w * rotvec(R_att @ R_cv.T)) @ R_cv

    def score(self, R_tracked: np.ndarray, R_cv: np.ndarray, R_att: np.ndarray | None):
        """Record the errors (squared angles, rad^2) of both predictions against the tracked rotation."""
        if R_att is None:
            return
        self._cv.append(float(np.sum(rotvec(R_tracked @ R_cv.T) ** 2)))
        self._att.append(float(np.sum(rotvec(R_tracked @ R_att.T) ** 2)))
