"""Tune the estimator law's D_thr, P, α (and K0, decrease rate) by gradient descent through MJX rollouts.

    python sweeps/tune_thresholds.py [--scenarios FILE.toml|nominal] [--episodes N] [--iterations K] [--seed S]
                                     [--out DIR] [--resume] [--overwrite] [--allow-code-change]
                                     [--preset cpu|gpu] [--alpha-model constant|delay]
                                     [--coordinator HOST:PORT --num-processes N --process-id I]

Compares against the paper's defaults, random search and CMA-ES at the same rollout budget and evaluates
every method with the hard law on the same held-out episodes. Writes ``DIR/tuned_params.json`` (the
``diffscale.params`` document: ``read_tuned``; ``sweeps/monte_carlo.py --params``, ``python -m deploy.freeze``;
with the delay model, the tuned multiplier is ``alpha_factor`` and α(N) = alpha_factor·α_0(N)),
``history.csv``, ``report.html``, ``summary.json``, ``timings.json``, ``config.json`` + ``provenance.json``;
``DIR/state/`` holds the
checkpoints that ``--resume`` continues from. ``DIR`` belongs to one run (``diffscale.outputs``): a second
writer, a folder of another run, or ``--resume`` after a code change is refused before anything is written
(exit 2, one ``error:`` line); ``--overwrite`` moves the old run aside. The default distribution is the flight
envelope ``sweeps/scenarios/envelope.toml`` (λ 0.2–8, 2–8 ticks, walls 1.5–10 m, VO noise 0.01–0.05 m/s at 2 m,
wind, gusts, tracking losses) with its ``[law]`` structure. The default (``--preset cpu``) finishes in about
15 minutes on a 2-core CPU; ``--preset gpu`` runs thousands of episodes on one GPU. Several processes
(hosts) run one job with the same arguments and their own ``--process-id`` (``diffscale.distributed``): the
hard-law evaluations are sharded over every process's devices and process 0 alone writes ``DIR``.
"""
from __future__ import annotations

import dataclasses
import os
import sys
from pathlib import Path


#: the main job's default distribution: a realistic flight envelope (issue 13), so the shipped law holds outside one
#: vehicle's fixtures; ``--scenarios nominal`` is the narrower built-in ScenarioConfig()
ENVELOPE = Path(__file__).resolve().parent / "scenarios" / "envelope.toml"
NOMINAL = "nominal"


