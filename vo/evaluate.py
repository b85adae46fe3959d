"""Evaluate the VO on a real image sequence against its ground truth, with outputs evo reads.

Usage::

    python -m vo.evaluate --dataset [kitti|tum|euroc|folder] DIR --out OUT [--calib FILE] [--gt FILE]
        [--t-max-diff 0.02] [--gt-interpolate]
        [--attitude-from-gt [--attitude-noise-deg X] [--attitude-noise-tau-s T] [--seed S]]
        [--config vo_config.json] [--max-frames N]
    python -m vo.evaluate --images DIR --calib FILE --gt FILE --gt-format kitti|tum --out OUT [--rate-hz 10] ...

``--dataset`` reads the KITTI odometry, TUM RGB-D, EuRoC/ASL ``mav0`` and plain-folder (``images/`` +
``times.txt`` + ``groundtruth_tum.txt`` + ``camera.yaml``, as in ``shared/data``) layouts; the kind is
detected when left out (:mod:`vo.datasets` documents each layout). ``--calib`` / ``--gt`` replace the
dataset's own files; calibration formats: :mod:`vo.calib`. Ground truth at another rate than the images
(100 Hz mocap, 200 Hz EuRoC) is associated to the image stamps as TUM's ``associate.py`` does (pairs
closer than ``--t-max-diff`` s) or, with ``--gt-interpolate``, interpolated. In the ``--images`` form
the stamps come from a ``times.txt`` beside the folder when there is one; otherwise the TUM file must
hold one pose per image (its stamps are used) and KITTI stamps are ``index / --rate-hz``.

``--attitude-from-gt`` feeds ``MonocularVO.process(..., attitude=R_wb)`` the ground-truth orientation,
as the autopilot's IMU attitude would be in flight: ``R_wb = R_wc @ R_body_cam.T`` (``R_body_cam`` of
the VO config). ``--attitude-noise-deg X`` perturbs every frame independently by a rotation whose
vector is Gaussian with RMS angle X degrees (seeded by ``--seed``); ``--attitude-noise-tau-s T`` makes
it a slowly drifting error of correlation time T s, as an autopilot's attitude error is (see
:func:`gt_attitudes`). Frames without ground truth get none.

Outputs in ``--out`` (each written atomically; nothing is written when the input is refused):

* ``metrics.json`` — tracking (frames, tracked_fraction, maps, lost_events; ``backfilled_frames``: frames
  before an initialization that got their pose in the new map once it existed, ``VOEstimate.backfill``,
  counted as tracked and written to the trajectories), and on the **main map**
  (the map with the most tracked frames) restricted to frames with ground truth: ``ate_rmse_m`` after
  Sim(3) Umeyama alignment, ``scale_m_per_unit``, ``scale_drift`` (s2/s1 − 1 between halves),
  ``rpe_trans_frame`` (translation RPE between consecutive frames) and ``rpe_trans_1m`` (over 1 m of
  ground-truth path), each with rmse/mean/median/max/n; ``evaluated`` names those frames (map id,
  index ranges, first/last stamps, the file holding them); ``per_map`` gives the same per map;
  ``evo`` lists the commands that reproduce the numbers; fps of ``process`` alone.
* ``trajectory_map<k>_tum.txt`` — every tracked frame of map k (its own scale), TUM format, VO units;
  ``trajectory_tum.txt`` — the main map's (what the metrics use).
* ``groundtruth_tum.txt`` — ground truth at the image stamps (camera-to-world), byte-identical stamps,
  so ``evo_ape tum groundtruth_tum.txt trajectory_tum.txt -as`` gives ``ate_rmse_m`` and
  ``evo_rpe tum groundtruth_tum.txt trajectory_tum.txt -as`` gives ``rpe_trans_frame.rmse``.
* ``trajectory_kitti.txt`` / ``groundtruth_kitti.txt`` — the evaluated frames, line for line, KITTI format.
* ``trajectory.png``, ``config.json`` (VO config, camera, dataset files and association, arguments,
  git revision) and ``git_rev.txt``.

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
from vo.datasets import Sequence, load_dataset, load_images_and_gt
from vo.geometry import quat_to_rot, rodrigues, rot_to_quat
from vo.io import (VOInputError, atomic_savefig, atomic_write_json, atomic_write_text, format_kitti, format_tum,
                   git_revision)
from vo.metrics import (align, ate_rmse, error_stats, pairs_by_frames, pairs_by_path, rpe_translation, scale_drift,
                        sim3_apply)
from vo.odometry import MonocularVO
from vo.runner import VORun, run_vo

log = logging.getLogger("vo.evaluate")
RPE_DELTA_M = 1.0


def _load_image(path: Path, shape=None) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise VOInputError(f"unreadable image: {path}")
    if shape is not None and img.shape != shape:
        raise VOInputError(f"image {path} has size {img.shape[::-1]}, expected {shape[::-1]} like the first image")
    return img


def _ranges(idx: np.ndarray) -> list:
    """Sorted indices -> inclusive ``[first, last]`` runs of consecutive indices."""
    if not len(idx):
        return []
    cut = np.flatnonzero(np.diff(idx) != 1)
    starts = np.r_[idx[0], idx[cut + 1]]
    ends = np.r_[idx[cut], idx[-1]]
    return [[int(a), int(b)] for a, b in zip(starts, ends)]


def _frames_named(run: VORun, mask: np.ndarray, file: str | None = None) -> dict:
    idx = np.flatnonzero(mask)
    d = dict(n=int(len(idx)), frame_ranges=_ranges(idx))
    if len(idx):
        d.update(map_id=int(run.map_id[idx[0]]), t_first_s=float(run.t_s[idx[0]]), t_last_s=float(run.t_s[idx[-1]]))
    if file:
        d["file"] = file
    return d


def _estimate_R(run: VORun) -> np.ndarray:
    R = np.full((len(run.ok), 3, 3), np.nan)
    for i in np.flatnonzero(run.ok):
        R[i] = quat_to_rot(run.quaternion[i])
    return R


def trajectory_metrics(run: VORun, mask: np.ndarray, gt_pos: np.ndarray, gt_R: np.ndarray | None) -> dict:
    """ATE, scale, scale drift and translation RPE of the frames ``mask`` (one map, with ground truth)."""
    nan = float("nan")
    if mask.sum() < 3:
        return dict(ate_rmse_m=nan, scale_m_per_unit=nan, scale_drift=nan)
    est, gt = run.position[mask], gt_pos[mask]
    s, R, t, _ = align(est, gt)
    out = dict(ate_rmse_m=ate_rmse(est, gt), scale_m_per_unit=float(s), scale_drift=scale_drift(est, gt),
               gt_extent_m=float(np.linalg.norm(gt.max(0) - gt.min(0))),
               gt_path_length_m=float(np.sum(np.linalg.norm(np.diff(gt, axis=0), axis=1))))
    if gt_R is not None:
        p_al, R_al = sim3_apply(s, R, t, est, _estimate_R(run)[mask])
        for key, pairs in (("rpe_trans_frame", pairs_by_frames(len(gt), 1)),
                           ("rpe_trans_1m", pairs_by_path(gt, RPE_DELTA_M))):
            out[key] = error_stats(rpe_translation(gt, gt_R[mask], p_al, R_al, pairs)) | dict(
                unit="m", delta=1, delta_unit="frames" if key.endswith("frame") else "m")
    return out


def compute_metrics(run: VORun, gt_pos: np.ndarray, gt_R: np.ndarray | None = None) -> dict:
    """Metrics of a VO run against ground truth at the frames (NaN rows = no ground truth)."""
    main = run.main_map_mask()
    has_gt = np.isfinite(gt_pos).all(1)
    n = len(run.ok)
    ev = main & has_gt
    out = dict(frames=int(n), tracked_frames=int(run.ok.sum()), tracked_fraction=float(run.ok.mean()) if n else 0.0,
               maps=int(len(np.unique(run.map_id[run.ok]))) if run.ok.any() else 0,
               lost_events=sum(1 for e in run.events if e[2] == "lost"), frames_with_gt=int(has_gt.sum()),
               main_map_frames=int(main.sum()), main_map_fraction=float(main.mean()) if n else 0.0,
               fps=float(run.fps), fps_cpu=float(run.fps_cpu),
               backfilled_frames=int(run.backfilled.sum()) if run.backfilled is not None else 0)
    out.update(trajectory_metrics(run, ev, gt_pos, gt_R))
    out["evaluated"] = _frames_named(run, ev, "trajectory_tum.txt") | dict(
        what="main map (most tracked frames) and ground truth")
    per_map = []
    for k in np.unique(run.map_id[run.ok]) if run.ok.any() else []:
        m = run.ok & (run.map_id == k)
        entry = dict(map_id=int(k), tracked=_frames_named(run, m, f"trajectory_map{k}_tum.txt"),
                     evaluated=_frames_named(run, m & has_gt))
        entry.update(trajectory_metrics(run, m & has_gt, gt_pos, gt_R))
        per_map.append(entry)
    out["per_map"] = per_map
    return out


def plot_trajectory(run: VORun, gt_pos: np.ndarray, title: str = ""):
    """Figure: the main map Sim(3)-aligned to ground truth, in the three coordinate planes."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    has_gt = np.isfinite(gt_pos).all(1)
    main = run.main_map_mask() & has_gt
    fig, axs = plt.subplots(1, 3, figsize=(14, 4.2))
    est = None
    if main.sum() >= 3:
        *_, est = align(run.position[main], gt_pos[main])
    for ax, (a, b) in zip(axs, [(0, 1), (0, 2), (1, 2)]):
        ax.plot(gt_pos[has_gt, a], gt_pos[has_gt, b], "k-", lw=1, label="ground truth")
        if est is not None:
            ax.plot(est[:, a], est[:, b], "r-", lw=0.8, label="VO main map (Sim(3)-aligned)")
        ax.set_xlabel("xyz"[a] + " [m]")
        ax.set_ylabel("xyz"[b] + " [m]")
        ax.axis("equal")
        ax.grid(alpha=0.3)
    axs[0].legend(loc="best", fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    return fig


def gt_attitudes(seq: Sequence, R_body_cam: np.ndarray, noise_deg: float = 0.0, seed: int = 0,
                 noise_tau_s: float = 0.0) -> list:
    """Body-to-world attitude per frame from ground truth (None where none), optionally perturbed.

    ``R_wb = R_wc @ R_body_cam.T``; the noise is ``Exp(w_k) R_wb`` with ``w_k`` Gaussian of per-axis std
    ``noise_deg / √3`` (so the RMS perturbation angle is ``noise_deg``): independent per frame when
    ``noise_tau_s`` is 0, else a first-order Gauss-Markov process of correlation time ``noise_tau_s``
    (``w_k = a w_{k-1} + √(1 - a²) σ n_k``, ``a = exp(-Δt / τ)``), closer to an autopilot's attitude
    error, which drifts slowly rather than jumping every frame.
    """
    if not noise_deg >= 0:
        raise VOInputError(f"--attitude-noise-deg {noise_deg}: expected >= 0")
    if not noise_tau_s >= 0:
        raise VOInputError(f"--attitude-noise-tau-s {noise_tau_s}: expected >= 0")
    if not seq.has_gt.any():
        raise VOInputError(f"--attitude-from-gt: sequence {seq.name} has no ground truth")
    rng = np.random.default_rng(seed)
    sigma = np.radians(noise_deg) / np.sqrt(3)
    out, w, t_prev = [], None, None
    for t, R_wc, ok in zip(seq.t_s, seq.gt_R_wc, seq.has_gt):
        n = rng.normal(0.0, sigma, 3)
        if w is None or noise_tau_s == 0:
            w = n
        else:
            a = np.exp(-(t - t_prev) / noise_tau_s)
            w = a * w + np.sqrt(1 - a * a) * n
        t_prev = t
        out.append(rodrigues(w) @ R_wc @ R_body_cam.T if ok else None)
    return out


def write_outputs(out: Path, run: VORun, seq: Sequence, metrics: dict, config: VOConfig, args: dict):
    """Write every output file of the module docstring for ``run`` on ``seq`` into ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    has_gt = seq.has_gt
    written = set()
    for k in np.unique(run.map_id[run.ok]) if run.ok.any() else []:
        m = run.ok & (run.map_id == k)
        written.add(f"trajectory_map{k}_tum.txt")
        atomic_write_text(out / f"trajectory_map{k}_tum.txt", format_tum(run.t_s[m], run.position[m], run.quaternion[m]))
    for stale in out.glob("trajectory_map*_tum.txt"):    # an earlier run's maps would read as this run's
        if stale.name not in written:
            stale.unlink()
    main = run.main_map_mask()
    atomic_write_text(out / "trajectory_tum.txt", format_tum(run.t_s[main], run.position[main], run.quaternion[main]))
    if has_gt.any():
        q_gt = np.array([rot_to_quat(R) for R in seq.gt_R_wc[has_gt]])
        atomic_write_text(out / "groundtruth_tum.txt", format_tum(seq.t_s[has_gt], seq.gt_position_m[has_gt], q_gt))
        ev = main & has_gt
        R_est = _estimate_R(run)
        atomic_write_text(out / "trajectory_kitti.txt",
                          format_kitti(np.concatenate([R_est[ev], run.position[ev][:, :, None]], 2)))
        atomic_write_text(out / "groundtruth_kitti.txt",
                          format_kitti(np.concatenate([seq.gt_R_wc[ev], seq.gt_position_m[ev][:, :, None]], 2)))
    title = (f"{seq.name}: ATE {metrics['ate_rmse_m']:.3f} m, tracked {100 * metrics['tracked_fraction']:.1f} %, "
             f"main map {100 * metrics['main_map_fraction']:.1f} %")
    import matplotlib.pyplot as plt
    fig = plot_trajectory(run, seq.gt_position_m, title)
    atomic_savefig(fig, out / "trajectory.png", dpi=100)
    plt.close(fig)
    rev = git_revision()
    atomic_write_json(out / "config.json", dict(vo_config=config.to_dict(), camera=asdict(seq.camera),
                                                dataset=dict(seq.info, name=seq.name, kind=seq.kind), args=args,
                                                git_rev=rev))
    atomic_write_text(out / "git_rev.txt", rev + "\n")
    atomic_write_json(out / "metrics.json", dict(metrics, events=[list(e) for e in run.events if e[2] != "keyframe"]))


EVO_COMMANDS = dict(
    ate_rmse_m="evo_ape tum groundtruth_tum.txt trajectory_tum.txt -as",
    rpe_trans_frame="evo_rpe tum groundtruth_tum.txt trajectory_tum.txt -as --delta 1 --delta_unit f",
    rpe_trans_1m="evo_rpe tum groundtruth_tum.txt trajectory_tum.txt -as --delta 1 --delta_unit m "
                 "--pairs_from_reference",
    ate_rmse_m_kitti="evo_ape kitti groundtruth_kitti.txt trajectory_kitti.txt -as")


def evaluate_sequence(seq: Sequence, out_dir, config: VOConfig | None = None, attitude_from_gt: bool = False,
                      attitude_noise_deg: float = 0.0, seed: int = 0, attitude_noise_tau_s: float = 0.0,
                      args: dict | None = None) -> dict:
    """Run the VO over ``seq`` and write metrics, trajectories, ground truth, plot and config to ``out_dir``."""
    if seq.camera is None:
        raise VOInputError(f"no camera calibration found for {seq.info.get('dir', seq.name)}: pass --calib FILE")
    first = _load_image(seq.images[0])
    if (seq.camera.width_px, seq.camera.height_px) != (first.shape[1], first.shape[0]):
        raise VOInputError(f"calibration size {seq.camera.width_px}x{seq.camera.height_px} != image size "
                           f"{first.shape[1]}x{first.shape[0]}")
    config = config or VOConfig()
    att = (gt_attitudes(seq, np.asarray(config.R_body_cam, float), attitude_noise_deg, seed, attitude_noise_tau_s)
           if attitude_from_gt else [None] * len(seq.images))
    vo = MonocularVO(seq.camera, config)

    def frames():
        for i, f in enumerate(seq.images):
            yield seq.t_s[i], (first if i == 0 else _load_image(f, first.shape)), att[i]

    run = run_vo(vo, frames(), backfill=True)
    gt_R = seq.gt_R_wc if seq.has_gt.any() else None
    metrics = compute_metrics(run, seq.gt_position_m, gt_R)
    metrics["attitude_from_gt"] = dict(enabled=bool(attitude_from_gt), noise_deg=float(attitude_noise_deg),
                                       noise_tau_s=float(attitude_noise_tau_s), seed=int(seed))
    metrics["evo"] = EVO_COMMANDS
    write_outputs(Path(out_dir), run, seq, metrics, config, args or {})
    return metrics


def evaluate(images_dir, calib, gt, gt_format: str, out_dir, rate_hz: float = 10.0, config: VOConfig | None = None,
             max_frames: int | None = None, t_max_diff: float = 0.02, gt_interpolate: bool = False, **kw) -> dict:
    """The ``--images`` form: an image folder + calibration + KITTI/TUM ground truth (module docstring)."""
    seq = load_images_and_gt(images_dir, calib, gt, gt_format, rate_hz, t_max_diff, gt_interpolate).head(max_frames)
    args = dict(images=str(images_dir), calib=str(calib), gt=str(gt), gt_format=gt_format, rate_hz=rate_hz,
                max_frames=max_frames, t_max_diff=t_max_diff, gt_interpolate=gt_interpolate, **kw)
    return evaluate_sequence(seq, out_dir, config, args=args, **kw)


def evaluate_dataset(folder, out_dir, kind: str = "auto", calib=None, gt=None, config: VOConfig | None = None,
                     max_frames: int | None = None, t_max_diff: float = 0.02, gt_interpolate: bool = False,
                     **kw) -> dict:
    """The ``--dataset`` form: a KITTI / TUM / EuRoC / plain folder (:mod:`vo.datasets`)."""
    seq = load_dataset(folder, kind, calib, gt, t_max_diff, gt_interpolate).head(max_frames)
    args = dict(dataset=str(folder), kind=kind, calib=calib and str(calib), gt=gt and str(gt), max_frames=max_frames,
                t_max_diff=t_max_diff, gt_interpolate=gt_interpolate, **kw)
    return evaluate_sequence(seq, out_dir, config, args=args, **kw)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m vo.evaluate", description=__doc__.split("\n")[0])
    p.add_argument("--dataset", nargs="+", metavar="[KIND] DIR",
                   help="dataset folder, optionally preceded by its kind: kitti, tum, euroc, folder (default: detect)")
    p.add_argument("--images", help="folder of images (sorted by file name)")
    p.add_argument("--calib", help="camera calibration (KITTI calib.txt, JSON/YAML, OpenCV, ROS, Kalibr: vo.calib)")
    p.add_argument("--gt", help="ground-truth trajectory file (with --dataset: replaces the dataset's)")
    p.add_argument("--gt-format", choices=["kitti", "tum"], help="format of --gt in the --images form")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--rate-hz", type=float, default=10.0, help="frame rate for KITTI stamps without times.txt")
    p.add_argument("--t-max-diff", type=float, default=0.02, help="max |image - ground truth| stamp gap, s (0.02)")
    p.add_argument("--gt-interpolate", action="store_true", help="interpolate ground truth instead of associating")
    p.add_argument("--attitude-from-gt", action="store_true", help="give the VO the ground-truth attitude (IMU)")
    p.add_argument("--attitude-noise-deg", type=float, default=0.0, help="RMS attitude noise, degrees")
    p.add_argument("--attitude-noise-tau-s", type=float, default=0.0,
                   help="correlation time of the attitude noise, s (0 = independent per frame)")
    p.add_argument("--seed", type=int, default=0, help="seed of the attitude noise")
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
        att = dict(attitude_from_gt=a.attitude_from_gt, attitude_noise_deg=a.attitude_noise_deg, seed=a.seed,
                   attitude_noise_tau_s=a.attitude_noise_tau_s)
        if a.dataset:
            if a.images or a.gt_format:
                raise VOInputError("--dataset replaces --images/--gt-format: give one form, not both")
            if len(a.dataset) > 2:
                raise VOInputError(f"--dataset {' '.join(a.dataset)}: expected [KIND] DIR")
            kind, folder = (a.dataset if len(a.dataset) == 2 else ("auto", a.dataset[0]))
            metrics = evaluate_dataset(folder, a.out, kind, a.calib, a.gt, cfg, a.max_frames, a.t_max_diff,
                                       a.gt_interpolate, **att)
        else:
            missing = [f"--{k.replace('_', '-')}" for k in ("images", "calib", "gt", "gt_format") if not getattr(a, k)]
            if missing:
                raise VOInputError(f"missing {', '.join(missing)} (or give --dataset [KIND] DIR)")
            metrics = evaluate(a.images, a.calib, a.gt, a.gt_format, a.out, a.rate_hz, cfg, a.max_frames,
                               a.t_max_diff, a.gt_interpolate, **att)
    except (VOInputError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    keys = ("frames", "tracked_fraction", "maps", "main_map_frames", "ate_rmse_m", "scale_drift", "fps")
    out = {k: metrics[k] for k in keys}
    out["rpe_trans_frame_rmse_m"] = metrics.get("rpe_trans_frame", {}).get("rmse", float("nan"))
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
