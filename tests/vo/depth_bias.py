"""Map points' depth error against the image column and the point's age (issue 14, the turn's drift).
Not a test: a measurement tool. Runs the VO on an excerpt, then compares every keyframe observation's
depth in the VO map with the depth of the same point triangulated from the same keyframe pixels with
the ground-truth poses (multi-view DLT, calibrated K). Depth ratios are normalized per keyframe by
their median (the local scale), so what is left is the structure's shape, not its scale. Also prints
the keyframe pixels' residuals against the ground-truth poses (points seen by >= 3 keyframes) per column,
and each frame's step length VO / ground truth over the local scale of the last keyframe's map.

    PYTHONPATH=$PWD/src:$PWD python tests/vo/depth_bias.py [SEQ] [--start 0 --frames 50] [--prior SEED]
        [--cfg FIELD=VALUE ...] [--focal-scale X]
"""
from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import test_vo_real_tracking as H  # noqa: E402
from vo.config import VOConfig  # noqa: E402
from vo.odometry import MonocularVO  # noqa: E402
from vo.geometry import rodrigues  # noqa: E402
from vo.config import R_BODY_CAM_FORWARD  # noqa: E402


def run(images, t, cam, gR, seed, cfg):
    cv2.setNumThreads(1)
    vo = MonocularVO(cam, cfg)
    rng = np.random.default_rng(seed)
    vo.centres = []
    for i, (img, ti) in enumerate(zip(images, t)):
        att = None
        if seed is not None:
            w = rng.normal(0.0, np.radians(1.0) / np.sqrt(3), 3)
            att = rodrigues(w) @ gR[i] @ R_BODY_CAM_FORWARD.T
        e = vo.process(img, ti, attitude=att)
        vo.centres.append(-vo._pose[0].T @ vo._pose[1] if e.ok and vo._pose is not None else np.full(3, np.nan))
    return vo


