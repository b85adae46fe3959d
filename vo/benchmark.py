"""Hover benchmark: render hover sequences in front of a textured wall, run the VO, measure.

Per scene distance: tracked fraction, ATE (Sim(3)-aligned), scale drift (second vs first half),
the velocity-error distribution of the paper's Fig. 9 (``|λ V_vo| − |V_true|``, with its
over-estimation tail), and frames per second of ``MonocularVO.process`` alone (OpenCV limited to
``cv_threads`` threads; rendering is timed separately).
Raw per-frame arrays are kept so :mod:`vo.noise_fit` can calibrate the study's VO noise model.
"""
from __future__ import annotations

import logging
import time
from dataclasses import asdict, dataclass, field

import cv2
import numpy as np

from vo.camera import PinholeCamera
from vo.config import VOConfig
from vo.evaluate import compute_metrics
from vo.metrics import align, distribution_summary, velocity_errors
from vo.odometry import MonocularVO
from vo.render import Renderer, wall_scene
from vo.runner import VORun, run_vo
from vo.sequences import Trajectory, hover_trajectory
from vo.synthetic import render_frames

log = logging.getLogger(__name__)


@dataclass
class HoverBenchConfig:
    """Benchmark settings (units in names).

    amplitude_m / frequency_hz: ranges the per-distance vertical oscillation is drawn from.
    min_speed_mps: frames with |V_true| below this are left out of the velocity statistics.
    """

    distances_m: list = field(default_factory=lambda: [2.0, 4.0, 6.0, 8.0, 10.0])
    duration_s: float = 60.0
    rate_hz: float = 30.0
    width_px: int = 640
    height_px: int = 480
    hfov_deg: float = 65.0
    amplitude_m: tuple = (0.05, 0.20)
    frequency_hz: tuple = (0.5, 2.0)
    drift_m: float = 0.05
    wobble_deg: float = 1.5
    noise_sigma: float = 2.0
    blur_sigma_px: float = 0.5
    exposure_amp: float = 0.05
    use_attitude: bool = True
    with_object: bool = False
    min_speed_mps: float = 0.02
    cv_threads: int = 1
    seed: int = 0

    def __post_init__(self):
        if not self.distances_m or any(not d > 0 for d in self.distances_m):
            raise ValueError(f"HoverBenchConfig.distances_m={self.distances_m}: expected positive distances")
        for k in ("duration_s", "rate_hz", "hfov_deg"):
            if not getattr(self, k) > 0:
                raise ValueError(f"HoverBenchConfig.{k}={getattr(self, k)}: expected > 0")
        for k in ("amplitude_m", "frequency_hz"):
            lo, hi = getattr(self, k)
            if not 0 < lo <= hi:
                raise ValueError(f"HoverBenchConfig.{k}={getattr(self, k)}: expected 0 < low <= high")


def hover_case(cfg: HoverBenchConfig, distance_m: float) -> tuple[Trajectory, dict]:
    """Deterministic trajectory for one distance (amplitude/frequency drawn from the seed)."""
    rng = np.random.default_rng([cfg.seed, int(round(distance_m * 1000))])
    amp = float(rng.uniform(*cfg.amplitude_m))
    freq = float(rng.uniform(*cfg.frequency_hz))
    traj_seed = int(rng.integers(0, 2 ** 31))
    traj = hover_trajectory(cfg.duration_s, cfg.rate_hz, amp, freq, cfg.drift_m, cfg.wobble_deg, traj_seed)
    return traj, dict(amplitude_m=amp, frequency_hz=freq, trajectory_seed=traj_seed)


def run_case(cfg: HoverBenchConfig, distance_m: float, vo_config: VOConfig | None = None, progress=None):
    """Render and run one distance. Returns (VORun, Trajectory, case dict, render seconds)."""
    cam = PinholeCamera.default(cfg.width_px, cfg.height_px, cfg.hfov_deg)
    traj, case = hover_case(cfg, distance_m)
    renderer = Renderer(cam, wall_scene(distance_m, cfg.with_object, seed=cfg.seed), seed=cfg.seed + 1,
                        noise_sigma=cfg.noise_sigma, blur_sigma_px=cfg.blur_sigma_px)
    vo = MonocularVO(cam, vo_config or VOConfig())
    render_s = [0.0]

    def frames():
        it = render_frames(renderer, traj, cfg.exposure_amp)
        while True:
            t0 = time.perf_counter()
            try:
                t, img, R_wb = next(it)
            except StopIteration:
                return
            render_s[0] += time.perf_counter() - t0
            yield t, img, (R_wb if cfg.use_attitude else None)

    run = run_vo(vo, frames(), progress)
    return run, traj, case, render_s[0]


def case_metrics(run: VORun, traj: Trajectory, distance_m: float, min_speed_mps: float) -> dict:
    """Tracking, ATE, scale drift and velocity-error statistics of one run."""
    m = compute_metrics(run, traj.position_m)
    m["ate_percent_of_distance"] = 100 * m["ate_rmse_m"] / distance_m
    main = run.main_map_mask()
    if main.sum() >= 3:
        s, R, _, _ = align(run.position[main], traj.position_m[main])
        ve = velocity_errors(run.velocity[main], traj.velocity_mps[main], s, R)
        fast = np.linalg.norm(traj.velocity_mps[main], axis=1) >= min_speed_mps
        m["speed_error_mps"] = distribution_summary(ve["speed_error"][fast])
        m["vertical_error_mps"] = distribution_summary(ve["residual"][:, 2])
    return m


