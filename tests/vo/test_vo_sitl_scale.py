"""SITL-like sequence: 320x240 at 100 Hz facing a wall 5.5 m away, 0.3 m sideways sway (the quad
rolls to accelerate), then a growing 3-Hz vertical oscillation; the autopilot attitude is given.
The scale imposed at initialization (``set_scale_lambda``, from the true first baseline) must hold.

Regression for: the start condition measured flow with the roll of the sway in it, so the init was
tried (and accepted) on a pair with a tiny translational baseline (0.21 deg parallax in the
``--vehicle sim`` flight), and the homography split rotation/translation poorly, so the first map's
depth disagreed with its baseline. Now the flow is measured with the attitude rotation removed, an
init needs ``init_min_parallax_px`` (3 px) of translational parallax, and with attitude given the
initializer takes the relative rotation from it and solves only the translation direction.
In ``deploy/fly.py --vehicle sim --sim-scale 2 --sim-scene-distance-m 5.5 --seed 12`` this moved
the 3-axis true scale of the VO from 1.867 to 2.008 (requested 2.0), the vertical one from 1.534
to 1.717, and the SITL estimate error from +5.6 % to +1.6 %.

Asserted here (measured): one map, tracked from 0.5 s on; the init baseline is 3.4 px of
translational parallax (was 2.3 px: init at 0.4 s); the sideways-sway windows hold the scale to
0.3-0.4 %; the whole-run 3-axis scale is within 4 % (measured 0.06 %; 3.5 % with PnP tracking).

The vertical scale during the oscillation (2-s windows, z only) is asserted within 2 %: measured
1.0018-1.0023 of the imposed scale (whole run 1.0020). Before the tracker took the rotation from the
attitude (PnP split the image motion between rotation and translation over the distant plane) it
read 1.077-1.087 here.
"""
import numpy as np

from vo.camera import PinholeCamera
from vo.config import R_BODY_CAM_FORWARD, VOConfig
from vo.geometry import euler_zyx
from vo.odometry import MonocularVO
from vo.render import Renderer, wall_scene

LAM = 2.0
WALL_M = 5.5
SWAY_S = 3.0


def _trajectory(duration_s=20.0, rate_hz=100.0, f_hz=3.0, sway_m=0.3, sway_s=SWAY_S):
    t = np.arange(int(duration_s * rate_hz)) / rate_hz
    C = np.zeros((len(t), 3))
    C[:, 2] = 1.0
    s = np.clip(t / sway_s, 0, 1)
    C[:, 1] = sway_m * 0.5 * (1 - np.cos(2 * np.pi * s))
    acc_y = sway_m * 0.5 * (2 * np.pi / sway_s) ** 2 * np.cos(2 * np.pi * s) * (t < sway_s)
    roll = -np.arctan2(acc_y, 9.81)                         # the quad banks to accelerate sideways
    tt = np.clip(t - sway_s, 0, None)
    amp = np.where(t > sway_s, 0.01 + 0.04 * tt / (duration_s - sway_s), 0.0)
    C[:, 2] += amp * np.sin(2 * np.pi * f_hz * tt)
    return t, C, roll


def _scale(C, P):
    Cm, Pm = C - C.mean(0), P - P.mean(0)
    return float(np.sum(Cm * Cm) / np.sum(Pm * Cm))  # errors in the VO only: regress VO on truth


def test_scale_holds_through_sway_and_vertical_oscillation():
    cam = PinholeCamera.default(320, 240, 65.0)
    r = Renderer(cam, wall_scene(WALL_M, seed=0), seed=13, noise_sigma=2.0)
    t, C, roll = _trajectory()
    cfg = VOConfig()
    vo = MonocularVO(cam, cfg)
    P = np.full_like(C, np.nan)
    ok = np.zeros(len(t), bool)
    maps = set()
    baseline_px = None
    for i in range(len(t)):
        R_wb = euler_zyx(roll[i], 0.0, 0.0)
        e = vo.process(r.render(R_wb @ R_BODY_CAM_FORWARD, C[i], frame_index=i), t[i], attitude=R_wb)
        if "initialized" in e.events:
            i0 = int(np.argmin(np.abs(t - vo.kfs[0].t_s)))
            b = float(np.linalg.norm(C[i] - C[i0]))
            baseline_px = b / WALL_M * cam.fx_px
            vo.set_scale_lambda(b, LAM)
            e = vo._estimate(t[i], e.events, e.reprojection_rms_px)
        ok[i] = e.ok
        if e.ok:
            P[i] = e.position
            maps.add(e.map_id)
    assert len(maps) == 1 and t[np.argmax(ok)] < 2.0 and ok[np.argmax(ok):].mean() > 0.99
    # the first baseline is a translational one of at least init_min_parallax_px (sway roll removed)
    assert baseline_px is not None and baseline_px >= cfg.init_min_parallax_px, baseline_px
    side = []
    for t0 in np.arange(t[np.argmax(ok)], SWAY_S - 2.0 + 1e-9, 0.25):   # 2-s windows inside the sway
        m = ok & (t >= t0) & (t < t0 + 2.0)
        side.append(_scale(C[m], P[m]))
    side = np.array(side)
    assert len(side) >= 2
    assert np.max(np.abs(side / LAM - 1)) < 0.03, side
    assert abs(_scale(C[ok], P[ok]) / LAM - 1) < 0.04                      # 3-axis, whole sequence
    vert = []                                                              # vertical, during the oscillation
    for t0 in np.arange(SWAY_S, t[-1] - 2.0 + 1e-9, 1.0):
        m = ok & (t >= t0) & (t < t0 + 2.0)
        c, p = C[m, 2] - C[m, 2].mean(), P[m, 2] - P[m, 2].mean()
        vert.append(float(np.sum(c * c) / np.sum(p * c)))
    assert len(vert) >= 10 and np.max(np.abs(np.array(vert) / LAM - 1)) < 0.02, vert
