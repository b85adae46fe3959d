#!/usr/bin/env python3
"""Batch Monte-Carlo report of the estimator law over a scenario distribution.

    python sweeps/monte_carlo.py [--params FILE.json|paper] [--scenarios FILE.toml]
                                 [--episodes N] [--seed S] [--out DIR] [--chunk-size C]
                                 [--overwrite] [--allow-code-change]

Writes DIR/episodes.csv, summary.json, fig*.png, report.html, config.json, provenance.json.
Interrupted runs resume from DIR/chunks/ when started again with the same arguments and the same code.
DIR belongs to one run (diffscale.outputs): a second writer, a folder of other arguments, or chunks of
other code are refused before anything is computed or written (exit 2, one "error:" line).
"""
import argparse
import logging
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))


def main(argv=None) -> int:
    from diffscale import cli
    ap = cli.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--params", default="paper",
                    help="tuned_params.json (diffscale.params), a law TOML, or 'paper' (default)")
    ap.add_argument("--scenarios", default=None, help="scenario TOML (default: the embedded distribution)")
    ap.add_argument("--episodes", type=cli.count(), default=1024)
    ap.add_argument("--seed", type=cli.seed, default=0)
    ap.add_argument("--out", default="runs/monte_carlo")
    ap.add_argument("--chunk-size", type=cli.count(), default=512)
    ap.add_argument("--calibration-episodes", type=cli.count(2), default=256,
                    help="episodes for the paper's alpha regression (--params paper)")
    ap.add_argument("--overwrite", action="store_true",
                    help="--out holds another run: move it aside to OUT.old-<time> and start fresh")
    ap.add_argument("--allow-code-change", action="store_true",
                    help="reuse chunks in --out that other code computed (recorded in provenance.json)")
    args = ap.parse_args(argv)
    argv_full = sys.argv if argv is None else ["sweeps/monte_carlo.py", *argv]
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    from diffscale import montecarlo, outputs
    from diffscale.config import ConfigError, load_scenarios, to_dict
    try:
        outputs.check_writable(args.out)
        scenario = load_scenarios(args.scenarios)
        resolved = None
        if args.params not in (None, "paper"):   # read + validate before anything is computed or written
            resolved = montecarlo.resolve_law(args.params, scenario, args.seed)
        # the run's inputs (the paper law is derived from them): claim --out before the α calibration
        law_in = ({"law": to_dict(resolved[0]), **{k: v for k, v in resolved[1].items() if k != "params_file"}}
                  if resolved else {"paper": True, "calibration_episodes": args.calibration_episodes})
        run = outputs.claim(args.out, "monte_carlo", {"scenarios": scenario.to_dict(), "params": law_in,
                                                      "episodes": args.episodes, "seed": args.seed,
                                                      "chunk_size": args.chunk_size},
                            overwrite=args.overwrite, allow_code_change=args.allow_code_change, argv=argv_full)
    except ConfigError as e:
        return cli.fail(str(e))
    if run.moved_aside:
        logging.info("moved the previous contents of %s aside to %s", args.out, run.moved_aside)
    from tqdm import tqdm
    t0 = time.time()
    with run:
        law, info = resolved or montecarlo.resolve_law(args.params, scenario, args.seed,
                                                       calibration_episodes=args.calibration_episodes)
        if "alpha_fit" in info:
            logging.info("paper alpha calibration: alpha = %.4g (R2 %.3f) on %d episodes", info["alpha_fit"],
                         info["r2_zero_intercept"], info["calibration_episodes"])
        summary = montecarlo.run_to_dir(Path(args.out), scenario, law, episodes=args.episodes, seed=args.seed,
                                        chunk_size=args.chunk_size, law_info=info, argv=argv_full, run=run,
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
