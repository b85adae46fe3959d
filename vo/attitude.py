"""The autopilot attitude as a rotation prior for tracking: windowed prior and online noise estimate.

With attitude given, each tracked pose fuses the image with a rotation prior
(:func:`vo.geometry.refine_pose_rotation_prior`). Two questions decide how much the prior counts:

* **Is the attitude exact?** (A simulator's is, a real autopilot's is not.) Measured online:
  ``r_k = Log(R_vis,k R_att,k^T)`` (vision-only PnP rotation against the attitude) is the sum of
  a slowly varying part (vision drift, mounting error) and the attitude's frame-to-frame noise;
  vision rotation *increments* between consecutive frames are far more precise than either, so
  the robust spread of ``r_k - r_{k-1}`` over ``sqrt(2)`` bounds the attitude noise per axis
  (MAD estimate over the last ``history`` frames): ~0.01 deg with a simulator's attitude, some
  tenths of a degree with a real one. At or below ``exact_below_deg`` the attitude is exact.
  Before the first map exists the same is measured on the flow (:meth:`observe_derotated_flow`),
  so the initialization knows whether it may take its rotation from the attitude.
  Otherwise the prior uses the configured ``sigma_deg``: the online figure also holds the
  vision's own increment noise, which on blurred hand-held frames is of the same order, and a
  prior weakened by it let the scale drift 2-3x more in the measurements of issue 14.
* **How many attitudes to average?** The prior of frame ``k`` is the chordal mean of the attitudes
  ``A_j`` of the last ``window_frames`` tracked frames, each carried to frame ``k`` by the
  vision-only relative rotation ``V_k V_j^T``, so its 1-sigma is ``sigma / sqrt(n)``. With
  ``V = exp(b) Q`` (true rotation ``Q``, vision error ``b``) and ``A = exp(n) Q``, the carried
  attitude is ``exp(b_k - b_j + n_j) Q_k``: its error is the attitude noise plus the vision error
  *accumulated within the window* only, so the vision's own bias (the rotation/translation
  ambiguity of PnP, which scales the translation) does not enter the prior. It is a complementary
  filter: attitude at low frequency, vision increments at high frequency. (Carrying with the
  fused rotations instead would put the current vision error ``b_k`` back into the prior.)

Below ``exact_below_deg`` the attitude is treated as exact and the rotation is taken from it
(only the translation is solved), which is what a distant plane in hover needs: there a 0.1 deg
rotation error already moves the image like the centimetre oscillation being measured.
"""
from __future__ import annotations

from collections import deque

import numpy as np

from vo.geometry import rotvec

_MIN_VALUES = 6                   # residual components (3 per tracked frame, 2 per initialization frame)


