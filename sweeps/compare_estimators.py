#!/usr/bin/env python3
"""Every scale estimator on the same episodes: the stability law, the altimeter ML scale (Engel et al. 2012)
and the inertial Kalman filter (issue 18).

    python sweeps/compare_estimators.py [--scenarios F.toml] [--episodes N] [--seed S] --out DIR
                                        [--stability-params FILE|paper] [--excitations oscillation,hover,maneuver]

The scenario file's [imu] / [altimeter] tables (diffscale.sensor_config) give the sensor grades; absent
tables mean the defaults (consumer-to-tactical accelerometer, sonar). Writes DIR/summary.json
(estimators: {name: {median_abs_scale_error, p90_abs_scale_error, failure_rate, median_t_est_s, ...,
by_excitation}}), episodes.csv, report.html with figures, config.json and provenance.json (git revision).
Same seed, same numbers.

The stability row flies the shipped robust law by default (deploy/calibration/envelope_tuned_params.json: the
envelope tuning with its delay-aware alpha(N), each episode using the alpha of its own delay); --stability-params
paper flies the paper's parameters with alpha calibrated on another seed (the first comparison's row).
"""
import logging
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))
ENVELOPE_LAW = Path(__file__).resolve().parents[1] / "deploy" / "calibration" / "envelope_tuned_params.json"


def main(argv=None) -> int:
    from diffscale import cli
    ap = cli.ArgumentParser(description=__doc__)
    ap.add_argument("--scenarios", default=None, help="scenario TOML (default: the embedded distribution)")
    ap.add_argument("--stability-params", "--params", dest="params", default=str(ENVELOPE_LAW),
                    help="the stability law: a tuned_params.json or law TOML (default: the shipped envelope law, "
                         "deploy/calibration/envelope_tuned_params.json), or 'paper' (the paper's parameters, alpha "
                         "calibrated on another seed)")
    ap.add_argument("--episodes", type=cli.count(), default=128, help="episodes per excitation")
    ap.add_argument("--seed", type=cli.seed, default=0, help="seed of the episode stream")
    ap.add_argument("--out", required=True, help="output folder")
    ap.add_argument("--excitations", default="oscillation,hover,maneuver", help="comma-separated excitations")
    ap.add_argument("--maneuver-accel-mps2", type=cli.number(0.0, lo_open=True), default=1.0,
                    help="amplitude of the 'maneuver' excitation's vertical acceleration")
    ap.add_argument("--chunk-size", type=cli.count(), default=128, help="episodes per compiled batch")
    ap.add_argument("--calibration-episodes", type=cli.count(2), default=128,
                    help="episodes for the paper's alpha regression (--params paper)")
    ap.add_argument("--overwrite", action="store_true", help="--out holds another run: move it aside")
    ap.add_argument("-v", "--verbose", action="count", default=0, help="more log output")
    ap.add_argument("--no-progress", action="store_true", help="no progress bars")
    args = ap.parse_args(argv)
    argv_full = sys.argv if argv is None else ["sweeps/compare_estimators.py", *argv]
    logging.basicConfig(level=logging.DEBUG if args.verbose >= 2 else logging.WARNING, format="%(message)s")
    for name in ("diffscale", "__main__"):
        logging.getLogger(name).setLevel(logging.DEBUG if args.verbose else logging.INFO)
    log = logging.getLogger("__main__")
    if not args.verbose:
        import contextlib
        import io
        with contextlib.redirect_stdout(io.StringIO()):
            try:
                import mujoco.mjx  # noqa: F401
            except ImportError:
                pass
    import numpy as np
    from diffscale import compare, compare_report, montecarlo, outputs
    from diffscale import io as dio
    from diffscale.config import ConfigError, load_scenarios, to_dict
    from diffscale.sensor_config import AltimeterConfig, ImuConfig, SensorConfig, load_sensors
    try:
        outputs.check_writable(args.out)
        scenario = load_scenarios(args.scenarios)
        sens = load_sensors(args.scenarios, default=SensorConfig(imu=ImuConfig(), altimeter=AltimeterConfig()))
        if sens.imu is None and sens.altimeter is None:
            sens = SensorConfig(imu=ImuConfig(), altimeter=AltimeterConfig())
        excitations = [x.strip() for x in args.excitations.split(",") if x.strip()]
        for x in excitations:
            if x not in compare.EXCITATIONS:
                raise ConfigError(f"--excitations: {x!r}: expected some of {list(compare.EXCITATIONS)}")
        es = compare.EstimatorSettings(maneuver_accel_mps2=args.maneuver_accel_mps2)
        config = {"scenarios": scenario.to_dict(), "sensors": sens.to_dict(), "estimators": to_dict(es),
                  "params": args.params, "episodes": args.episodes, "seed": args.seed, "excitations": excitations,
                  "calibration_episodes": args.calibration_episodes}
        run = outputs.claim(args.out, "compare_estimators", config, overwrite=args.overwrite, argv=argv_full)
    except ConfigError as e:
        return cli.fail(str(e))
    from tqdm import tqdm
    t0 = time.time()
    out = Path(args.out)
    with run:
        if args.params in (None, "paper"):
            with tqdm(total=args.calibration_episodes, desc="calibration", disable=args.no_progress) as b:
                law, info = montecarlo.resolve_law("paper", scenario, args.seed,
                                                   calibration_episodes=args.calibration_episodes,
                                                   chunk_size=min(64, args.calibration_episodes), progress=b.update,
                                                   cache_dir=out / "chunks", run_key=run.run_key)
        else:
            law, info = montecarlo.resolve_law(args.params, scenario, args.seed)
        parts = []
        for x in excitations:
            with tqdm(total=args.episodes, desc=x, disable=args.no_progress) as b:
                parts.append(compare.evaluate(scenario, law, sens, es, episodes=args.episodes, seed=args.seed,
                                              excitation=x, chunk_size=args.chunk_size, progress=b.update,
                                              alpha_by_delay=info.get("alpha_by_delay")))
        res = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
        summary = compare_report.summarize(res, seed=args.seed)
        summary.update(episodes_per_excitation=args.episodes, excitations=excitations, seed=args.seed,
                       law={"alpha": law.alpha, "d_thr": law.d_thr, **{k: v for k, v in info.items()
                                                                       if k != "calibration_wall_s"}},
                       bands=compare_report.breakdown(res), wall_s=time.time() - t0)
        dio.write_csv_atomic(out / "episodes.csv", res)
        prov = dio.write_resolved_config(out, {**config, "law": to_dict(law)}, argv_full, run=run)
        summary["git_rev"] = prov["git_rev"]
        compare_report.write_report(out, res, summary, meta={"git_rev": prov["git_rev"],
                                                             "config_hash": prov["config_hash"],
                                                             "episodes per excitation": args.episodes,
                                                             "seed": args.seed},
                                    settings={**to_dict(es), "alpha": law.alpha, "d_thr": law.d_thr})
        dio.write_json_atomic(out / "summary.json", summary)
    for name, e in summary["estimators"].items():
        log.info("%-13s @%-11s median |err| %6.2f %% [%5.1f, %5.1f]  p90 %6.2f %%  failures %5.1f %%  t_est %5.1f s",
                 name, e["excitation"], 100 * e["median_abs_scale_error"], 100 * e["median_abs_scale_error_ci95"][0],
                 100 * e["median_abs_scale_error_ci95"][1], 100 * e["p90_abs_scale_error"], 100 * e["failure_rate"],
                 e["median_t_est_s"])
    log.info("report: %s (%.0f s)", out / "report.html", summary["wall_s"])
    return 0


if __name__ == "__main__":
    sys.exit(main())
