"""Re-acquisition of map points that are no longer tracked: project them with a pose, track them by
KLT from a keyframe that observed them (ORB-SLAM's "track the local map", with KLT in place of
descriptor search).

Frame-to-frame tracking only ever loses tracks: a point that leaves the view, is occluded for a
frame or fails one KLT step is gone, although the map still has it and recent keyframes saw it. On
a car's turn, a hand-held whip or right after a relocalization (which resumes from its PnP inliers
only) the tracked map points thin out until tracking is lost and a new map -- a new scale -- starts,
while the map would have had enough points to go on.

:func:`reacquire` takes the map points observed in the most recent keyframes that are not tracked
now, projects them with a pose (the prediction, or a relocalized pose), keeps those in front of the
camera and inside the image, and refines each projection by pyramidal KLT from the keyframe image
where it was observed (forward-backward checked). The caller appends them as tracks anchored in that
keyframe and solves the pose with them; PnP's inlier gate removes wrong ones.
"""
from __future__ import annotations

import numpy as np

from vo.frontend import track_klt


def reacquire(entries, map_X: np.ndarray, tracked_pid: np.ndarray, R: np.ndarray, t: np.ndarray, K: np.ndarray,
              gray: np.ndarray, *, klt_window_px: int, klt_levels: int, border_px: int = 8,
              fb_max_px: float = 1.0):
    """Map points of ``entries`` (newest first; each has ``kf`` with ``kf_id``, ``obs_pid``, ``obs_px`` and
    the keyframe image ``gray``) not in ``tracked_pid``, found in ``gray`` near their projection by
    ``(R, t)`` (``X_c = R X_w + t``).

    Returns:
        (pid (M,), px (M, 2) float32 in ``gray``, kf_id (M,), anchor_px (M, 2) float32 in the keyframe
        image): one observation per point, from the newest keyframe that has it.
    """
    h, w = gray.shape
    taken = np.zeros(len(map_X), bool)
    taken[np.asarray(tracked_pid, int)] = True
    out_pid, out_px, out_kf, out_anchor = [], [], [], []
    for e in entries:
        pid = np.asarray(e.kf.obs_pid, int)
        obs = np.asarray(e.kf.obs_px, np.float32)
        keep = (pid < len(map_X))
        pid, obs = pid[keep], obs[keep]
        new = ~taken[pid]
        pid, obs = pid[new], obs[new]
        if len(pid) == 0:
            continue
        Xc = map_X[pid] @ R.T + t
        front = Xc[:, 2] > 1e-6
        uv = np.full((len(pid), 2), -1.0)
        uv[front] = (Xc[front, :2] / Xc[front, 2:3]) * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
        inside = front & (uv[:, 0] >= border_px) & (uv[:, 0] < w - border_px) & (uv[:, 1] >= border_px) \
            & (uv[:, 1] < h - border_px)
        if not inside.any():
            continue
        pid, obs, uv = pid[inside], obs[inside], uv[inside].astype(np.float32)
        px, ok = track_klt(e.gray, gray, obs, uv, klt_window_px, klt_levels, gray.shape, fb_max_px=fb_max_px)
        taken[pid] = True        # tried once, from the newest keyframe that has it
        if ok.any():
            out_pid.append(pid[ok])
            out_px.append(px[ok])
            out_kf.append(np.full(int(ok.sum()), int(e.kf.kf_id)))
            out_anchor.append(obs[ok])
    if not out_pid:
        return np.zeros(0, int), np.zeros((0, 2), np.float32), np.zeros(0, int), np.zeros((0, 2), np.float32)
    return (np.concatenate(out_pid), np.vstack(out_px).astype(np.float32), np.concatenate(out_kf),
            np.vstack(out_anchor).astype(np.float32))
