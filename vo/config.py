"""VO configuration (dataclass, units in names) with validation that names the bad key."""
from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields

import numpy as np

# Forward-looking camera on a FLU body (x forward, y left, z up); camera optical frame is
# x right, y down, z forward. Columns are the camera axes expressed in the body frame.
R_BODY_CAM_FORWARD = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


@dataclass
class VOConfig:
    """Tuning of :class:`vo.odometry.MonocularVO`.

    Feature front end
        max_features: corners kept per frame (count).
        min_corner_distance_px: minimum spacing of detected corners (pixels).
        corner_quality: ``goodFeaturesToTrack`` quality level (fraction of the best corner).
        klt_window_px, klt_levels: pyramidal Lucas-Kanade window (pixels) and pyramid levels.
        klt_fb_max_px: forward-backward consistency threshold (pixels), <= 0 disables the check.
        anchor_refine: refine every track against the keyframe it was born in (stops KLT drift,
            which otherwise becomes scale drift over long hovers).
    Initialization
        init_min_flow_px: median corner displacement (pixels) before a two-view init is tried.
        init_good_flow_px: displacement at which init is tried at once.
        init_patience_s: after this long, init is tried on the largest displacement seen so far.
        init_min_parallax_deg: median triangulation angle required to accept an init.
        init_min_parallax_px: the same angle times the focal length (pixels of *translational*
            flow): a low-resolution camera needs a larger angle for the same depth accuracy, and
            a too-small first baseline gives a map whose depth disagrees with that baseline (so
            the scale set from it does not hold; see tests/vo/test_vo_sitl_scale.py).
        homography_ratio: model selection; homography chosen when S_H / (S_H + S_E) > this.
        init_depth_units: median scene depth of the initial map in VO units (defines the scale).
    Tracking / mapping
        pnp_reproj_px: PnP-RANSAC inlier threshold (pixels).
        min_tracked_points: fewer PnP inliers -> tracking lost (count).
        kf_min_tracked_ratio: new keyframe when tracked map points fall below this fraction of
            those seen at the last keyframe.
        kf_baseline_ratio: new keyframe when the distance to the nearest window keyframe exceeds
            this fraction of the median scene depth.
        tri_min_parallax_deg: a candidate track is promoted to a map point above this angle.
        ba_window_keyframes: keyframes in the windowed bundle adjustment (0 disables BA).
        ba_max_nfev: function evaluations per BA call.
        lost_reinit: re-initialize automatically after a loss (starts a new scale).
    Velocity (see :mod:`vo.velocity`)
        velocity_process_accel: white-acceleration spectral density of the constant-velocity
            Kalman filter (VO units / s^2, 1-sigma per sqrt(Hz)).
        velocity_meas_sigma: position measurement noise (VO units, 1-sigma).
    Output
        R_body_cam: 3x3 camera-to-body rotation (default forward-looking camera on FLU body).
    """

    max_features: int = 300
    min_corner_distance_px: float = 14.0
    corner_quality: float = 0.01
    klt_window_px: int = 21
    klt_levels: int = 3
    klt_fb_max_px: float = 0.0
    anchor_refine: bool = True
    init_min_flow_px: float = 3.0
    init_good_flow_px: float = 10.0
    init_patience_s: float = 0.4
    init_min_parallax_deg: float = 0.2
    init_min_parallax_px: float = 3.0
    homography_ratio: float = 0.45
    init_depth_units: float = 1.0
    pnp_reproj_px: float = 2.0
    min_tracked_points: int = 25
    kf_min_tracked_ratio: float = 0.7
    kf_baseline_ratio: float = 0.08
    tri_min_parallax_deg: float = 1.0
    ba_window_keyframes: int = 6
    ba_max_nfev: int = 8
    lost_reinit: bool = True
    velocity_process_accel: float = 10.0
    velocity_meas_sigma: float = 0.002
    R_body_cam: list = field(default_factory=lambda: R_BODY_CAM_FORWARD.tolist())

    def __post_init__(self):
        positive = ["max_features", "min_corner_distance_px", "corner_quality", "klt_window_px",
                    "init_min_flow_px", "init_good_flow_px", "init_depth_units", "pnp_reproj_px",
                    "min_tracked_points", "tri_min_parallax_deg", "ba_max_nfev",
                    "velocity_process_accel", "velocity_meas_sigma", "kf_baseline_ratio"]
        for key in positive:
            v = getattr(self, key)
            if not isinstance(v, (int, float)) or not np.isfinite(v) or v <= 0:
                raise ValueError(f"VOConfig.{key}={v!r}: expected a positive number")
        nonneg = ["klt_fb_max_px", "init_patience_s", "init_min_parallax_deg", "init_min_parallax_px", "ba_window_keyframes", "klt_levels"]
        for key in nonneg:
            v = getattr(self, key)
            if not isinstance(v, (int, float)) or not np.isfinite(v) or v < 0:
                raise ValueError(f"VOConfig.{key}={v!r}: expected a non-negative number")
        for key in ("homography_ratio", "kf_min_tracked_ratio"):
            v = getattr(self, key)
            if not 0 < v < 1:
                raise ValueError(f"VOConfig.{key}={v!r}: expected a fraction in (0, 1)")
        if self.klt_window_px % 2 == 0:
            raise ValueError(f"VOConfig.klt_window_px={self.klt_window_px}: expected an odd window size")
        if self.ba_window_keyframes == 1:
            raise ValueError("VOConfig.ba_window_keyframes=1: expected 0 (off) or >= 2")
        R = np.asarray(self.R_body_cam, float)
        if R.shape != (3, 3) or not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
            raise ValueError(f"VOConfig.R_body_cam={self.R_body_cam!r}: expected a 3x3 rotation matrix")

    @classmethod
    def from_dict(cls, d: dict) -> "VOConfig":
        known = {f.name for f in fields(cls)}
        bad = sorted(set(d) - known)
        if bad:
            raise ValueError(f"VOConfig: unknown key(s) {bad}; known keys: {sorted(known)}")
        return cls(**d)

    def to_dict(self) -> dict:
        return asdict(self)