def run_benchmark(cfg: HoverBenchConfig, vo_config: VOConfig | None = None, show_progress: bool = True):
    """All distances. Returns (results dict, raw dict of per-distance arrays)."""
    cv2.setNumThreads(cfg.cv_threads)
    try:
        from tqdm import tqdm
    except ImportError:  # tqdm is optional
        tqdm = None
    n_total = int(round(cfg.duration_s * cfg.rate_hz)) * len(cfg.distances_m)
    bar = tqdm(total=n_total, desc="vo hover benchmark", unit="frame", disable=not show_progress) if tqdm else None
    results, raw = [], {}
    try:
        for d in cfg.distances_m:
            run, traj, case, render_s = run_case(cfg, float(d), vo_config, bar)
            m = case_metrics(run, traj, float(d), cfg.min_speed_mps)
            m.update(distance_m=float(d), render_fps=len(run.t_s) / render_s if render_s > 0 else float("nan"), **case)
            results.append(m)
            raw[float(d)] = dict(t_s=run.t_s, ok=run.ok, position=run.position, velocity=run.velocity,
                                 map_id=run.map_id, gt_position=traj.position_m, gt_velocity=traj.velocity_mps,
                                 lost_t_s=np.array([e[1] for e in run.events if e[2] == "lost"]),
                                 init_t_s=np.array([e[1] for e in run.events if e[2] == "initialized"]))
            log.info("d=%.1f m: tracked %.4f, ATE %.4f m, drift %.4f, fps %.1f", d, m["tracked_fraction"],
                     m["ate_rmse_m"], m["scale_drift"], m["fps"])
    finally:
        if bar is not None:
            bar.close()
    return dict(config=asdict(cfg), vo_config=(vo_config or VOConfig()).to_dict(), opencv=cv2.__version__,
                cv_threads=cfg.cv_threads, results=results), raw


def format_table(results: list) -> str:
    """Plain-text table of the per-distance results."""
    hdr = (f"{'d [m]':>6} {'amp[m]':>6} {'f[Hz]':>5} {'tracked':>8} {'ATE [m]':>9} {'ATE/d%':>7} {'drift%':>7} "
           f"{'|λV|-|V| mean':>13} {'std':>7} {'skew':>6} {'p95':>7} {'fps':>6} {'fpsCPU':>7} {'maps':>4}")
    lines = [hdr, "-" * len(hdr)]
    for r in results:
        se = r.get("speed_error_mps", {})
        lines.append(f"{r['distance_m']:6.1f} {r['amplitude_m']:6.3f} {r['frequency_hz']:5.2f} "
                     f"{100 * r['tracked_fraction']:7.2f}% {r['ate_rmse_m']:9.5f} {r['ate_percent_of_distance']:7.3f} "
                     f"{100 * r['scale_drift']:7.3f} {se.get('mean', np.nan):13.4f} {se.get('std', np.nan):7.4f} "
                     f"{se.get('skewness', np.nan):6.2f} {se.get('p95', np.nan):7.4f} {r['fps']:6.1f} {r['fps_cpu']:7.1f} {r['maps']:4d}")
    return "\n".join(lines)


def plot_benchmark(results: dict, raw: dict):
    """Figure: Fig.-9-style speed-error histograms per distance + ATE/d and scale drift."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    res = results["results"]
    fig, axs = plt.subplots(1, 3, figsize=(15, 4.2))
    for r in res:
        d = r["distance_m"]
        a = raw[d]
        main = a["ok"] & (a["map_id"] == (np.bincount(a["map_id"][a["ok"]]).argmax() if a["ok"].any() else -1))
        if main.sum() < 3:
            continue
        s, R, _, _ = align(a["position"][main], a["gt_position"][main])
        ve = velocity_errors(a["velocity"][main], a["gt_velocity"][main], s, R)
        axs[0].hist(ve["speed_error"], bins=80, histtype="step", density=True, label=f"{d:g} m")
    axs[0].set_xlabel("|λ V_vo| − |V_true| [m/s]")
    axs[0].set_ylabel("density")
    axs[0].set_title("velocity error (cf. paper Fig. 9)")
    axs[0].legend(fontsize=8)
    ds = [r["distance_m"] for r in res]
    axs[1].plot(ds, [r["ate_percent_of_distance"] for r in res], "o-")
    axs[1].axhline(1.0, color="r", ls="--", lw=0.8)
    axs[1].set_xlabel("scene distance [m]")
    axs[1].set_ylabel("ATE [% of distance]")
    axs[2].plot(ds, [100 * r["scale_drift"] for r in res], "o-")
    axs[2].axhline(2.0, color="r", ls="--", lw=0.8)
    axs[2].axhline(-2.0, color="r", ls="--", lw=0.8)
    axs[2].set_xlabel("scene distance [m]")
    axs[2].set_ylabel("scale drift [%]")
    for ax in axs[1:]:
        ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig
