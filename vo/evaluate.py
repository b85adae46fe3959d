"""Evaluate the VO on an image folder against KITTI or TUM ground truth.

Usage::

    python -m vo.evaluate --images DIR --calib FILE --gt FILE --gt-format kitti|tum --out DIR
        [--rate-hz 10] [--config vo_config.json] [--max-frames N]

Images: sorted file names. Timestamps: from the TUM ground truth, else ``index / rate_hz``.
Ground truth must have one pose per image. Outputs (each written atomically) in ``--out``:
``metrics.json`` (frames, tracked_fraction, ate_rmse_m after Sim(3) Umeyama alignment on the
main map, scale_drift = s2/s1 - 1 between halves, fps of ``process`` alone, ...),
``trajectory_tum.txt`` (estimate in VO units, tracked frames), ``trajectory.png``,
``config.json`` (resolved VO config, camera, arguments, git revision) and ``git_rev.txt``.
Bad input -> one-line ``error: ...`` on stderr and exit status 2.
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
from dataclasses import asdict
from pathlib import Path

import cv2
import numpy as np

from vo.config import VOConfig
from vo.io import (VOInputError, atomic_savefig, atomic_write_json, atomic_write_text, format_tum, git_revision,
                   list_images, read_calibration, read_gt_kitti, read_gt_tum)
from vo.metrics import align, ate_rmse, scale_drift
from vo.odometry import MonocularVO
from vo.runner import VORun, run_vo

log = logging.getLogger("vo.evaluate")


def _load_image(path: Path, shape=None) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise VOInputError(f"unreadable image: {path}")
    if shape is not None and img.shape != shape:
        raise VOInputError(f"image {path} has size {img.shape[::-1]}, expected {shape[::-1]} like the first image")
    return img


def load_ground_truth(path, fmt: str, n_images: int, rate_hz: float):
    """(t_s (N,), position (N,3)) checked against the number of images."""
    if fmt == "kitti":
        P = read_gt_kitti(path)
        pos = P[:, :, 3]
        t = np.arange(len(P)) / rate_hz
    elif fmt == "tum":
        t, pos, _ = read_gt_tum(path)
    else:
        raise VOInputError(f"--gt-format {fmt!r}: expected 'kitti' or 'tum'")
    if len(pos) != n_images:
        raise VOInputError(f"ground truth {path} has {len(pos)} poses but the image folder has {n_images} images")
    return t, pos


def compute_metrics(run: VORun, gt_pos: np.ndarray) -> dict:
    """Metrics of a VO run against ground-truth positions (same length)."""
    main = run.main_map_mask()
    n = len(run.ok)
    out = dict(frames=int(n), tracked_frames=int(run.ok.sum()), tracked_fraction=float(run.ok.mean()) if n else 0.0,
               maps=int(len(np.unique(run.map_id[run.ok]))) if run.ok.any() else 0,
               lost_events=sum(1 for e in run.events if e[2] == "lost"),
               main_map_frames=int(main.sum()), fps=float(run.fps), fps_cpu=float(run.fps_cpu))
    if main.sum() >= 3:
        s, R, t, _ = align(run.position[main], gt_pos[main])
        out.update(ate_rmse_m=ate_rmse(run.position[main], gt_pos[main]), scale_m_per_unit=float(s),
                   scale_drift=scale_drift(run.position[main], gt_pos[main]))
        extent = float(np.linalg.norm(gt_pos[main].max(0) - gt_pos[main].min(0)))
        out["gt_extent_m"] = extent
    else:
        out.update(ate_rmse_m=float("nan"), scale_m_per_unit=float("nan"), scale_drift=float("nan"))
    return out


def plot_trajectory(run: VORun, gt_pos: np.ndarray, title: str = ""):
    """Figure: aligned estimate vs ground truth, top view (x-y... first two world axes) and x-z."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    main = run.main_map_mask()
    fig, axs = plt.subplots(1, 3, figsize=(14, 4.2))
    pairs = [(0, 1), (0, 2), (1, 2)]
    est = None
    if main.sum() >= 3:
        *_, est = align(run.position[main], gt_pos[main])
    for ax, (a, b) in zip(axs, pairs):
        ax.plot(gt_pos[:, a], gt_pos[:, b], "k-", lw=1, label="ground truth")
        if est is not None:
            ax.plot(est[:, a], est[:, b], "r-", lw=0.8, label="VO (Sim(3)-aligned)")
        ax.set_xlabel("xyz"[a] + " [m]")
        ax.set_ylabel("xyz"[b] + " [m]")
        ax.axis("equal")
        ax.grid(alpha=0.3)
    axs[0].legend(loc="best", fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    return fig


def evaluate(images_dir, calib, gt, gt_format: str, out_dir, rate_hz: float = 10.0, config: VOConfig | None = None,
             max_frames: int | None = None) -> dict:
    """Run the VO on a folder and write metrics, trajectory, plot, config and git revision to ``out_dir``."""
    files = list_images(images_dir)
    if max_frames:
        files = files[:max_frames]
    if not rate_hz > 0:
        raise VOInputError(f"--rate-hz {rate_hz}: expected > 0")
    first = _load_image(files[0])
    camera = read_calibration(calib, first.shape[1], first.shape[0])
    if (camera.width_px, camera.height_px) != (first.shape[1], first.shape[0]):
        raise VOInputError(f"calibration size {camera.width_px}x{camera.height_px} != image size {first.shape[1]}x{first.shape[0]}")
    t_s, gt_pos = load_ground_truth(gt, gt_format, len(list_images(images_dir)), rate_hz)
    t_s, gt_pos = t_s[:len(files)], gt_pos[:len(files)]
    config = config or VOConfig()
    vo = MonocularVO(camera, config)

    def frames():
        for i, f in enumerate(files):
            yield t_s[i], (first if i == 0 else _load_image(f, first.shape)), None

    run = run_vo(vo, frames())
    metrics = compute_metrics(run, gt_pos)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rev = git_revision()
    m = run.ok
    atomic_write_text(out / "trajectory_tum.txt", format_tum(run.t_s[m], run.position[m], run.quaternion[m]))
    fig = plot_trajectory(run, gt_pos, f"{Path(images_dir).name}: ATE {metrics['ate_rmse_m']:.3f} m, "
                                       f"tracked {100 * metrics['tracked_fraction']:.1f} %")
    atomic_savefig(fig, out / "trajectory.png", dpi=100)
    import matplotlib.pyplot as plt
    plt.close(fig)
    atomic_write_json(out / "config.json", dict(vo_config=config.to_dict(), camera=asdict(camera),
                                                args=dict(images=str(images_dir), calib=str(calib), gt=str(gt),
                                                          gt_format=gt_format, rate_hz=rate_hz, max_frames=max_frames),
                                                git_rev=rev))
    atomic_write_text(out / "git_rev.txt", rev + "\n")
    atomic_write_json(out / "metrics.json", dict(metrics, events=[list(e) for e in run.events if e[2] != "keyframe"]))
    return metrics


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m vo.evaluate", description=__doc__.split("\n")[0])
    p.add_argument("--images", required=True, help="folder of images (sorted by file name)")
    p.add_argument("--calib", required=True, help="KITTI P-matrix file or JSON/YAML with fx, fy, cx, cy")
    p.add_argument("--gt", required=True, help="ground-truth trajectory file")
    p.add_argument("--gt-format", required=True, choices=["kitti", "tum"])
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--rate-hz", type=float, default=10.0, help="frame rate for KITTI timestamps (default 10)")
    p.add_argument("--config", help="JSON file of VOConfig overrides")
    p.add_argument("--max-frames", type=int, default=None)
    p.add_argument("-v", "--verbose", action="store_true")
    a = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO if a.verbose else logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    try:
        cfg = VOConfig()
        if a.config:
            try:
                cfg = VOConfig.from_dict(json.loads(Path(a.config).read_text()))
            except (OSError, json.JSONDecodeError) as e:
                raise VOInputError(f"--config {a.config}: {e}") from None
        metrics = evaluate(a.images, a.calib, a.gt, a.gt_format, a.out, a.rate_hz, cfg, a.max_frames)
    except (VOInputError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(json.dumps({k: metrics[k] for k in ("frames", "tracked_fraction", "ate_rmse_m", "scale_drift", "fps")}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
