#!/usr/bin/env python3
"""Batch Monte-Carlo report of the estimator law over a scenario distribution.

    python sweeps/monte_carlo.py [--params FILE.json|paper] [--scenarios FILE.toml]
                                 [--episodes N] [--seed S] [--out DIR] [--chunk-size C]

Writes DIR/episodes.csv, summary.json, fig*.png, report.html, config.json, provenance.json.
Interrupted runs resume from DIR/chunks/ when started again with the same arguments.
"""
import argparse
import logging
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))


def main(argv=None) -> int:
    from diffscale.cli import HelpFormatter
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=HelpFormatter)
    ap.add_argument("--params", default="paper",
                    help="tuned_params.json (diffscale.params), a law TOML, or 'paper' (D_thr by mode, alpha by regression)")
    ap.add_argument("--scenarios", default=None, help="scenario TOML (default: the embedded distribution)")
    ap.add_argument("--episodes", type=int, default=1024, help="test episodes")
    ap.add_argument("--seed", type=int, default=0, help="seed of the episode stream")
    ap.add_argument("--out", default="runs/monte_carlo", help="output folder")
    ap.add_argument("--chunk-size", type=int, default=512, help="episodes per resumable chunk")
    ap.add_argument("--calibration-episodes", type=int, default=256,
                    help="episodes for the paper's alpha regression (--params paper; seed + 1000003)")
    ap.add_argument("-v", "--verbose", action="count", default=0,
                    help="more log output (-v: this job's details, -vv: every library's, JAX/MJX included)")
    ap.add_argument("--no-progress", action="store_true", help="no progress bars")
    args = ap.parse_args(argv)
    # quiet by default: this job's messages at INFO, libraries (JAX, MJX: "Using JAX default device" ...) at WARNING
    logging.basicConfig(level=logging.DEBUG if args.verbose >= 2 else logging.WARNING, format="%(message)s")
    for name in ("diffscale", "__main__"):
        logging.getLogger(name).setLevel(logging.DEBUG if args.verbose else logging.INFO)
    log = logging.getLogger("__main__")
    if not args.verbose:                 # MJX prints (not logs) "Failed to import warp" when the optional backend is absent
        import contextlib
        import io
        with contextlib.redirect_stdout(io.StringIO()):
            try:
                import mujoco.mjx  # noqa: F401
            except ImportError:
                pass
    from diffscale import montecarlo
    from diffscale.config import ConfigError, load_scenarios
    try:
        if args.episodes < 1:
            raise ConfigError(f"--episodes = {args.episodes}: expected >= 1")
        if args.chunk_size < 1:
            raise ConfigError(f"--chunk-size = {args.chunk_size}: expected >= 1")
        scenario = load_scenarios(args.scenarios)
        resolved = None
        if args.params not in (None, "paper"):   # read + validate before anything is computed or written
            resolved = montecarlo.resolve_law(args.params, scenario, args.seed)
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    from tqdm import tqdm
    bar = (lambda n, desc: tqdm(total=n, unit="ep", desc=desc, disable=args.no_progress))
    t0 = time.time()
    if resolved is None:
        log.info("paper alpha calibration: %d episodes of seed %d (cached in %s/chunks)", args.calibration_episodes,
                 args.seed + montecarlo.CALIBRATION_SEED_OFFSET, args.out)
        with bar(args.calibration_episodes, "calibration") as b:
            law, info = montecarlo.resolve_law(args.params, scenario, args.seed,
                                               calibration_episodes=args.calibration_episodes,
                                               chunk_size=min(64, args.calibration_episodes), progress=b.update,
                                               cache_dir=Path(args.out) / "chunks")
        log.info("  alpha = %.4g (R2 %.3f on the calibration episodes), %s", info["calibration_alpha_fit"],
                 info["calibration_r2_zero_intercept"],
                 f"{info['calibration_wall_s']:.1f} s" if info["calibration_wall_s"] else "reused from a previous run")
    else:
        law, info = resolved
    summary = montecarlo.run_to_dir(Path(args.out), scenario, law, episodes=args.episodes, seed=args.seed,
                                    chunk_size=args.chunk_size, law_info=info, argv=sys.argv, started_at=t0,
                                    progress_factory=lambda n: bar(n, "episodes"))
    eps = summary.get("episodes_per_s")
    log.info("%d episodes, %.1f s in all (episodes %.1f s%s)", summary["episodes"], summary["wall_s"],
             summary["episodes_wall_s"], f", {eps:.1f} episodes/s" if eps else ": all chunks reused")
    for k in ("failure_rate", "median_abs_scale_error", "mean_abs_scale_error", "p90_abs_scale_error"):
        log.info("  %-24s %.2f %%", k, 100 * summary[k])
    for k in ("alpha_fit", "r2_zero_intercept", "median_t_est_s"):
        log.info("  %-24s %.4g", k + (" (test)" if k != "median_t_est_s" else ""), summary[k])
    log.info("report: %s", Path(args.out) / "report.html")
    return 0


if __name__ == "__main__":
    sys.exit(main())
