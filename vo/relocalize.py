"""Relocalization into the existing map after a tracking loss: keyframe database, ORB, KLT, PnP-RANSAC.

A new map is a new scale (and, in flight, the end of the mission), so after a loss the VO first
tries to find the current camera pose *in the map it already has*:

1. :class:`KeyframeDatabase` keeps the images and map-point observations of the most recent
   keyframes. Nothing is computed while tracking is good (the hot path stores one reference per
   keyframe); ORB features of a keyframe image are computed on the first relocalization attempt
   that needs them and cached.
2. :meth:`KeyframeDatabase.relocalize` detects ORB features (Rublee et al., ICCV 2011:
   rotation-invariant, 8-level pyramid) in the current image and matches them to each stored
   keyframe (Hamming distance, Lowe ratio test). ORB keypoints (FAST maxima) and the tracker's
   Shi-Tomasi corners are different points, and a descriptor computed at a Shi-Tomasi corner
   matches poorly, so the ORB matches are used only for a coarse image-to-image alignment
   (a RANSAC homography, exact for a distant scene or a pure rotation, approximate otherwise).
3. The keyframe's map-point observations are moved by that homography and refined by pyramidal
   KLT from the keyframe image into the current image (forward-backward checked), which restores
   the tracker's sub-pixel accuracy on the very corners the map points were triangulated from.
4. PnP-RANSAC against those map points gives the pose; it is accepted with at least
   ``min_inliers`` inliers and refined (Levenberg-Marquardt) on them.

The caller (:class:`vo.odometry.MonocularVO`) resumes tracking from the inliers and inserts a
keyframe there; only if relocalization keeps failing for ``VOConfig.reloc_timeout_s`` does it
start a new map. All images are the undistorted, exposure-normalized ones the tracker sees.
"""
from __future__ import annotations

import logging
from collections import OrderedDict
from dataclasses import dataclass

import cv2
import numpy as np

log = logging.getLogger(__name__)

from vo.frontend import track_klt

_ORB_PATCH_PX = 31
_MAX_HAMMING = 64          # of 256 bits: a match worse than this is noise (ORB-SLAM uses 50-100)


@dataclass
class RelocResult:
    """A pose found in the existing map: ``X_c = R_cw X_w + t_cw`` and the inlier 2-D/3-D matches."""

    R_cw: np.ndarray
    t_cw: np.ndarray
    point_ids: np.ndarray      # (M,) map point indices
    px: np.ndarray             # (M, 2) float32 pixels in the current image
    kf_id: int                 # the keyframe that seeded the match
    n_matches: int             # ratio-test matches with that keyframe


@dataclass
class _Entry:
    kf: object                 # has kf_id, obs_pid (M,), obs_px (M, 2): read at relocalization time
    gray: np.ndarray
    orb_px: np.ndarray | None = None
    orb_desc: np.ndarray | None = None


