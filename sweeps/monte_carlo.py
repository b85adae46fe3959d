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
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--params", default="paper",
                    help="tuned_params.json (diffscale.params), a law TOML, or 'paper' (default)")
    ap.add_argument("--scenarios", default=None, help="scenario TOML (default: the embedded distribution)")
    ap.add_argument("--episodes", type=int, default=1024)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="runs/monte_carlo")
    ap.add_argument("--chunk-size", type=int, default=512)
    ap.add_argument("--calibration-episodes", type=int, default=256,
                    help="episodes for the paper's alpha regression (--params paper)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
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
    t0 = time.time()
    law, info = resolved or montecarlo.resolve_law(args.params, scenario, args.seed,
                                                   calibration_episodes=args.calibration_episodes)
    if "alpha_fit" in info:
        logging.info("paper alpha calibration: alpha = %.4g (R2 %.3f) on %d episodes", info["alpha_fit"],
                     info["r2_zero_intercept"], info["calibration_episodes"])
    summary = montecarlo.run_to_dir(Path(args.out), scenario, law, episodes=args.episodes, seed=args.seed,
                                    chunk_size=args.chunk_size, law_info=info, argv=sys.argv,
                                    progress_factory=lambda n: tqdm(total=n, unit="ep", desc="episodes"))
    eps = summary.get("episodes_per_s")
    logging.info("%d episodes, %.1f s total%s", summary["episodes"], time.time() - t0,
                 f", {eps:.1f} episodes/s" if eps else " (all chunks reused)")
    for k in ("failure_rate", "median_abs_scale_error", "mean_abs_scale_error", "p90_abs_scale_error",
              "r2_zero_intercept", "alpha_fit", "median_t_est_s"):
        logging.info("  %-24s %.4g", k, summary[k])
    logging.info("report: %s", Path(args.out) / "report.html")
    return 0


if __name__ == "__main__":
    sys.exit(main())
