"""VO configuration (dataclass, units in names) with validation that names the bad key."""
from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields

import numpy as np

# Forward-looking camera on a FLU body (x forward, y left, z up); camera optical frame is
# x right, y down, z forward. Columns are the camera axes expressed in the body frame.
R_BODY_CAM_FORWARD = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
BA_LOSSES = ("soft_l1", "huber", "cauchy", "arctan", "linear")   # VOConfig.ba_loss
RS_VELOCITY_WINDOW_MAX_S = 2.0        # VOConfig.rs_velocity_window_s upper bound, s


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
        corner_subpixel: where new corners sit against the pixel grid (:func:`vo.frontend.detect_corners`):
            "none" (integer pixels: KLT then reads motion well below a pixel since the keyframe 10-25 % large)
            or "dither" (fixed R2 offsets in [-1/2, 1/2) px: unit gain on sub-pixel motion). The flight VO
            (``deploy.vo_adapter.FLIGHT_VO``: hovering at the stability edge, millimetres at metres) dithers;
            the default does not, because on real sequences of large motion the dither costs accuracy (24
            attitude-prior draws: KITTI 07 mean |drift| 15.2 / 18.9 % vs 12.5 / 13.8 %, EuRoC MH_01 median
            ATE 0.49 vs 0.31-0.35 % of the path; docs/history.md).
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
        ba_loss: robust loss of the bundle adjustment (``scipy.optimize.least_squares``, scale 1.5 px):
            ``soft_l1`` (default), ``huber`` (before issue 14's KITTI work: on a car's windows its
            steps were all rejected and the BA returned its start), ``cauchy``, ``arctan``, ``linear``.
        ba_focal_sigma: 0 (default) holds the calibrated focal length. > 0 frees one shared focal
            scale (fx = fy scale, principal point held) in every BA call, with a prior towards the
            calibration of this width (log scale per pixel-equivalent residual); the VO then uses
            the estimate everywhere (PnP, triangulation, prediction). Off by default: see vo/README.md.
        kf_max_rotation_deg: new keyframe when the camera has turned this much since the last
            keyframe (new corners are detected in the part of the view that rotated in).
        kf_min_live_tracks_ratio: new keyframe (and corner re-detection) when the live tracks,
            map points and candidates together, fall below this fraction of those alive right
            after the last keyframe (relative, so a poorly textured scene does not insert a
            keyframe every frame).
        klt_rescue_levels: when too few map points survive KLT, the frame is tracked again with
            this many extra pyramid levels and a 1.5x window (large unpredicted motion: a jerk,
            a fast turn); 0 disables the retry.
    Relocalization (see :mod:`vo.relocalize`)
        reloc_timeout_s: after a loss, relocalization into the existing map is tried for this
            long before a new map (a new scale) is started; 0 = never relocalize (a loss starts
            a new map at once). The default exceeds the flight failsafe budget (``vo_lost_s`` +
            ``level_hold_s`` = 2.3 s in deploy/estimator_default.json), so in flight a loss that
            relocalization cannot fix ends in a landing, never in a silent scale change.
        reloc_keyframes: recent keyframes kept in the relocalization database (count).
        reloc_orb_features: ORB features detected in a frame being relocalized (count).
        reloc_min_inliers: PnP-RANSAC inliers needed to accept a relocalized pose (count).
        reloc_reproj_px: PnP-RANSAC inlier threshold of relocalization (pixels; ORB corners are
            less precise than KLT tracks).
        lost_reinit: start a new map when relocalization has failed for ``reloc_timeout_s``;
            False = keep trying to relocalize for ever (the map, and its scale, are never given up).
        reacquire_keyframes: map points of this many recent keyframes that are no longer tracked are
            searched for again (:mod:`vo.reacquire`: projected, then KLT from the keyframe) after a
            relocalization and whenever fewer than twice ``min_tracked_points`` map points survive
            KLT; 0 disables it. (Not at every keyframe: KLT from an older keyframe's patch is biased
            once the view has changed much, and on a car those observations in the bundle
            adjustment made the scale drift more.)
    Attitude prior (when ``MonocularVO.process`` is given ``attitude``)
        attitude_sigma_deg: error of a real (not exact) attitude per axis, 1-sigma (degrees): the
            tracked pose is the maximum a-posteriori fusion of the image and the attitude prior
            (:mod:`vo.attitude`, :func:`vo.geometry.refine_pose_rotation_prior`). Deliberately
            conservative (1 deg per axis, 1.7 deg RMS, for autopilots good to about 1 deg): the
            image side of the fusion treats the map points as exact, so it is over-confident, and
            a prior weighted as if it were exact at 0.6 deg made the scale drift more (issue 14).
        attitude_exact_below_deg: an attitude whose measured noise (online, :mod:`vo.attitude`)
            is at or below this is exact: the rotation is taken from it and only the translation
            is solved (a simulator's true attitude; over a distant plane in hover even 0.1 deg of
            rotation error moves the image like the oscillation being measured).
        init_attitude_check_max_s: with attitude given, the first initialization waits up to this
            long (from the first attitude) for the attitude noise to be measured (~8 frames), so
            that it takes its rotation from the attitude only if that is exact.
        attitude_window_frames: the prior of a frame averages the attitudes of this many recent
            tracked frames (carried to it by the tracked relative rotation), so its 1-sigma is
            ``attitude_sigma / sqrt(n)`` (1 = this frame's attitude only).
        attitude_align_frames: once per map, at the first keyframe after this many tracked frames,
            the map is turned as a rigid body by the mean rotation between its poses and their
            attitudes over those frames (the reference keyframe's attitude noise, which otherwise
            biases the prior for the life of the map; :class:`vo.attitude.FrameAlignment`); 0 = off.
            Not used with an exact attitude.
    Velocity (see :mod:`vo.velocity`)
        velocity_process_accel: white-acceleration spectral density of the constant-velocity
            Kalman filter (VO units / s^2, 1-sigma per sqrt(Hz)).
        velocity_meas_sigma: position measurement noise (VO units, 1-sigma).
    Rolling shutter (see :mod:`vo.rolling_shutter`; only with ``camera.readout_s > 0``)
        rs_velocity_window_s: the camera velocity of the translation term is the least-squares slope of
            the VO positions of the last this many seconds (:func:`vo.rolling_shutter.window_velocity`);
            0 = the constant-velocity filter's velocity (differenced position noise at slow cameras). The
            default stays 0: 0.2 s measured no better in the SITL at 25 fps / 100 ms (36 flights) and lost a
            flight at 30 fps / 50 ms (docs/sitl/heldout_cameras.md, rs12 section).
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
    corner_subpixel: str = "none"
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
    ba_loss: str = "soft_l1"
    ba_focal_sigma: float = 0.0
    kf_max_rotation_deg: float = 15.0
    kf_min_live_tracks_ratio: float = 0.5
    klt_rescue_levels: int = 2
    reloc_timeout_s: float = 2.5
    reloc_keyframes: int = 20
    reloc_orb_features: int = 1000
    reloc_min_inliers: int = 30
    reloc_reproj_px: float = 4.0
    reacquire_keyframes: int = 5
    attitude_sigma_deg: float = 1.0
    attitude_exact_below_deg: float = 0.05
    attitude_window_frames: int = 8
    init_attitude_check_max_s: float = 1.0
    attitude_align_frames: int = 10
    lost_reinit: bool = True
    velocity_process_accel: float = 10.0
    velocity_meas_sigma: float = 0.002
    rs_velocity_window_s: float = 0.0
    R_body_cam: list = field(default_factory=lambda: R_BODY_CAM_FORWARD.tolist())

    def __post_init__(self):
        positive = ["max_features", "min_corner_distance_px", "corner_quality", "klt_window_px",
                    "init_min_flow_px", "init_good_flow_px", "init_depth_units", "pnp_reproj_px",
                    "min_tracked_points", "tri_min_parallax_deg", "ba_max_nfev",
                    "velocity_process_accel", "velocity_meas_sigma", "kf_baseline_ratio",
                    "kf_max_rotation_deg", "reloc_keyframes", "reloc_orb_features", "reloc_min_inliers",
                    "reloc_reproj_px", "attitude_window_frames", "attitude_sigma_deg"]
        for key in positive:
            v = getattr(self, key)
            if not isinstance(v, (int, float)) or not np.isfinite(v) or v <= 0:
                raise ValueError(f"VOConfig.{key}={v!r}: expected a positive number")
        nonneg = ["klt_fb_max_px", "ba_focal_sigma", "init_patience_s", "init_min_parallax_deg", "init_min_parallax_px", "ba_window_keyframes", "klt_levels", "reacquire_keyframes",
                  "klt_rescue_levels", "reloc_timeout_s", "attitude_exact_below_deg",
                  "init_attitude_check_max_s", "attitude_align_frames"]
        for key in nonneg:
            v = getattr(self, key)
            if not isinstance(v, (int, float)) or not np.isfinite(v) or v < 0:
                raise ValueError(f"VOConfig.{key}={v!r}: expected a non-negative number")
        v = self.rs_velocity_window_s
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v) or not 0 <= v <= RS_VELOCITY_WINDOW_MAX_S:
            raise ValueError(f"VOConfig.rs_velocity_window_s={v!r}: expected seconds in [0, {RS_VELOCITY_WINDOW_MAX_S:g}] "
                             "(0 = the constant-velocity filter's velocity; a longer window averages away the motion "
                             "the rolling-shutter term corrects)")
        for key in ("homography_ratio", "kf_min_tracked_ratio", "kf_min_live_tracks_ratio"):
            v = getattr(self, key)
            if not 0 < v < 1:
                raise ValueError(f"VOConfig.{key}={v!r}: expected a fraction in (0, 1)")
        if self.klt_window_px % 2 == 0:
            raise ValueError(f"VOConfig.klt_window_px={self.klt_window_px}: expected an odd window size")
        for key in ("max_features", "klt_window_px", "klt_levels", "klt_rescue_levels", "min_tracked_points",
                    "ba_window_keyframes", "ba_max_nfev", "reloc_keyframes", "reacquire_keyframes", "reloc_orb_features", "reloc_min_inliers",
                    "attitude_window_frames"):
            v = getattr(self, key)
            if isinstance(v, bool) or int(v) != v:
                raise ValueError(f"VOConfig.{key}={v!r}: expected an integer count")
        for key in ("lost_reinit", "anchor_refine"):
            if not isinstance(getattr(self, key), bool):
                raise ValueError(f"VOConfig.{key}={getattr(self, key)!r}: expected True or False")
        if self.corner_subpixel not in ("dither", "none"):
            raise ValueError(f"VOConfig.corner_subpixel={self.corner_subpixel!r}: expected 'dither' or 'none'")
        if self.ba_loss not in BA_LOSSES:
            raise ValueError(f"VOConfig.ba_loss={self.ba_loss!r}: expected one of {BA_LOSSES}")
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