class KeyframeDatabase:
    """Recent keyframes for relocalization (bounded: the oldest is dropped beyond ``capacity``).

    Args:
        capacity: keyframes kept (count).
        n_features: ORB features detected in the image being relocalized (count).
        ratio: Lowe ratio test threshold (best / second-best Hamming distance).
    """

    def __init__(self, capacity: int = 20, n_features: int = 1000, ratio: float = 0.8):
        self.capacity = int(capacity)
        self.ratio = float(ratio)
        self._orb = cv2.ORB_create(nfeatures=int(n_features), scaleFactor=1.2, nlevels=8, edgeThreshold=_ORB_PATCH_PX,
                                   patchSize=_ORB_PATCH_PX, fastThreshold=10)
        self._bf = cv2.BFMatcher(cv2.NORM_HAMMING)
        self._kfs: OrderedDict[int, _Entry] = OrderedDict()

    def __len__(self) -> int:
        return len(self._kfs)

    def clear(self):
        self._kfs.clear()

    def add(self, kf, gray: np.ndarray):
        """Register keyframe ``kf`` (attributes ``kf_id``, ``obs_pid``, ``obs_px``) and its image.

        The observations are read only when descriptors are needed, so map points a keyframe
        gains later (candidates triangulated against it) are included.
        """
        self._kfs[int(kf.kf_id)] = _Entry(kf, gray)
        self._kfs.move_to_end(int(kf.kf_id))
        while len(self._kfs) > self.capacity:
            self._kfs.popitem(last=False)

    def recent(self, n: int) -> list:
        """The ``n`` most recent entries, newest first (each has ``kf`` and its image ``gray``)."""
        return list(self._kfs.values())[::-1][:max(int(n), 0)]

    def _orb_features(self, gray):
        kps, desc = self._orb.detectAndCompute(gray, None)
        if desc is None or not kps:
            return np.zeros((0, 2), np.float32), np.zeros((0, 32), np.uint8)
        return np.array([k.pt for k in kps], np.float32), desc

    def _match(self, e: _Entry, desc):
        """(keyframe ORB px, current ORB index) pairs passing the ratio test."""
        if e.orb_desc is None:
            e.orb_px, e.orb_desc = self._orb_features(e.gray)
        if len(e.orb_desc) < 2 or len(desc) < 2:
            return np.zeros((0, 2), np.float32), np.zeros(0, int)
        qi, ti = [], []
        for m in self._bf.knnMatch(e.orb_desc, desc, k=2):
            if len(m) == 2 and m[0].distance < _MAX_HAMMING and m[0].distance < self.ratio * m[1].distance:
                qi.append(m[0].queryIdx)
                ti.append(m[0].trainIdx)
        return e.orb_px[qi], np.array(ti, int)

    def relocalize(self, gray: np.ndarray, map_X: np.ndarray, K: np.ndarray, *, reproj_px: float, min_inliers: int,
                   klt_window_px: int = 21, klt_levels: int = 3, homography_px: float = 0.0,
                   max_candidates: int = 3) -> RelocResult | None:
        """Pose of ``gray`` in the map, or None.

        Args:
            gray: current undistorted, exposure-normalized image.
            map_X: (P, 3) map points (world frame of the map).
            K: intrinsics.
            reproj_px: PnP-RANSAC inlier threshold, pixels.
            min_inliers: inliers required to accept a pose (count).
            klt_window_px, klt_levels: KLT refinement from the keyframe image.
            homography_px: RANSAC threshold of the coarse homography (pixels; 0 = 1 % of the image
                diagonal: the homography only seeds KLT, parallax makes it inexact by design).
            max_candidates: keyframes (most ORB matches first) on which the full chain is tried.
        """
        if not self._kfs or len(map_X) == 0:
            return None
        h, w = gray.shape
        h_px = homography_px if homography_px > 0 else 0.01 * float(np.hypot(h, w))
        kp_px, desc = self._orb_features(gray)
        if len(kp_px) < min_inliers:
            return None
        scored = []
        for kf_id, e in self._kfs.items():
            src, ti = self._match(e, desc)
            if len(ti) >= min_inliers // 2:
                scored.append((len(ti), kf_id, src, kp_px[ti]))
        scored.sort(key=lambda x: -x[0])
        for n_match, kf_id, src, dst in scored[:max_candidates]:
            e = self._kfs[kf_id]
            H, hmask = cv2.findHomography(src, dst, cv2.RANSAC, h_px, maxIters=500, confidence=0.995)
            if H is None or hmask.sum() < min_inliers // 2:
                continue
            pid = np.asarray(e.kf.obs_pid)
            obs = np.asarray(e.kf.obs_px, np.float32)
            keep = pid < len(map_X)
            pid, obs = pid[keep], obs[keep]
            if len(pid) < min_inliers:
                continue
            g = cv2.perspectiveTransform(obs.reshape(-1, 1, 2).astype(np.float64), H).reshape(-1, 2)
            g[:, 0] = np.clip(g[:, 0], 0, w - 1)
            g[:, 1] = np.clip(g[:, 1], 0, h - 1)
            px, ok = track_klt(e.gray, gray, obs, g, klt_window_px, klt_levels, gray.shape, fb_max_px=1.0)
            if ok.sum() < min_inliers:
                log.debug("relocalization vs keyframe %d: %d ORB matches, %d homography inliers, %d KLT tracks", kf_id,
                          n_match, int(hmask.sum()), int(ok.sum()))
                continue
            pid, px = pid[ok], px[ok]
            X = map_X[pid].astype(np.float64)
            okp, rvec, tvec, inl = cv2.solvePnPRansac(X, px.astype(np.float64), K, None, reprojectionError=reproj_px,
                                                      iterationsCount=200, confidence=0.999, flags=cv2.SOLVEPNP_AP3P)
            if not okp or inl is None or len(inl) < min_inliers:
                log.debug("relocalization vs keyframe %d: %d KLT tracks, %s PnP inliers", kf_id, len(pid),
                          0 if inl is None else len(inl))
                continue
            inl = inl.ravel()
            rvec, tvec = cv2.solvePnPRefineLM(X[inl], px[inl].astype(np.float64), K, None, rvec, tvec)
            R, t = cv2.Rodrigues(rvec)[0], tvec.ravel()
            Xc = X @ R.T + t
            with np.errstate(divide="ignore", invalid="ignore"):
                uv = (Xc[:, :2] / Xc[:, 2:3]) * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
            good = (Xc[:, 2] > 0) & (np.linalg.norm(uv - px, axis=1) < reproj_px)
            if good.sum() < min_inliers:
                continue
            log.info("relocalized against keyframe %d: %d ORB matches, %d KLT tracks, %d inliers", kf_id, n_match,
                     len(pid), int(good.sum()))
            return RelocResult(R, t, pid[good], px[good].astype(np.float32), kf_id, n_match)
        return None