class AttitudePrior:
    """Rotation prior from recent attitudes and their estimated (or given) noise.

    Args:
        window_frames: attitudes averaged into one prior (count, >= 1).
        sigma_deg: attitude error per axis of a (not exact) attitude, degrees (> 0).
        exact_below_deg: at or below this measured error the attitude is exact.
        history: frames of the online noise estimate (count).
    """

    def __init__(self, window_frames: int = 8, sigma_deg: float = 1.0, exact_below_deg: float = 0.05,
                 history: int = 30):
        if not sigma_deg > 0:
            raise ValueError(f"AttitudePrior sigma_deg={sigma_deg!r}: expected > 0 degrees")
        self.sigma_deg = float(sigma_deg)
        self.exact_below_deg = float(exact_below_deg)
        self._window = deque(maxlen=max(int(window_frames) - 1, 0))
        self._diffs = deque(maxlen=int(history))
        self._last_r = None
        self._measured = None

    def reset(self):
        """Forget the window and the last residual (after a loss: consecutive frames only)."""
        self._window.clear()
        self._last_r = None

    def measured_sigma_deg(self) -> float:
        """Online bound of the attitude noise per axis, degrees (inf until enough frames)."""
        if self._measured is None:
            if len(self._diffs) < _MIN_VALUES:
                self._measured = float("inf")
            else:
                d = np.abs(np.asarray(self._diffs))
                self._measured = float(np.degrees(1.4826 * np.median(d) / np.sqrt(2.0)))
        return self._measured

    def is_exact(self) -> bool:
        """The attitude is exact (rotation taken from it): measured noise at or below ``exact_below_deg``."""
        return self.measured_sigma_deg() <= self.exact_below_deg

    def prior(self, R_vis: np.ndarray, R_att: np.ndarray):
        """(prior rotation, its 1-sigma per axis in rad) for a frame whose vision-only (PnP) rotation
        is ``R_vis`` and attitude rotation ``R_att`` (both world-to-camera of the map)."""
        acc = R_att.copy()
        for R_j, R_att_j in self._window:
            acc += R_vis @ R_j.T @ R_att_j
        U, _, Vt = np.linalg.svd(acc)
        R_p = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
        return R_p, np.radians(self.sigma_deg) / np.sqrt(len(self._window) + 1)

    def rotate_map(self, G: np.ndarray):
        """The map was turned by the world rotation ``G`` (``R <- R G^T``): so are the window's rotations."""
        self._window = deque(((R_j @ G.T, A_j) for R_j, A_j in self._window), maxlen=self._window.maxlen)
        self._last_r = None

    def observe(self, R_vis: np.ndarray, R_att: np.ndarray):
        """Record a tracked frame: its vision-only (PnP) rotation and its attitude rotation."""
        self._residual(rotvec(R_vis @ R_att.T))
        self._window.append((np.asarray(R_vis, float).copy(), np.asarray(R_att, float)))

    def observe_derotated_flow(self, shift_px: np.ndarray, focal_px: float):
        """Record an initialization frame: the median image shift (pixels) left after removing the
        attitude's rotation increment from the frame-to-frame flow. It is the translational flow
        (smooth from frame to frame) plus the attitude increment's error times the focal length,
        so its frame-to-frame change measures the attitude noise before any pose is tracked."""
        self._residual(np.asarray(shift_px, float)[::-1] / float(focal_px))

    def break_sequence(self):
        """The next residual is not consecutive with the last one (a loss, a new reference)."""
        self._last_r = None

    def _residual(self, r: np.ndarray):
        if self._last_r is not None and len(self._last_r) == len(r):
            self._diffs.extend((r - self._last_r).tolist())
            self._measured = None
        self._last_r = r



class FrameAlignment:
    """The rotation between a new map's frame and the attitudes' frame, measured once and removed.

    A map's frame is its first keyframe's camera, and the attitude prior is expressed in it through
    that one frame's attitude (``R_a = R_att,ref^T R_att``), so the prior of every later frame is
    off by the reference attitude's own noise (1 deg RMS for a 1-deg attitude): a constant
    rotation of the whole map against the attitudes, ``E = R^T R_a`` (world coordinates: the same
    for every pose, whatever the camera does). Images cannot see it; the per-frame fusion
    (:func:`vo.pose.fuse_attitude`) fights it for the life of the map, a bias of ~3 sigma of its
    windowed prior on every frame. The mean of ``E_k`` over the last ``frames`` tracked frames
    (chordal mean, noise ``sigma / sqrt(frames)``) estimates it; the map is turned by its inverse
    as a rigid body once (:meth:`vo.odometry.MonocularVO._align_map`), which changes no
    reprojection error. Only once per map: re-aligning at every keyframe (30-frame mean) chases
    the tracker's own rotation drift and made the scale drift 4x worse on hand-held footage
    (docs/history.md, issue 14, session 9).
    """

    def __init__(self, frames: int = 10):
        self._E = deque(maxlen=max(int(frames), 1))
        self.done = False

    def reset(self):
        """A new map: measure again."""
        self._E.clear()
        self.done = False

    def observe(self, R: np.ndarray, R_att: np.ndarray):
        """Record a tracked frame: its pose rotation and its attitude (both world-to-camera of the map)."""
        if not self.done:
            self._E.append(np.asarray(R, float).T @ np.asarray(R_att, float))

    def correction(self):
        """World rotation ``G`` that turns the map onto the attitudes (``R <- R G^T``, ``X <- G X``);
        None until ``frames`` frames are recorded, and after it was applied."""
        if self.done or len(self._E) < self._E.maxlen:
            return None
        U, _, Vt = np.linalg.svd(np.sum(self._E, axis=0))
        return (U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt).T

    def applied(self):
        self.done = True
        self._E.clear()
