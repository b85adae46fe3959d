"""Monocular VO with one consistent (unknown) scale: map points + PnP tracking + keyframes + BA.

Pipeline per frame (:meth:`MonocularVO.process`):

1. gray + exposure normalization, KLT pyramid;
2. frame-to-frame KLT of all tracks, seeded by projecting map points with the predicted pose
   (constant velocity; with attitude, the rotation is the previous pose turned by the attitude
   change since the previous frame, so fast turns leave KLT only the residual); a frame on which
   too few map points survive is tracked again with ``klt_rescue_levels`` more pyramid levels and
   a larger window; each track is then refined against the keyframe it was born in ("anchored"
   KLT), so long hovers do not accumulate KLT drift (which would become scale drift);
3. initialization (:mod:`vo.initializer`) until a two-view geometry with enough parallax is found;
   the initial map is scaled to a median depth of ``init_depth_units`` — this fixes the VO scale
   ``λ`` (``V_vision = V_world / λ``) for the life of the map; nothing reads ground truth;
4. tracking: PnP (Levenberg-Marquardt from the prediction, PnP-RANSAC fallback) against the map
   (:mod:`vo.pose`); with attitude given, the pose is fused with it (:mod:`vo.attitude`): an
   attitude measured to be exact (a simulator's) gives the rotation and only the translation is
   solved, a real one is a rotation prior of ``attitude_sigma_deg`` averaged over recent frames;
   once per map the map is turned as a rigid body onto the attitudes' frame (the reference
   keyframe's attitude error, :class:`vo.attitude.FrameAlignment`);
   Over a distant plane, or a camera orbiting an object, PnP alone splits the image motion
   between rotation and translation with a bias that scales the translation (5-15 % vertical
   scale error in hover, tens of percent of scale drift on hand-held footage);
5. candidate tracks are triangulated into map points once their parallax exceeds
   ``tri_min_parallax_deg``; keyframes are inserted on track loss, baseline, rotation
   (``kf_max_rotation_deg``) or thinning tracks, new corners are detected there and a windowed
   bundle adjustment (:mod:`vo.refine`) runs;
6. velocity from a causal constant-velocity Kalman filter (:mod:`vo.velocity`).

Output frame: without attitude, the optical frame of the first initialization image (x right,
y down, z forward). With attitude (body-to-world, e.g. from the autopilot) given at the
initialization image, the output is rotated into the world frame (``R_world_body @ R_body_cam``),
so the output z axis is the world vertical; the origin stays the first camera centre. The
camera-body lever arm is ignored (the camera centre is reported).

Re-acquisition: when fewer than twice ``min_tracked_points`` map points survive KLT (a turn, a
jerk), and right after a relocalization, map points of the recent keyframes that are not tracked
any more are projected with the predicted (relocalized) pose and found again by KLT from their
keyframe (:mod:`vo.reacquire`), before the pose is solved: the map is not given up while it still
covers the view.

Relocalization: after a loss of tracking (``TrackingState.LOST``, event ``"lost"``) the map is
kept and every frame is relocalized against the recent keyframes (ORB matches seed KLT from the
keyframe image, then PnP-RANSAC against its map points, :mod:`vo.relocalize`), the first attempt
on the very frame that lost tracking; on success tracking resumes in the same map, with the same
``map_id`` and scale (event ``"relocalized"``), from a keyframe inserted there. Only when
relocalization has failed for ``reloc_timeout_s`` (and ``lost_reinit``) is a new map started:
every initialization starts a new map with a new, unrelated scale and increments ``map_id``
(event ``"initialized"``).
"""
from __future__ import annotations

import enum
import logging
from dataclasses import dataclass, field

import cv2
import numpy as np

from vo.attitude import AttitudePrior, FrameAlignment
from vo.camera import PinholeCamera
from vo.config import VOConfig
from vo.frontend import build_pyramid, detect_corners, normalize_exposure, to_gray, track_klt
from vo.geometry import as_rotation, rodrigues, rot_to_quat, rotvec
from vo.initializer import initialize_two_view
from vo.prediction import RotationPredictor
from vo.pose import fuse_attitude, reprojection_errors, solve_pnp
from vo.refine import bundle_adjust
from vo.reacquire import reacquire
from vo.relocalize import KeyframeDatabase
from vo.rolling_shutter import compensate as rs_compensate
from vo.rolling_shutter import window_velocity
from vo.velocity import ConstantVelocityFilter

log = logging.getLogger(__name__)


class TrackingState(str, enum.Enum):
    INITIALIZING = "initializing"
    TRACKING = "tracking"
    LOST = "lost"


@dataclass
class VOEstimate:
    """One frame's output.

    Attributes:
        t_s: frame time, s.
        state: tracking state; position/velocity are valid only when ``ok``.
        ok: True while tracking.
        position: camera centre in the output frame, VO units (NaN when not ok).
        velocity: causal velocity estimate, VO units/s (NaN when not ok).
        R_out_cam: camera-to-output-frame rotation (NaN when not ok).
        quaternion: the same as (w, x, y, z).
        map_id: increments at every (re-)initialization: a new map has a new scale.
        n_tracked: PnP inliers this frame; n_features: live tracks; n_map_points; n_keyframes.
        events: e.g. ["initialized"], ["keyframe"], ["lost"], ["relocalized"] (back in the same map).
        reprojection_rms_px: RMS of PnP inlier reprojection errors, pixels.
        init_baseline_units: length of the first two-view baseline of this map, VO units.
        backfill: on an initialization frame only, the poses in the new map of the earlier frames
            the initialization waited through, ``[(t_s, position, R_out_cam)]`` (offline use:
            trajectories, evaluation; a causal consumer ignores it).
    """

    t_s: float
    state: TrackingState
    ok: bool
    position: np.ndarray
    velocity: np.ndarray
    R_out_cam: np.ndarray
    quaternion: np.ndarray
    map_id: int
    n_tracked: int
    n_features: int
    n_map_points: int
    n_keyframes: int
    events: list = field(default_factory=list)
    reprojection_rms_px: float = float("nan")
    init_baseline_units: float = float("nan")
    backfill: list = field(default_factory=list)


