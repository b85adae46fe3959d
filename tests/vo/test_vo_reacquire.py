"""Re-acquisition of untracked map points from a keyframe (vo.reacquire)."""
from types import SimpleNamespace

import cv2
import numpy as np

from vo.reacquire import reacquire

K = np.array([[300.0, 0, 160], [0, 300.0, 120], [0, 0, 1]])


def _scene(seed=0):
    """A textured fronto-parallel plane at 2 m seen from the origin, and 60 corners on it as map points."""
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur((rng.random((240, 320)) * 255).astype(np.uint8), (0, 0), 1.5)
    img = cv2.normalize(img, None, 0, 255, cv2.NORM_MINMAX)
    px = cv2.goodFeaturesToTrack(img, 60, 0.01, 12, blockSize=5).reshape(-1, 2)
    X = np.column_stack([(px - K[:2, 2]) / K[0, 0] * 2.0, np.full(len(px), 2.0)])
    return img, px.astype(np.float32), X


def test_points_are_found_where_the_pose_puts_them():
    img, px, X = _scene()
    kf = SimpleNamespace(kf_id=3, obs_pid=np.arange(len(X)), obs_px=px)
    t = np.array([0.02, -0.01, 0.0])                             # X_c = X_w + t: the image moves 3 px right, 1.5 px up
    cur = cv2.warpAffine(img, np.float32([[1, 0, 3.0], [0, 1, -1.5]]), (320, 240), borderMode=cv2.BORDER_REFLECT)
    tracked = np.arange(10)                                    # these are tracked already: not returned
    R_guess, t_guess = np.eye(3), t + [0.004, 0.0, 0.0]           # a prediction 0.6 px off
    pid, found, kf_id, anchor = reacquire([SimpleNamespace(kf=kf, gray=img)], X, tracked, R_guess, t_guess, K, cur,
                                          klt_window_px=21, klt_levels=3)
    assert not np.isin(pid, tracked).any() and len(pid) >= 0.8 * (len(X) - 10)
    truth = px[pid] + [3.0, -1.5]
    assert np.median(np.linalg.norm(found - truth, axis=1)) < 0.1
    assert (kf_id == 3).all() and np.allclose(anchor, px[pid])


def test_points_behind_or_outside_are_not_searched():
    img, px, X = _scene(1)
    kf = SimpleNamespace(kf_id=0, obs_pid=np.arange(len(X)), obs_px=px)
    R_away = cv2.Rodrigues(np.array([0.0, np.pi, 0.0]))[0]        # looking away from the plane
    pid, *_ = reacquire([SimpleNamespace(kf=kf, gray=img)], X, np.zeros(0, int), R_away, np.zeros(3), K, img,
                        klt_window_px=21, klt_levels=3)
    assert len(pid) == 0
