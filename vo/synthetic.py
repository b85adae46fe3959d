"""Write rendered sequences to disk in KITTI or TUM layout (for evaluation tests and demos)."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from vo.geometry import rot_to_quat
from vo.io import atomic_write_text, format_kitti, format_tum
from vo.render import Renderer
from vo.sequences import Trajectory


def render_frames(renderer: Renderer, traj: Trajectory, exposure_amp: float = 0.0):
    """Yield (t_s, image, R_wb) for each sample; exposure gain 1 + amp·sin(0.7 t)."""
    for i in range(len(traj)):
        R_wc, C = traj.camera_pose(i)
        gain = 1.0 + exposure_amp * np.sin(0.7 * traj.t_s[i])
        yield traj.t_s[i], renderer.render(R_wc, C, i, gain), traj.R_wb[i]


def write_sequence(out_dir, renderer: Renderer, traj: Trajectory, fmt: str, calib_format: str = "kitti"):
    """Render ``traj`` into ``out_dir``/images/NNNNNN.png + calibration + ground truth.

    Args:
        fmt: ground truth format, 'kitti' (12 numbers a line, camera-to-world) or 'tum'.
        calib_format: 'kitti' (``P0:`` line), 'json' or 'yaml'.
    Returns:
        dict of paths: images, calib, gt.
    """
    out = Path(out_dir)
    (out / "images").mkdir(parents=True, exist_ok=True)
    cam = renderer.camera
    poses, quats = [], []
    for i, (t, img, _) in enumerate(render_frames(renderer, traj)):
        cv2.imwrite(str(out / "images" / f"{i:06d}.png"), img)
        R_wc, C = traj.camera_pose(i)
        poses.append(np.hstack([R_wc, C.reshape(3, 1)]))
        quats.append(rot_to_quat(R_wc))
    if fmt == "kitti":
        gt = out / "poses.txt"
        atomic_write_text(gt, format_kitti(poses))
    elif fmt == "tum":
        gt = out / "groundtruth.txt"
        atomic_write_text(gt, format_tum(traj.t_s, traj.position_m, quats))
    else:
        raise ValueError(f"fmt={fmt!r}: expected 'kitti' or 'tum'")
    if calib_format == "kitti":
        calib = out / "calib.txt"
        P = np.hstack([cam.K, np.zeros((3, 1))])
        atomic_write_text(calib, "P0: " + " ".join(f"{v:.12e}" for v in P.ravel()) + "\n")
    elif calib_format in ("json", "yaml"):
        calib = out / f"calib.{calib_format}"
        d = dict(fx=cam.fx_px, fy=cam.fy_px, cx=cam.cx_px, cy=cam.cy_px, width=cam.width_px, height=cam.height_px)
        if calib_format == "json":
            import json
            atomic_write_text(calib, json.dumps(d))
        else:
            atomic_write_text(calib, "".join(f"{k}: {v}\n" for k, v in d.items()))
    else:
        raise ValueError(f"calib_format={calib_format!r}: expected 'kitti', 'json' or 'yaml'")
    return dict(images=out / "images", calib=calib, gt=gt)
