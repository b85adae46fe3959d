#!/usr/bin/env python3
"""Batch Monte-Carlo report of the estimator law over a scenario distribution.

    python sweeps/monte_carlo.py [--params FILE.json|paper] [--scenarios FILE.toml]
                                 [--episodes N] [--seed S] [--out DIR] [--chunk-size C]
                                 [--overwrite] [--allow-code-change] [-v|-vv] [--no-progress]
                                 [--coordinator HOST:PORT --num-processes N --process-id I]

Writes DIR/episodes.csv, summary.json, fig*.png, report.html, config.json, provenance.json.
Interrupted runs resume from DIR/chunks/ when started again with the same arguments and the same code.
DIR belongs to one run (diffscale.outputs): a second writer, a folder of other arguments, or chunks of
other code are refused before anything is computed or written (exit 2, one "error:" line).
Several processes (hosts) run one job with the same arguments and their own --process-id
(diffscale.distributed): the episodes are sharded over every process's devices, the results are those of
one process with the same seed, and process 0 alone writes DIR and shows progress.
"""
import logging
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))


def main(argv=None) -> int:
    from diffscale import cli
    ap = cli.ArgumentParser(description=__doc__)          # diffscale.cli.HelpFormatter: defaults in --help
    ap.add_argument("--params", default="paper",
                    help="tuned_params.json (diffscale.params), a law TOML, or 'paper' (D_thr by mode, alpha by regression)")
    ap.add_argument("--scenarios", default=None, help="scenario TOML (default: the embedded distribution)")
    ap.add_argument("--episodes", type=cli.count(), default=1024, help="test episodes")
    ap.add_argument("--seed", type=cli.seed, default=0, help="seed of the episode stream")
    ap.add_argument("--out", default="runs/monte_carlo", help="output folder")
    ap.add_argument("--chunk-size", type=cli.count(), default=512, help="episodes per resumable chunk")
    ap.add_argument("--calibration-episodes", type=cli.count(2), default=256,
                    help="episodes for the paper's alpha regression (--params paper; seed + 1000003)")
    ap.add_argument("--overwrite", action="store_true",
                    help="--out holds another run: move it aside to OUT.old-<time> and start fresh")
    ap.add_argument("--allow-code-change", action="store_true",
                    help="reuse chunks in --out that other code computed (recorded in provenance.json)")
    ap.add_argument("-v", "--verbose", action="count", default=0,
                    help="more log output (-v: this job's details, -vv: every library's, JAX/MJX included)")
    ap.add_argument("--no-progress", action="store_true", help="no progress bars")
    from diffscale import distributed
    distributed.add_arguments(ap)
    args = ap.parse_args(argv)
    from diffscale.config import ConfigError
    try:
        cluster = distributed.resolve(args)
    except ConfigError as e:
        return cli.fail(str(e))
    try:                                 # before any JAX computation
        distributed.initialize(cluster)
    except Exception as e:  # noqa: BLE001 - JAX's errors (coordinator unreachable, timeout) as one line
        return cli.fail(f"--coordinator = {cluster.coordinator}: jax.distributed.initialize failed: {e}")
    writer = distributed.is_writer()
    argv_full = sys.argv if argv is None else ["sweeps/monte_carlo.py", *argv]
    # quiet by default: this job's messages at INFO, libraries (JAX, MJX: "Using JAX default device" ...) at WARNING
    logging.basicConfig(level=logging.DEBUG if args.verbose >= 2 else logging.WARNING, format="%(message)s")
    for name in ("diffscale", "__main__"):     # the other processes of a job: warnings only (process 0 reports)
        logging.getLogger(name).setLevel(logging.DEBUG if args.verbose else logging.INFO if writer else logging.WARNING)
    log = logging.getLogger("__main__")
    if not args.verbose:                 # MJX prints (not logs) "Failed to import warp" when the optional backend is absent
        import contextlib
        import io
        with contextlib.redirect_stdout(io.StringIO()):
            try:
                import mujoco.mjx  # noqa: F401
            except ImportError:
                pass
    from diffscale import montecarlo, outputs
    from diffscale.config import load_scenarios, to_dict
    try:
        if cluster is None:              # several processes: process 0's claim checks it, for every process
            outputs.check_writable(args.out)
        scenario = load_scenarios(args.scenarios)
        resolved = None
        if args.params not in (None, "paper"):   # read + validate before anything is computed or written
            resolved = montecarlo.resolve_law(args.params, scenario, args.seed)
        # the run's inputs (the paper law is derived from them): claim --out before the α calibration
        law_in = ({"law": to_dict(resolved[0]), **{k: v for k, v in resolved[1].items() if k != "params_file"}}
                  if resolved else {"paper": True, "calibration_episodes": args.calibration_episodes})
        run = distributed.claim(args.out, "monte_carlo", {"scenarios": scenario.to_dict(), "params": law_in,
                                                      "episodes": args.episodes, "seed": args.seed,
                                                      "chunk_size": args.chunk_size},
                            overwrite=args.overwrite, allow_code_change=args.allow_code_change, argv=argv_full)
    except ConfigError as e:
        return cli.fail(str(e))
    if run.moved_aside:
        log.info("moved the previous contents of %s aside to %s", args.out, run.moved_aside)
    from tqdm import tqdm
    bar = (lambda n, desc: tqdm(total=n, unit="ep", desc=desc, disable=args.no_progress or not writer))
    t0 = time.time()
    with run:
        if resolved is None:
            log.info("paper alpha calibration: %d episodes of seed %d (cached in %s/chunks)",
                     args.calibration_episodes, args.seed + montecarlo.CALIBRATION_SEED_OFFSET, args.out)
            with bar(args.calibration_episodes, "calibration") as b:
                law, info = montecarlo.resolve_law(args.params, scenario, args.seed,
                                                   calibration_episodes=args.calibration_episodes,
                                                   chunk_size=min(64, args.calibration_episodes), progress=b.update,
                                                   cache_dir=Path(args.out) / "chunks", run_key=run.run_key)
            log.info("  alpha = %.4g (R2 %.3f on the calibration episodes), %s", info["calibration_alpha_fit"],
                     info["calibration_r2_zero_intercept"],
                     f"{info['calibration_wall_s']:.1f} s" if info["calibration_wall_s"] else "reused from a previous run")
        else:
            law, info = resolved
        summary = montecarlo.run_to_dir(Path(args.out), scenario, law, episodes=args.episodes, seed=args.seed,
                                        chunk_size=args.chunk_size, law_info=info, argv=argv_full, run=run,
                                        started_at=t0, progress_factory=lambda n: bar(n, "episodes"))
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