@dataclass
class _Keyframe:
    kf_id: int
    t_s: float
    R_cw: np.ndarray
    t_cw: np.ndarray
    obs_pid: np.ndarray
    obs_px: np.ndarray
    n_inliers: int

    @property
    def center(self) -> np.ndarray:
        return -self.R_cw.T @ self.t_cw


NAN3 = np.full(3, np.nan)
_MAX_BACKFILL_FRAMES = 300         # initialization frames remembered for VOEstimate.backfill
_MAX_POSITION_HISTORY = 1024       # tracked positions kept for the rolling-shutter window velocity


class MonocularVO:
    """Monocular visual odometry.

    Args:
        camera: intrinsics of the (undistorted or distorted, see ``camera.dist``) images.
        config: tuning; defaults are for 640x480 at 10-60 Hz.

    Example::

        vo = MonocularVO(PinholeCamera.default(), VOConfig())
        for t, img in frames:
            est = vo.process(img, t)
            if est.ok: use(est.position, est.velocity)
    """

    def __init__(self, camera: PinholeCamera, config: VOConfig | None = None):
        self.camera = camera
        self.cfg = config or VOConfig()
        self.K = camera.K
        self._dist = camera.dist_array
        self._map_undistort = None
        if self._dist is not None:
            self._map_undistort = cv2.initUndistortRectifyMap(self.K, self._dist, None, self.K,
                                                              (camera.width_px, camera.height_px), cv2.CV_16SC2)
        self.R_body_cam = np.asarray(self.cfg.R_body_cam, float)
        self.map_id = -1
        self.frame_index = 0
        self._vel = ConstantVelocityFilter(self.cfg.velocity_process_accel, self.cfg.velocity_meas_sigma)
        self._kfdb = KeyframeDatabase(self.cfg.reloc_keyframes, self.cfg.reloc_orb_features)
        self._rot_pred = RotationPredictor()
        self._att = AttitudePrior(self.cfg.attitude_window_frames, self.cfg.attitude_sigma_deg,
                                  self.cfg.attitude_exact_below_deg)
        self._align = FrameAlignment(max(self.cfg.attitude_align_frames, 1))
        self._prev_R_att = None
        self._body_rate = None
        self._first_attitude_s = None
        self._backfill = []
        self._start_new_map()

    # ------------------------------------------------------------------ state
    def _start_new_map(self):
        self.state = TrackingState.INITIALIZING
        self.map_X = np.zeros((0, 3))
        self.kfs: list[_Keyframe] = []
        self._pyr: dict[int, list] = {}
        self._trk_px = np.zeros((0, 2), np.float32)
        self._trk_pid = np.zeros(0, int)
        self._trk_kf = np.zeros(0, int)
        self._trk_anchor = np.zeros((0, 2), np.float32)
        self._ref = None
        self._R_out_c0 = np.eye(3)
        self._pose = None
        self._pose_prev = None
        self._init_baseline = float("nan")
        self._vel_reset()
        self._prev_pyr = None
        self._median_depth = 1.0
        self._lost_since_s = None
        self._kf_live_tracks = 0
        self._att.reset()
        self._align.reset()
        self._kfdb.clear()

    def rescale_map(self, factor: float):
        """Multiply all map points, poses and the velocity state by ``factor`` (simulation only).

        Lets a software-in-the-loop simulator choose the world-to-VO scale λ
        (``V_vision = V_world / λ``): with the true first baseline ``b_m`` (metres, from ground
        truth) and ``est.init_baseline_units``, ``factor = b_m / (λ · init_baseline_units)``.
        See :meth:`set_scale_lambda`. Never used by the VO itself.
        """
        if not np.isfinite(factor) or factor <= 0:
            raise ValueError(f"rescale_map factor={factor!r}: expected a positive finite number")
        self.map_X = self.map_X * factor
        for kf in self.kfs:
            kf.t_cw = kf.t_cw * factor
        if self._pose is not None:
            self._pose = (self._pose[0], self._pose[1] * factor)
        if self._pose_prev is not None:
            self._pose_prev = (self._pose_prev[0], self._pose_prev[1] * factor)
        self._vel.scale(factor)
        self._pos_hist = [(t, p * factor) for t, p in self._pos_hist]
        self._init_baseline *= factor
        self._median_depth *= factor

    def set_scale_lambda(self, true_baseline_m: float, lambda_: float):
        """Rescale the current map so that ``V_vision = V_world / lambda_`` (simulation only).

        Args:
            true_baseline_m: ground-truth distance between the two initialization frames, metres.
            lambda_: requested scale, metres per VO unit.
        """
        if not (true_baseline_m > 0 and lambda_ > 0) or not np.isfinite(self._init_baseline):
            raise ValueError(f"set_scale_lambda(true_baseline_m={true_baseline_m}, lambda_={lambda_}): needs positive "
                             "values and an initialized map")
        self.rescale_map(true_baseline_m / (lambda_ * self._init_baseline))

    # ------------------------------------------------------------------ main entry
    def process(self, image: np.ndarray, t_s: float, attitude=None, body_rate=None) -> VOEstimate:
        """Process one image.

        Args:
            image: HxW uint8 gray or HxWx3 BGR, size of ``camera``.
            t_s: timestamp, seconds (monotonic; a rolling-shutter frame's middle row).
            attitude: optional body-to-world rotation (3x3 or quaternion w, x, y, z) at this frame.
            body_rate: optional body-frame angular velocity at this frame, rad/s (a gyro): with a
                rolling-shutter camera (``camera.readout_s > 0``) the tracked features are turned back to
                the stamp's camera before the pose solve (:mod:`vo.rolling_shutter`).
        Returns:
            VOEstimate.
        """
        gray = to_gray(image)
        if gray.shape != (self.camera.height_px, self.camera.width_px):
            raise ValueError(f"image size {gray.shape[::-1]} != camera size ({self.camera.width_px}, {self.camera.height_px})")
        if self._map_undistort is not None:
            gray = cv2.remap(gray, *self._map_undistort, cv2.INTER_LINEAR)
        gray = normalize_exposure(gray)
        pyr = build_pyramid(gray, self.cfg.klt_window_px, self.cfg.klt_levels)
        R_att = as_rotation(attitude) if attitude is not None else None
        self._body_rate = None if body_rate is None else np.asarray(body_rate, float).reshape(3)
        if R_att is not None and self._first_attitude_s is None:
            self._first_attitude_s = t_s
        events: list[str] = []
        rms = float("nan")
        if self.state == TrackingState.LOST and not self._may_relocalize(t_s):
            log.info("relocalization failed for %.2f s: starting a new map", t_s - self._lost_since_s)
            self._start_new_map()
        if self.state == TrackingState.INITIALIZING:
            self._initializing(gray, pyr, t_s, R_att, events)
        elif self.state == TrackingState.LOST:
            rms = self._relocalize(gray, pyr, t_s, events)
        else:
            rms = self._track(gray, pyr, t_s, events, R_att)
        self._prev_pyr = pyr
        self._prev_R_att = R_att
        self.frame_index += 1
        est = self._estimate(t_s, events, rms)
        if self._backfill:
            est.backfill, self._backfill = self._backfill, []
        return est

    # ------------------------------------------------------------------ initialization
    def _set_reference(self, gray, pyr, t_s, R_att):
        c = self.cfg
        px = detect_corners(gray, c.max_features, c.corner_quality, c.min_corner_distance_px,
                            subpixel=c.corner_subpixel)
        self._ref = dict(t_s=t_s, R_att=R_att, max_flow=0.0, uid=np.arange(len(px)), hist=[])
        self._pyr = {0: pyr}
        self._trk_px = px.copy()
        self._trk_anchor = px.copy()
        self._trk_pid = np.full(len(px), -1)
        self._trk_kf = np.zeros(len(px), int)

    def _initializing(self, gray, pyr, t_s, R_att, events):
        c = self.cfg
        if self._ref is None or self._prev_pyr is None:
            self._set_reference(gray, pyr, t_s, R_att)
            return
        guess = None
        if R_att is not None and self._prev_R_att is not None:
            guess = self._rotate_px(self._relative_rotation(self._prev_R_att, R_att), self._trk_px, gray.shape)
        ok = self._klt_step(pyr, gray.shape, guess=guess)
        self._ref["uid"] = self._ref["uid"][ok]
        if len(self._ref["hist"]) < _MAX_BACKFILL_FRAMES:
            self._ref["hist"].append((t_s, self._ref["uid"].copy(), self._trk_px.copy()))
        if guess is not None and ok.sum() >= 10:
            self._att.observe_derotated_flow(np.median(self._trk_px - guess[ok], axis=0), self.K[0, 0])
        elif R_att is not None:
            self._att.break_sequence()
        if len(self._trk_px) < max(40, c.min_tracked_points):
            self._set_reference(gray, pyr, t_s, R_att)
            return
        R_prior = None
        if R_att is not None and self._ref["R_att"] is not None:
            R_prior = self._relative_rotation(self._ref["R_att"], R_att)
        anchor = self._trk_anchor
        if R_prior is not None:
            # translational flow only: attitude changes (the roll of a sideways sway) move every
            # pixel but give no parallax, and an init attempted on them has a tiny baseline
            h = np.hstack([anchor, np.ones((len(anchor), 1))]) @ (self.K @ R_prior @ np.linalg.inv(self.K)).T
            anchor = h[:, :2] / h[:, 2:3]
        flow = float(np.median(np.linalg.norm(self._trk_px - anchor, axis=1)))
        elapsed = t_s - self._ref["t_s"]
        self._ref["max_flow"] = max(self._ref["max_flow"], flow)
        if (R_prior is not None and not np.isfinite(self._att.measured_sigma_deg())
                and t_s - self._first_attitude_s < c.init_attitude_check_max_s):
            # a few frames more, until the attitude noise is measured: the initializer may take its
            # rotation from an exact attitude only, and a noisy one would distort the first map
            return
        attempt = flow >= c.init_min_flow_px and (
            flow >= c.init_good_flow_px or (elapsed >= c.init_patience_s and flow >= 0.95 * self._ref["max_flow"]))
        if not attempt:
            if elapsed > 10 * max(c.init_patience_s, 0.5) and flow < c.init_min_flow_px:
                self._set_reference(gray, pyr, t_s, R_att)
            return
        res = initialize_two_view(self._trk_anchor, self._trk_px, self.K, homography_ratio=c.homography_ratio,
                                  reproj_px=c.pnp_reproj_px, min_parallax_deg=c.init_min_parallax_deg,
                                  min_points=max(40, c.min_tracked_points), R_prior=R_prior,
                                  prior_is_exact=R_prior is not None and self._att.is_exact(),
                                  min_parallax_px=c.init_min_parallax_px)
        if res is None:
            if elapsed > 10 * max(c.init_patience_s, 0.5):
                self._set_reference(gray, pyr, t_s, R_att)
            return
        s = c.init_depth_units / float(np.median(res.points[:, 2]))
        X = res.points * s
        t = res.t * s
        self.map_id += 1
        self.map_X = X
        keep = res.inlier_index
        n = len(keep)
        uid_of_pid = self._ref["uid"][keep]
        pid = np.arange(n)
        self._trk_px = self._trk_px[keep]
        self._trk_anchor = self._trk_anchor[keep]
        self._trk_pid = pid
        self._trk_kf = np.zeros(n, int)
        self.kfs = [_Keyframe(0, self._ref["t_s"], np.eye(3), np.zeros(3), pid.copy(), self._trk_anchor.copy(), n),
                    _Keyframe(1, t_s, res.R.copy(), t.copy(), pid.copy(), self._trk_px.copy(), n)]
        self._pose = (res.R.copy(), t.copy())
        self._pose_prev = (np.eye(3), np.zeros(3))
        self._init_baseline = float(np.linalg.norm(t))
        self._median_depth = c.init_depth_units
        self._R_out_c0 = (self._ref["R_att"] @ self.R_body_cam) if self._ref["R_att"] is not None else np.eye(3)
        self.state = TrackingState.TRACKING
        self._pyr[1] = pyr
        self._vel_reset()
        self._vel_update(self._R_out_c0 @ (-res.R.T @ t), t_s)
        self._add_candidates(gray, 1)
        self._kf_live_tracks = len(self._trk_px)
        self._kfdb.add(self.kfs[0], self._pyr[0])
        self._kfdb.add(self.kfs[1], gray)
        events.append("initialized")
        log.info("map %d initialized at t=%.3f s (%s, ratio %.2f, %d points, parallax %.2f deg)", self.map_id, t_s,
                 res.model, res.score_ratio, n, res.median_parallax_deg)
        if c.ba_window_keyframes >= 2:
            self._run_ba()
        self._backfill = self._localize_init_frames(uid_of_pid, t_s)

    def _localize_init_frames(self, uid_of_pid, t_init_s):
        """Poses of the frames the initialization waited through (the reference frame, keyframe 0,
        and those between it and the initialization frame), in the new map: each is PnP of its KLT
        positions of the initial map points, seeded by the pose interpolated in time between the
        two initialization keyframes. They are reported once, on the initialization frame
        (``VOEstimate.backfill``), because they exist only once the map does; the causal outputs of
        those frames stay "not tracking". Returns [(t_s, position, R_out_cam)]."""
        c = self.cfg
        kf0, kf1 = self.kfs[0], self.kfs[1]
        out = [(kf0.t_s, self._R_out_c0 @ kf0.center, self._R_out_c0 @ kf0.R_cw.T)]
        pid_of_uid = dict(zip(uid_of_pid.tolist(), range(len(uid_of_pid))))
        r1 = rotvec(kf1.R_cw @ kf0.R_cw.T)
        for t_s, uid, px in self._ref["hist"]:
            if t_s >= t_init_s:
                continue
            sel = np.array([j for j, u in enumerate(uid.tolist()) if u in pid_of_uid], int)
            if len(sel) < c.min_tracked_points:
                continue
            pid = np.array([pid_of_uid[u] for u in uid[sel].tolist()], int)
            a = (t_s - kf0.t_s) / max(kf1.t_s - kf0.t_s, 1e-9)
            R0 = rodrigues(a * r1) @ kf0.R_cw
            C0 = (1 - a) * kf0.center + a * kf1.center
            R, t, inl = solve_pnp(self.K, self.map_X[pid], px[sel], R0, -R0 @ C0, c.pnp_reproj_px,
                                  c.min_tracked_points)
            if inl.sum() >= max(c.min_tracked_points, 0.5 * len(sel)):
                out.append((t_s, self._R_out_c0 @ (-R.T @ t), self._R_out_c0 @ R.T))
        return out

    # ------------------------------------------------------------------ tracking
    def _predict_pose(self):
        R1, t1 = self._pose
        if self._pose_prev is None:
            return R1, t1
        R0, t0 = self._pose_prev
        # delta maps camera(k-1) -> camera(k); apply it once more
        Rd = R1 @ R0.T
        td = t1 - Rd @ t0
        return Rd @ R1, Rd @ t1 + td

    def _relative_rotation(self, R_wb_a, R_wb_b):
        """Camera rotation ``R_ba`` (``X_b = R_ba X_a``) between two attitudes (body-to-world)."""
        return self.R_body_cam.T @ R_wb_b.T @ R_wb_a @ self.R_body_cam

    def _rotate_px(self, R_ba, px, shape):
        """Where pixels of image a appear in image b after a pure rotation ``R_ba`` (infinite homography)."""
        H = self.K @ R_ba @ np.linalg.inv(self.K)
        h = np.hstack([px, np.ones((len(px), 1))]) @ H.T
        with np.errstate(divide="ignore", invalid="ignore"):
            out = h[:, :2] / h[:, 2:3]
        out = np.where(np.isfinite(out) & (h[:, 2:3] > 0), out, px)
        return np.minimum(np.maximum(out, 0.0), [shape[1] - 1, shape[0] - 1]).astype(np.float32)

    def _klt_step(self, pyr, shape, guess, extra_levels: int = 0):
        c = self.cfg
        win = c.klt_window_px if extra_levels == 0 else int(1.5 * c.klt_window_px) | 1
        px, ok = track_klt(self._prev_pyr, pyr, self._trk_px, guess, win, c.klt_levels + extra_levels, shape,
                           c.klt_fb_max_px)
        if c.anchor_refine and ok.any():
            for k in np.unique(self._trk_kf[ok]):
                a_pyr = self._pyr.get(int(k))
                if a_pyr is None:
                    continue
                sel = np.flatnonzero(ok & (self._trk_kf == k))
                ref, okr = track_klt(a_pyr, pyr, self._trk_anchor[sel], px[sel], c.klt_window_px, 1, shape)
                close = okr & (np.linalg.norm(ref - px[sel], axis=1) < 2.0)
                px[sel[close]] = ref[close]
        self._keep_tracks(ok, px)
        return ok

    def _keep_tracks(self, ok, px=None):
        if px is not None:
            self._trk_px = px
        self._trk_px = self._trk_px[ok]
        self._trk_pid = self._trk_pid[ok]
        self._trk_kf = self._trk_kf[ok]
        self._trk_anchor = self._trk_anchor[ok]

    def _reproj_err(self, R, t, X, px):
        return reprojection_errors(self.K, R, t, X, px)

    def _predict_guess(self, R_pred, t_pred, shape):
        """KLT seeds: map points projected with the predicted pose; candidates moved by the
        predicted rotation (infinite homography) plus the median residual shift of the map points."""
        is_map = self._trk_pid >= 0
        guess = self._rotate_px(R_pred @ self._pose[0].T, self._trk_px, shape)
        if is_map.any():
            Xc = self.map_X[self._trk_pid[is_map]] @ R_pred.T + t_pred
            front = Xc[:, 2] > 1e-6
            uv = np.column_stack([self.K[0, 0] * Xc[:, 0] / np.maximum(Xc[:, 2], 1e-6) + self.K[0, 2],
                                  self.K[1, 1] * Xc[:, 1] / np.maximum(Xc[:, 2], 1e-6) + self.K[1, 2]])
            g = guess[is_map]
            shift = np.median(uv[front] - g[front], axis=0) if front.any() else np.zeros(2)
            g[front] = uv[front]
            guess[is_map] = g
            guess[~is_map] += shift
        return np.minimum(np.maximum(guess, 0.0), [shape[1] - 1, shape[0] - 1]).astype(np.float32)

    def _track(self, gray, pyr, t_s, events, R_att=None):
        c = self.cfg
        R_pred, t_pred = self._predict_pose()
        R_a = None
        if R_att is not None and self._ref is not None and self._ref.get("R_att") is not None:
            R_a = self._relative_rotation(self._ref["R_att"], R_att)
        if R_att is not None and self._prev_R_att is not None:
            # rotation-compensated prediction: the attitude change since the previous frame (a gyro
            # increment) applied to the previous pose, the constant-velocity model only moves the
            # camera centre. Increments, not the absolute attitude: the map's frame drifts slowly
            # against the world, and an absolute rotation would put the prediction off by that drift.
            # Blended with the constant-velocity rotation by their recent accuracy (vo.prediction):
            # a noisy attitude's increments are worse than constant velocity on smooth motion.
            R_inc = self._relative_rotation(self._prev_R_att, R_att)
            R_cv, R_att_pred, C_pred = R_pred, R_inc @ self._pose[0], -R_pred.T @ t_pred
            R_pred = self._rot_pred.predict(R_cv, R_att_pred)
            t_pred = -R_pred @ C_pred
        else:
            R_cv = R_att_pred = None
        guess = self._predict_guess(R_pred, t_pred, gray.shape)
        saved = (self._trk_px, self._trk_pid, self._trk_kf, self._trk_anchor)
        self._klt_step(pyr, gray.shape, guess)
        is_map = self._trk_pid >= 0
        if is_map.sum() < c.min_tracked_points and c.klt_rescue_levels > 0:
            n_first = int(is_map.sum())
            self._trk_px, self._trk_pid, self._trk_kf, self._trk_anchor = saved
            self._klt_step(pyr, gray.shape, guess, extra_levels=c.klt_rescue_levels)
            is_map = self._trk_pid >= 0
            log.debug("frame %d: KLT retried with %d extra levels: %d -> %d map points", self.frame_index,
                      c.klt_rescue_levels, n_first, is_map.sum())
        if is_map.sum() < 2 * c.min_tracked_points and c.reacquire_keyframes > 0:
            n_re = self._add_reacquired(gray, R_pred, t_pred, gate_px=None)
            is_map = self._trk_pid >= 0
            log.debug("frame %d: %d map points re-acquired at the predicted pose", self.frame_index, n_re)
        if is_map.sum() < c.min_tracked_points:
            return self._lose(gray, pyr, t_s, events, "too few tracked map points (%d)" % is_map.sum())
        X, px = self._rolling_shutter(self.map_X[self._trk_pid[is_map]], self._trk_px[is_map])
        R, t, inl = solve_pnp(self.K, X, px, R_pred, t_pred, c.pnp_reproj_px, c.min_tracked_points)
        if inl.sum() < c.min_tracked_points:
            return self._lose(gray, pyr, t_s, events, "too few PnP inliers (%d)" % inl.sum())
        if R_att_pred is not None:
            self._rot_pred.score(R, R_cv, R_att_pred)
        if R_a is not None:
            R, t, inl = fuse_attitude(self.K, X, px, R, t, inl, R_a, self._att, c.pnp_reproj_px)
            if c.attitude_align_frames > 0 and not self._att.is_exact():
                self._align.observe(R, R_a)   # the map frame's offset against the attitudes
        err = self._reproj_err(R, t, X[inl], px[inl])
        rms = float(np.sqrt(np.mean(err ** 2)))
        keep = np.ones(len(self._trk_px), bool)
        keep[np.flatnonzero(is_map)[~inl]] = False
        self._keep_tracks(keep)
        self._pose_prev = self._pose
        self._pose = (R, t)
        self._n_inliers = int(inl.sum())
        self._promote_candidates(R, t)
        if self._need_keyframe(R, t):
            self._insert_keyframe(gray, pyr, t_s, R, t)
            events.append("keyframe")
            if R_a is not None and c.attitude_align_frames > 0 and not self._att.is_exact():
                self._align_map()
        self._vel_update(self._R_out_c0 @ (-self._pose[0].T @ self._pose[1]), t_s)
        return rms

    def _align_map(self):
        """Turn the map, its keyframes and the current poses as a rigid body about the current camera
        centre onto the attitudes' frame, once per map (:class:`vo.attitude.FrameAlignment`): no
        reprojection error changes, the reported position stays where it is."""
        G = self._align.correction()
        if G is None:
            return
        R, t = self._pose
        C = -R.T @ t
        g = C - G @ C

        def move(pose):
            if pose is None:
                return None
            R2 = pose[0] @ G.T
            return R2, pose[1] - R2 @ g

        self.map_X = self.map_X @ G.T + g
        for kf in self.kfs:
            kf.R_cw, kf.t_cw = move((kf.R_cw, kf.t_cw))
        self._pose, self._pose_prev = move(self._pose), move(self._pose_prev)
        self._att.rotate_map(G)
        self._align.applied()

    def _vel_reset(self):
        self._vel.reset()
        self._pos_hist = []

    def _vel_update(self, C_out, t_s):
        """One tracked camera centre (output frame, VO units) into the velocity filter and the history."""
        self._vel.update(C_out, t_s)
        self._pos_hist.append((float(t_s), np.asarray(C_out, float).copy()))
        if len(self._pos_hist) > _MAX_POSITION_HISTORY:
            del self._pos_hist[:len(self._pos_hist) - _MAX_POSITION_HISTORY]

    def _rs_velocity_out(self):
        """The camera velocity of the rolling-shutter translation term, output frame (None: no term):
        the filter's (``rs_velocity_window_s`` 0) or the least-squares slope of the positions of the last
        ``rs_velocity_window_s`` seconds (:func:`vo.rolling_shutter.window_velocity`)."""
        w = self.cfg.rs_velocity_window_s
        if w <= 0:
            return self._vel.x[:, 1].copy() if self._vel.initialized else None
        if len(self._pos_hist) < 2:
            return None
        recent = [h for h in self._pos_hist if h[0] >= self._pos_hist[-1][0] - w - 1e-9]
        return window_velocity([h[0] for h in recent], np.array([h[1] for h in recent]), w)

    def _rolling_shutter(self, X, px):
        """Map points and pixels of this frame as a global-shutter camera at the stamp would see them
        (``camera.readout_s > 0``: the gyro's rotation and the camera's velocity during the readout)."""
        ro = self.camera.readout_s
        if ro <= 0:
            return X, px
        w_c = None if self._body_rate is None else self.R_body_cam.T @ self._body_rate
        v_out = self._rs_velocity_out()
        v_map = None if v_out is None else self._R_out_c0.T @ v_out
        px_c, X_c = rs_compensate(self.K, px, X, height_px=self.camera.height_px, readout_s=ro, omega_c=w_c,
                                  v_map=v_map)
        return X_c, px_c.astype(np.float32)

    def _lose(self, gray, pyr, t_s, events, why):
        """Declare the loss, then try to relocalize on this very frame (the map is kept)."""
        log.info("tracking lost at frame %d (t=%.3f s): %s", self.frame_index, t_s, why)
        events.append("lost")
        self.state = TrackingState.LOST
        self._lost_since_s = t_s
        self._pose = None
        self._att.break_sequence()
        if not self._may_relocalize(t_s):
            return float("nan")
        return self._relocalize(gray, pyr, t_s, events)

    # ------------------------------------------------------------------ relocalization
    def _may_relocalize(self, t_s) -> bool:
        c = self.cfg
        if c.reloc_timeout_s <= 0 or not self.kfs or self._lost_since_s is None:
            return False
        return (not c.lost_reinit) or (t_s - self._lost_since_s) <= c.reloc_timeout_s

    def _relocalize(self, gray, pyr, t_s, events) -> float:
        """Find the pose in the existing map (:mod:`vo.relocalize`); on success resume tracking there:
        the inlier features become the tracks of a new keyframe at this frame. Returns the RMS
        reprojection error of the inliers (pixels; NaN while still lost)."""
        c = self.cfg
        res = self._kfdb.relocalize(gray, self.map_X, self.K, reproj_px=c.reloc_reproj_px,
                                    min_inliers=c.reloc_min_inliers)
        if res is None:
            return float("nan")
        R, t = res.R_cw, res.t_cw
        px = res.px.astype(np.float32)
        n = len(res.point_ids)
        kf_id = self.kfs[-1].kf_id + 1
        self._trk_px, self._trk_anchor = px.copy(), px.copy()
        self._trk_pid = res.point_ids.astype(int).copy()
        self._trk_kf = np.full(n, kf_id)
        self._pose, self._pose_prev, self._n_inliers = (R, t), None, n
        self._pyr = {kf_id: pyr}
        if c.reacquire_keyframes > 0:
            # more than the relocalization's own inliers, or the next frame is lost again at once
            n += self._add_reacquired(gray, R, t, gate_px=c.reloc_reproj_px)
            px, self._n_inliers = self._trk_px.copy(), n
        rms = float(np.sqrt(np.mean(self._reproj_err(R, t, self.map_X[self._trk_pid], px) ** 2)))
        depths = (self.map_X[self._trk_pid] @ R.T + t)[:, 2]
        self._median_depth = float(np.median(depths))
        kf = _Keyframe(kf_id, t_s, R.copy(), t.copy(), self._trk_pid.copy(), px.copy(), n)
        self.kfs.append(kf)
        self._add_candidates(gray, kf_id)
        self._kf_live_tracks = len(self._trk_px)
        self._kfdb.add(kf, gray)
        self.state = TrackingState.TRACKING
        lost_s = t_s - self._lost_since_s
        self._lost_since_s = None
        C = self._R_out_c0 @ (-R.T @ t)
        self._vel_reset()
        self._vel_update(C, t_s)
        self._att.reset()
        events.append("relocalized")
        log.info("relocalized in map %d at t=%.3f s after %.3f s lost (%d inliers, keyframe %d matched)", self.map_id,
                 t_s, lost_s, n, res.kf_id)
        return rms

    # ------------------------------------------------------------------ mapping
    def _promote_candidates(self, R, t):
        c = self.cfg
        cand = np.flatnonzero(self._trk_pid < 0)
        if len(cand) == 0:
            return
        Kinv = np.linalg.inv(self.K)
        kf_by_id = {kf.kf_id: kf for kf in self.kfs}
        new_X, new_idx = [], []
        for k in np.unique(self._trk_kf[cand]):
            kf = kf_by_id.get(int(k))
            if kf is None:
                continue
            sel = cand[self._trk_kf[cand] == k]
            n1 = np.hstack([self._trk_anchor[sel], np.ones((len(sel), 1))]) @ Kinv.T
            n2 = np.hstack([self._trk_px[sel], np.ones((len(sel), 1))]) @ Kinv.T
            d1 = n1 @ kf.R_cw  # world-frame ray directions (rows): R_cw^T n
            d2 = n2 @ R
            cosang = np.sum(d1 * d2, 1) / (np.linalg.norm(d1, axis=1) * np.linalg.norm(d2, axis=1))
            par = np.degrees(np.arccos(np.clip(cosang, -1, 1)))
            go = par > c.tri_min_parallax_deg
            if not go.any():
                continue
            sel, n1, n2 = sel[go], n1[go], n2[go]
            P1 = np.hstack([kf.R_cw, kf.t_cw.reshape(3, 1)])
            P2 = np.hstack([R, t.reshape(3, 1)])
            Xh = cv2.triangulatePoints(P1, P2, n1[:, :2].T, n2[:, :2].T)
            Xw = (Xh[:3] / Xh[3]).T
            e1 = self._reproj_err(kf.R_cw, kf.t_cw, Xw, self._trk_anchor[sel])
            e2 = self._reproj_err(R, t, Xw, self._trk_px[sel])
            good = (e1 < c.pnp_reproj_px) & (e2 < c.pnp_reproj_px) & np.all(np.isfinite(Xw), 1)
            new_X.append(Xw[good])
            new_idx.append(sel[good])
            # register the anchor observation with the keyframe for BA
            if good.any():
                base = len(self.map_X) + sum(len(x) for x in new_X[:-1])
                ids = base + np.arange(good.sum())
                kf.obs_pid = np.concatenate([kf.obs_pid, ids])
                kf.obs_px = np.vstack([kf.obs_px, self._trk_anchor[sel[good]]])
        if new_X:
            Xall = np.vstack(new_X)
            idx = np.concatenate(new_idx)
            self._trk_pid[idx] = len(self.map_X) + np.arange(len(idx))
            self.map_X = np.vstack([self.map_X, Xall])

    def _need_keyframe(self, R, t) -> bool:
        c = self.cfg
        last = self.kfs[-1]
        if self._n_inliers < c.kf_min_tracked_ratio * last.n_inliers:
            return True
        if len(self._trk_px) < c.kf_min_live_tracks_ratio * self._kf_live_tracks:
            return True
        cos_turn = (np.trace(R @ last.R_cw.T) - 1) / 2
        if cos_turn < np.cos(np.radians(c.kf_max_rotation_deg)):
            return True
        C = -R.T @ t
        window = self.kfs[-max(c.ba_window_keyframes, 2):]
        dmin = min(np.linalg.norm(C - kf.center) for kf in window)
        return dmin > c.kf_baseline_ratio * self._median_depth

    def _insert_keyframe(self, gray, pyr, t_s, R, t):
        is_map = self._trk_pid >= 0
        kf_id = self.kfs[-1].kf_id + 1
        self.kfs.append(_Keyframe(kf_id, t_s, R.copy(), t.copy(), self._trk_pid[is_map].copy(),
                                  self._trk_px[is_map].copy(), self._n_inliers))
        self._pyr[kf_id] = pyr
        self._kfdb.add(self.kfs[-1], gray)
        self._add_candidates(gray, kf_id)
        self._kf_live_tracks = len(self._trk_px)
        live = set(np.unique(self._trk_kf).tolist())
        for k in list(self._pyr):
            if k not in live:
                del self._pyr[k]
        if self.cfg.ba_window_keyframes >= 2:
            self._run_ba()
        depths = (self.map_X[self._trk_pid[self._trk_pid >= 0]] @ self._pose[0].T + self._pose[1])[:, 2]
        if len(depths):
            self._median_depth = float(np.median(depths))

    def _add_reacquired(self, gray, R, t, gate_px=None) -> int:
        """Append map points of the recent keyframes that are not tracked now, found in ``gray`` by KLT
        from their keyframe near their projection by ``(R, t)`` (:mod:`vo.reacquire`); with
        ``gate_px``, only those within that reprojection error. Returns the count added."""
        c = self.cfg
        entries = self._kfdb.recent(c.reacquire_keyframes)
        if not entries:
            return 0
        pid, px, kf_id, anchor = reacquire(entries, self.map_X, self._trk_pid[self._trk_pid >= 0], R, t, self.K, gray,
                                           klt_window_px=c.klt_window_px, klt_levels=c.klt_levels)
        if gate_px is not None and len(pid):
            good = self._reproj_err(R, t, self.map_X[pid], px) < gate_px
            pid, px, kf_id, anchor = pid[good], px[good], kf_id[good], anchor[good]
        if not len(pid):
            return 0
        images = {int(e.kf.kf_id): e.gray for e in entries}
        for k in np.unique(kf_id):
            self._pyr.setdefault(int(k), images[int(k)])
        self._trk_px = np.vstack([self._trk_px, px])
        self._trk_anchor = np.vstack([self._trk_anchor, anchor])
        self._trk_pid = np.concatenate([self._trk_pid, pid])
        self._trk_kf = np.concatenate([self._trk_kf, kf_id])
        return int(len(pid))

    def _add_candidates(self, gray, kf_id):
        c = self.cfg
        need = c.max_features - len(self._trk_px)
        if need < 0.1 * c.max_features:
            return
        px = detect_corners(gray, need, c.corner_quality, c.min_corner_distance_px, self._trk_px,
                            subpixel=c.corner_subpixel)
        if len(px) == 0:
            return
        self._trk_px = np.vstack([self._trk_px, px])
        self._trk_anchor = np.vstack([self._trk_anchor, px])
        self._trk_pid = np.concatenate([self._trk_pid, np.full(len(px), -1)])
        self._trk_kf = np.concatenate([self._trk_kf, np.full(len(px), kf_id)])

    def _run_ba(self):
        c = self.cfg
        win = list(range(max(0, len(self.kfs) - c.ba_window_keyframes), len(self.kfs)))
        pids = np.unique(np.concatenate([self.kfs[i].obs_pid for i in win]))
        if len(pids) < 10:
            return
        in_pts = np.zeros(len(self.map_X), bool)
        in_pts[pids] = True
        older = [i for i in range(win[0])]
        shared = sorted(((int(in_pts[self.kfs[i].obs_pid].sum()), i) for i in older), reverse=True)
        fixed_old = [i for n, i in shared[:2] if n >= 10]
        if fixed_old:
            pose_idx = fixed_old + win
            fixed = [True] * len(fixed_old) + [False] * len(win)
        else:
            pose_idx = win
            fixed = [j < 2 for j in range(len(win))]
        if all(fixed):
            return
        remap = -np.ones(len(self.map_X), int)
        remap[pids] = np.arange(len(pids))
        op, opt, opx = [], [], []
        for j, i in enumerate(pose_idx):
            kf = self.kfs[i]
            m = in_pts[kf.obs_pid]
            op.append(np.full(m.sum(), j))
            opt.append(remap[kf.obs_pid[m]])
            opx.append(kf.obs_px[m])
        poses = [(self.kfs[i].R_cw, self.kfs[i].t_cw) for i in pose_idx]
        focal = {}
        if c.ba_focal_sigma > 0:
            focal = dict(focal_sigma=c.ba_focal_sigma, focal_prior=float(np.log(self.camera.fx_px / self.K[0, 0])))
        out = bundle_adjust(poses, fixed, self.map_X[pids], np.concatenate(op), np.concatenate(opt),
                            np.vstack(opx).astype(float), self.K, max_nfev=c.ba_max_nfev, loss=c.ba_loss, **focal)
        new_poses, X, rms = out[:3]
        if focal:
            K = self.K.copy()
            K[0, 0] *= np.exp(out[3])
            K[1, 1] *= np.exp(out[3])
            self.K = K
            log.debug("BA focal scale %.4f of the calibration", K[0, 0] / self.camera.fx_px)
        for (R, t), i, f in zip(new_poses, pose_idx, fixed):
            if not f:
                self.kfs[i].R_cw, self.kfs[i].t_cw = R, t
        self.map_X[pids] = X
        last = self.kfs[-1]
        self._pose = (last.R_cw.copy(), last.t_cw.copy())

    # ------------------------------------------------------------------ output
    def _estimate(self, t_s, events, rms) -> VOEstimate:
        ok = self.state == TrackingState.TRACKING and self._pose is not None
        common = dict(t_s=float(t_s), state=self.state, map_id=self.map_id, n_features=len(self._trk_px),
                      n_map_points=len(self.map_X), n_keyframes=len(self.kfs), events=events,
                      init_baseline_units=self._init_baseline)
        if not ok:
            return VOEstimate(ok=False, position=NAN3.copy(), velocity=NAN3.copy(), R_out_cam=np.full((3, 3), np.nan),
                              quaternion=np.full(4, np.nan), n_tracked=0, **common)
        R, t = self._pose
        R_oc = self._R_out_c0 @ R.T
        pos = self._R_out_c0 @ (-R.T @ t)
        vel = self._vel.x[:, 1].copy()
        return VOEstimate(ok=True, position=pos, velocity=vel, R_out_cam=R_oc, quaternion=rot_to_quat(R_oc),
                          n_tracked=int(getattr(self, "_n_inliers", 0)), reprojection_rms_px=rms, **common)