def main(argv):
    name, start, frames, seed, cfg, fscale = "kitti_07", 0, 50, None, {}, 1.0
    i = 0
    while i < len(argv):
        a = argv[i]
        if a == "--start":
            start = int(argv[i + 1])
        elif a == "--frames":
            frames = int(argv[i + 1])
        elif a == "--focal-scale":
            fscale = float(argv[i + 1])
        elif a == "--prior":
            seed = int(argv[i + 1])
        elif a == "--cfg":
            k, v = argv[i + 1].split("=", 1)
            cfg[k] = type(getattr(VOConfig(), k))(v)
        else:
            name = a
            i += 1
            continue
        i += 2
    images, t, cam, gp, gR = H._load(name)
    sl = slice(start, start + frames)
    images, t, gp, gR = images[sl], t[sl], gp[sl], gR[sl]
    cam_vo = dataclasses.replace(cam, fx_px=cam.fx_px * fscale, fy_px=cam.fy_px * fscale)
    vo = run(images, t, cam_vo, gR, seed, VOConfig(**cfg))
    K = cam.K
    Kinv = np.linalg.inv(K)
    kfi = [int(np.argmin(np.abs(t - kf.t_s))) for kf in vo.kfs]
    # GT world->camera per keyframe
    P_gt = [np.hstack([gR[j].T, (-gR[j].T @ gp[j]).reshape(3, 1)]) for j in kfi]
    obs = {}
    for k, kf in enumerate(vo.kfs):
        for pid, px in zip(kf.obs_pid, kf.obs_px):
            obs.setdefault(int(pid), []).append((k, px))
    rows = []   # (kf, u, v, age, z_vo, z_gt)
    gt_res = []  # (u, du, dv) for points with >= 3 keyframe observations
    for pid, ob in obs.items():
        if len(ob) < 2 or pid >= len(vo.map_X):
            continue
        A = []
        for k, px in ob:
            n = Kinv @ np.array([px[0], px[1], 1.0])
            P = P_gt[k]
            A += [n[0] * P[2] - P[0], n[1] * P[2] - P[1]]
        Xh = np.linalg.svd(np.array(A))[2][-1]
        Xg = Xh[:3] / Xh[3]
        ks = [k for k, _ in ob]
        c0, c1 = gp[kfi[ks[0]]], gp[kfi[ks[-1]]]
        d0, d1 = Xg - c0, Xg - c1
        par = np.degrees(np.arccos(np.clip(d0 @ d1 / np.linalg.norm(d0) / np.linalg.norm(d1), -1, 1)))
        if par < 2.0:
            continue
        if len(ob) >= 3:   # pixels against the ground truth: residuals of the GT-triangulated point
            for k, px in ob:
                q = K @ (P_gt[k] @ np.append(Xg, 1))
                gt_res.append((px[0], px[0] - q[0] / q[2], px[1] - q[1] / q[2]))
        for k, px in ob:
            kf = vo.kfs[k]
            zv = (kf.R_cw @ vo.map_X[pid] + kf.t_cw)[2]
            zg = (P_gt[k] @ np.append(Xg, 1))[2]
            if zv > 0 and zg > 0:
                rows.append((k, px[0], px[1], k - ks[0], zv, zg))
    r = np.array(rows)
    ratio = r[:, 4] / r[:, 5]
    for k in np.unique(r[:, 0]):
        m = r[:, 0] == k
        ratio[m] /= np.median(ratio[m])
    x = (r[:, 1] - cam.cx_px) / cam.fx_px   # tan of the angle off the axis
    print(f"focal in use / calibrated: {vo.K[0, 0] / cam.fx_px:.4f}")
    print(f"{name} start {start}, {len(vo.kfs)} keyframes, {len(obs)} points, {len(r)} observations used; "
          f"prior seed {seed}; cfg {cfg}; focal x {fscale}")
    edges = [-0.7, -0.45, -0.25, -0.1, 0.1, 0.25, 0.45, 0.7]
    print("column bins (x = (u-cx)/fx): median normalized depth ratio, n")
    for lo, hi in zip(edges[:-1], edges[1:]):
        m = (x >= lo) & (x < hi)
        if m.sum() > 5:
            print(f"  x in [{lo:+.2f},{hi:+.2f}): {np.median(ratio[m]):.4f}  n={m.sum()}")
    print("slope of ratio vs x^2 (a focal error f'/f-1 gives depth ratio ~ 1 - (f'/f-1) * ...):",
          np.polyfit(x ** 2, ratio, 1)[0].round(4))
    g = np.array(gt_res)
    if len(g):
        gx = (g[:, 0] - cam.cx_px) / cam.fx_px
        print(f"pixels vs ground-truth poses ({len(g)} obs of >= 3-view points): median |res| {np.median(np.hypot(g[:, 1], g[:, 2])):.3f} px;"
              " median du / dv per column bin:")
        for lo, hi in zip(edges[:-1], edges[1:]):
            m = (gx >= lo) & (gx < hi)
            if m.sum() > 5:
                print(f"  x in [{lo:+.2f},{hi:+.2f}): {np.median(g[m, 1]):+.3f} / {np.median(g[m, 2]):+.3f} px  n={m.sum()}")
    print("age bins (keyframes since the point's first): median normalized ratio, n")
    for a in range(0, 6):
        m = r[:, 3] == a if a < 5 else r[:, 3] >= a
        if m.sum() > 5:
            print(f"  age {a}{'+' if a == 5 else ''}: {np.median(ratio[m]):.4f}  n={m.sum()}")
    print("per keyframe: frame, median raw depth ratio (VO/GT) i.e. the local scale")
    raw = r[:, 4] / r[:, 5]
    print("  " + " ".join(f"{kfi[int(k)]}:{np.median(raw[r[:, 0] == k]):.3f}" for k in np.unique(r[:, 0])))

    # PnP's steps against the map it tracks: step length VO/GT per frame over the local map scale
    C = np.array(vo.centres)
    step = np.linalg.norm(np.diff(C, axis=0), axis=1) / np.maximum(np.linalg.norm(np.diff(gp, axis=0), axis=1), 1e-9)
    kf_scale = {kfi[int(k)]: np.median(raw[r[:, 0] == k]) for k in np.unique(r[:, 0])}
    fr = sorted(kf_scale)
    print("frame: step ratio VO/GT over the scale of the last keyframe's map (1 = PnP consistent with its map)")
    print("  " + " ".join(f"{j + 1}:{step[j] / kf_scale[max([f for f in fr if f <= j] or fr[:1])]:.3f}"
                          for j in range(len(step)) if np.isfinite(step[j])))


if __name__ == "__main__":
    main(sys.argv[1:])
