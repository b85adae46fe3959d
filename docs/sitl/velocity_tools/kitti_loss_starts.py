"""KITTI 07 (100 frames, no attitude) from start frames 0-11: the frames where tracking is lost, corners on the pixel grid
(corner_subpixel "none") against dithered ("dither"); then the same dither with three other R2 index origins.
python docs/sitl/velocity_tools/kitti_loss_starts.py (docs/sitl/velocity_mode.md, KLT phase section)."""
import sys
sys.path[:0]=['tests/vo','src','.']
import numpy as np, cv2
from test_vo_real_tracking import _load
from vo.odometry import MonocularVO
from vo.config import VOConfig
cv2.setNumThreads(1)
images, t, cam, gp, _ = _load('kitti_07')
for mode in ('none','dither'):
    res=[]
    for start in range(12):
        vo = MonocularVO(cam, VOConfig(corner_subpixel=mode)); lost=[]
        for i,(img,ti) in enumerate(zip(images[start:],t[start:])):
            e=vo.process(img, float(ti))
            if 'lost' in e.events: lost.append(i+start)
        res.append((start, lost[:2]))
    print(mode, 'starts with a loss: %d/12' % sum(1 for _,l in res if l), res)
import vo.frontend as F, vo.odometry as O
orig = F.detect_corners
for shift in (3, 11, 101):
    def dc(*a, subpixel='dither', **k):
        p = orig(*a, subpixel='none', **k)
        kk = np.arange(1 + shift, len(p) + 1 + shift)[:, None]
        return (p + (kk * F._R2) % 1.0 - 0.5).astype(np.float32)
    O.detect_corners = dc
    res = []
    for start in range(12):
        vo = MonocularVO(cam, VOConfig()); lost = []
        for i, (img, ti) in enumerate(zip(images[start:], t[start:])):
            if 'lost' in vo.process(img, float(ti)).events: lost.append(i + start)
        res.append((start, lost[:1]))
    print('dither, R2 index origin +%d: starts with a loss %d/12' % (shift, sum(1 for _, l in res if l)), res, flush=True)