def parse_args(argv):
    from diffscale import cli, tune
    p = cli.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--scenarios", help="scenario TOML (default: the flight envelope sweeps/scenarios/envelope.toml "
                                       "with its [law]; 'nominal': the narrower built-in distribution, "
                                       "diffscale.config.ScenarioConfig())")
    p.add_argument("--law", help="base law parameters (JSON/TOML; structural W, n, timeout... come from here); "
                                 "default: the [law] table of --scenarios, else LawConfig's defaults")
    p.add_argument("--preset", choices=tuple(tune.PRESETS), default="cpu",
                   help="cpu: about 15 min on 2 cores; gpu: thousands of episodes on one GPU; gpu_x10: ten "
                        "times gpu's training budget (default: cpu)")
    p.add_argument("--episodes", type=cli.count(), help="training episodes per gradient iteration (default: the "
                                                         "preset's, cpu 48, gpu 1024)")
    p.add_argument("--iterations", type=cli.count(), help="gradient iterations (default: the preset's, cpu 24, gpu 30)")
    p.add_argument("--test-episodes", type=cli.count(), help="held-out test episodes, hard law (default: the "
                                                              "preset's, cpu 1024, gpu 4096)")
    p.add_argument("--val-episodes", type=cli.count(), help="validation episodes that select each method's winner "
                                                             "(default: the preset's)")
    p.add_argument("--seed", type=cli.seed, default=0, help="seed of every episode stream (train/val/test disjoint)")
    p.add_argument("--out", default="runs/tune", help="output folder")
    p.add_argument("--resume", action="store_true", help="continue an interrupted run in --out")
    p.add_argument("--overwrite", action="store_true",
                   help="--out holds another run: move it aside to OUT.old-<time> and start fresh")
    p.add_argument("--allow-code-change", action="store_true",
                   help="--resume a run whose checkpoints other code computed (recorded in provenance.json)")
    p.add_argument("--alpha-model", choices=("constant", "delay"),
                   help="α constant or α(N) = alpha_factor·α_0(N) (α_0: fixed-gain K_cr/λ); default: the preset's")
    p.add_argument("--mode", choices=("soft", "st"), help="surrogate: smooth or straight-through (default: the "
                                                            "preset's)")
    p.add_argument("--no-compare-alpha", action="store_true", help="skip the α-model comparison")
    p.add_argument("--ship", choices=("best_validation", "gradient"),
                   help="which tuned law tuned_params.json carries: the lowest validation objective among "
                        "gradient, random search and CMA-ES (default: best_validation), or always the gradient")
    p.add_argument("--detector", choices=("paper", "floor", "rms", "covariance"), default="paper",
                   help="paper: the thesis' detector, mean |u| (noise_floor_gain 0; on the envelope it ties the floor "
                        "detector once calibrated, docs/detector); floor: mean |u| less the VO noise floor "
                        "measured at K0 (noise_floor_gain tuned); rms: RMS of u less the measured noise power "
                        "(law.detector 'rms', noise_floor_gain tuned); covariance: the command's delayed covariance "
                        "at half the critical period π m / (α T_s) (law.detector 'covariance', de Croon 2016; "
                        "no noise floor)")
    p.add_argument("--calibration-episodes", type=cli.count(), metavar="N",
                   help="episodes of the α(N) / noise-correction calibration (default: the preset's, cpu 256, gpu 1024)")
    p.add_argument("--calibration-tail", type=cli.count(), metavar="N",
                   help="calibrate the noise correction on N more episodes at the scenario's top VO noise "
                        "(vo_noise_factor's upper end; own seed stream); default: none")
    p.add_argument("--calibration-quad-alpha", action="store_true",
                   help="the noise correction's rho^2 coefficient changes with ln alpha(N) (noise_bias_quad_alpha_gain)")
    p.add_argument("--amp-weight", type=float, metavar="W",
                   help="objective weight w_a of the oscillation amplitude (peak / A_ref; diffscale.tune docstring); "
                        "lower trades less accuracy for a smaller oscillation (default: ObjectiveWeights' 0.005)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("--jax-cache", default=os.environ.get("DIFFSCALE_JAX_CACHE", "~/.cache/diffscale/jax"),
                   help="persistent XLA compilation cache ('' disables)")
    from diffscale import distributed
    distributed.add_arguments(p)
    return p.parse_args(argv)


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    a = parse_args(argv)
    if a.jax_cache:
        import jax
        jax.config.update("jax_compilation_cache_dir", str(Path(a.jax_cache).expanduser()))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 2.0)
    from diffscale import config, distributed, outputs, tune
    try:
        cluster = distributed.resolve(a)
    except config.ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    try:                                   # before any JAX computation
        distributed.initialize(cluster)
    except Exception as e:  # noqa: BLE001 - JAX's errors (coordinator unreachable, timeout) as one line
        print(f"error: --coordinator = {cluster.coordinator}: jax.distributed.initialize failed: "
              f"{' '.join(str(e).split())}", file=sys.stderr)
        return 2
    writer = distributed.is_writer()       # process 0 reports; the others are silent
    try:
        if cluster is None:                # several processes: process 0's claim checks it, for every process
            outputs.check_writable(a.out)
        scen_file = None if a.scenarios == NOMINAL else (a.scenarios or str(ENVELOPE))
        scenario = config.load_scenarios(scen_file)
        # base law: --law, else the scenario file's [law] table (a vehicle profile's law structure), else defaults
        base = config.load_law(a.law) if a.law else (config.load_profile_law(scen_file) or config.LawConfig())
        over = {k: v for k, v in (("episodes", a.episodes), ("iterations", a.iterations),
                                   ("test_episodes", a.test_episodes), ("val_episodes", a.val_episodes),
                                   ("alpha_model", a.alpha_model), ("surrogate_mode", a.mode),
                                   ("ship", a.ship), ("calibration_episodes", a.calibration_episodes),
                                   ("calibration_tail_episodes", a.calibration_tail))
                if v is not None}
        if a.calibration_quad_alpha:
            over["calibration_quad_alpha"] = True
        over["seed"] = a.seed
        no_floor = a.detector in ("paper", "covariance")     # the covariance needs no noise floor
        over["tuned"] = config.PAPER_TUNABLE if no_floor else config.TUNABLE
        if no_floor and base.noise_floor_gain != 0:
            base = dataclasses.replace(base, noise_floor_gain=0.0)
        base = dataclasses.replace(base, detector=a.detector if a.detector in ("rms", "covariance") else "mean_abs")
        if a.no_compare_alpha:
            over["compare_alpha_models"] = False
        # objective weights: the preset's, the scenario file's [objective] table (a vehicle profile's), --amp-weight
        weights = tune.weights_with(tune.PRESETS[a.preset].weights, config.load_profile_objective(scen_file),
                                    f"{scen_file}: objective")
        if a.amp_weight is not None:            # ObjectiveWeights names a bad value (weights.amp = ...)
            weights = dataclasses.replace(weights, amp=a.amp_weight)
        if weights != tune.PRESETS[a.preset].weights:
            over["weights"] = weights
        tc = dataclasses.replace(tune.PRESETS[a.preset], **over)
    except (config.ConfigError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    out = Path(a.out)
    try:
        res = tune.run(scenario, tc, out, base=base, resume=a.resume, overwrite=a.overwrite,
                       allow_code_change=a.allow_code_change, argv=["sweeps/tune_thresholds.py", *argv],
                       progress=not a.no_progress and writer, **({} if writer else {"log": lambda s: None}))
    except outputs.OutputError as e:          # the folder is in use or holds another run: nothing was written
        print(f"error: {e}", file=sys.stderr)
        return 2
    distributed.share(None)                   # the others wait for process 0's report, then all exit together
    if not writer:
        return 0
    from diffscale.tune_report import markdown_table
    print(markdown_table(res["summaries"]))
    # natural parameter names (diffscale.tune.Space.labels): the delay model's multiplier is alpha_factor
    ship = res["ship"]
    print(f"tuned ({ship}, shipped in tuned_params.json): "
          + ", ".join(f"{k} = {v:.4g}" for k, v in res["summaries"][ship]["params"].items()))
    t = res["timings"]
    print(f"wall {t['wall_s']:.0f} s (tuned params after {t['wall_to_tuned_params_s']:.0f} s), "
          f"{t['episodes_per_s']:.1f} episodes/s; wrote {out / 'tuned_params.json'}, {out / 'report.html'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
