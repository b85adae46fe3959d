#!/usr/bin/env python3
"""Throughput benchmark, side by side in one process, on whatever device JAX finds.

    python sweeps/benchmark.py [--batches 1024,4096,16384,65536] [--duration-s 60]
        [--grad-batch 4096] [--rollout-batch 4096] [--devices 1,2,4] [--tune-preset cpu|gpu|gpu_x10] [--out DIR] [--quick]

Prints a table (MJX closed-loop forward at each batch size, gradient of the tuning objective with
peak device memory, mujoco.rollout on all CPU cores, a pure-JAX linear model) with ratios against
mujoco.rollout, and writes DIR/benchmark.json with device name, versions and git revision.
``--tune-preset gpu`` adds the main tuning job (``sweeps/tune_thresholds.py --preset gpu`` on its default
distribution, in this process, output under DIR/tune) as one row per phase and a whole-job row, in episodes/s.
``--devices 1,2,4`` adds a scaling table (forward at the largest batch per device count) and checks
that per-episode results agree across device counts.
``--distributed-batch B`` adds the forward row over the global mesh of every process's devices
(``forward_global``); started as several processes (``--coordinator HOST:PORT --num-processes N
--process-id I``, diffscale.distributed) the benchmark runs only that row and process 0 prints and writes.
"""
import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))


def main(argv=None) -> int:
    from diffscale.tune import PRESETS
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batches", default="1024,4096,16384,65536")
    ap.add_argument("--duration-s", type=float, default=60.0)
    ap.add_argument("--grad-batch", type=int, default=4096, help="0 skips the gradient row")
    ap.add_argument("--grad-duration-s", type=float, default=None, help="default: --duration-s")
    ap.add_argument("--remat-ticks", type=int, default=300)
    ap.add_argument("--grad-physics", default="analytic,mjx",
                    help="backward pass of the physics step, one gradient row each: analytic (diffscale.freebody), mjx")
    ap.add_argument("--rollout-batch", type=int, default=4096, help="0 skips mujoco.rollout")
    ap.add_argument("--rollout-threads", type=int, default=0, help="0 = all CPU cores")
    ap.add_argument("--linear-batch", type=int, default=65536)
    ap.add_argument("--devices", default="", help="device counts for a scaling table, e.g. 1,2,4")
    ap.add_argument("--scaling-batch-per-device", type=int, default=16384)
    ap.add_argument("--substeps", type=int, default=0, help="physics substeps per control tick (0 = vehicle default)")
    ap.add_argument("--out", default="runs/benchmark")
    ap.add_argument("--tune-preset", choices=tuple(PRESETS), default=None,
                    help="add the tuning job at this preset: episodes/s per phase and overall")
    ap.add_argument("--quick", action="store_true", help="tiny sizes (CPU smoke test)")
    ap.add_argument("--distributed-batch", type=int, default=0,
                    help="episodes of the forward row over every process's devices (0 skips; several processes: "
                         "default 1024 per device)")
    from diffscale import distributed
    from diffscale.config import ConfigError
    distributed.add_arguments(ap)
    args = ap.parse_args(argv)
    try:
        cluster = distributed.resolve(args)
    except ConfigError as e:
        ap.error(str(e))
    distributed.initialize(cluster)           # before any JAX computation
    if cluster is not None and cluster.num_processes > 1:
        return _distributed_only(args)
    grad_modes = [m for m in args.grad_physics.split(",") if m]
    bad = [m for m in grad_modes if m not in ("analytic", "mjx")]
    if bad:      # before minutes of forward rows, not after
        ap.error(f"--grad-physics: {bad[0]!r}: expected analytic and/or mjx, comma-separated")
    if args.quick:
        args.batches, args.duration_s, args.grad_batch, args.rollout_batch = "64", 2.0, 16, 64
        args.linear_batch, args.scaling_batch_per_device, args.remat_ticks = 256, 32, 50
    import numpy as np
    from diffscale import bench, io as dio
    from diffscale.config import LawConfig
    import jax
    law = LawConfig(alpha=10.0)
    sc = bench.scenario_for(args.duration_s)
    veh = bench.vehicle_with_substeps(sc, args.substeps)
    info = bench.device_info()
    print(f"device: {info['device_kind']} x{info['device_count']} ({info['platform']}), jax {info['jax']}, "
          f"mujoco {info['mujoco']}, {info['cpu_count']} CPU cores", flush=True)
    rows = []
    for b in [int(x) for x in args.batches.split(",") if x]:
        r = bench.mjx_forward(sc, law, b, devices=jax.devices()[:1], vehicle=veh)
        r.pop("out")
        rows.append(r)
        print(f"  forward batch {b}: {r['env_steps_per_s'] / 1e6:.1f} M env-steps/s (compile {r['compile_s']:.1f} s)",
              flush=True)
    if args.grad_batch:
        gsc = bench.scenario_for(args.grad_duration_s or args.duration_s)
        for mode in grad_modes:
            r = bench.mjx_gradient(gsc, law, args.grad_batch, remat_ticks=args.remat_ticks, vehicle=veh,
                                   physics_grad=mode)
            rows.append(r)
            print(f"  gradient ({mode} physics backward) batch {args.grad_batch}: {r['run_s']:.2f} s, peak "
                  f"{(r['peak_bytes'] or 0) / 2**30:.2f} GiB (compiled {(r['compiled_bytes'] or 0) / 2**30:.2f} GiB), "
                  f"J {r['objective']:.6g}", flush=True)
    ref = None
    if args.rollout_batch:
        r = bench.mujoco_rollout(veh, args.rollout_batch, sc.n_steps,
                                 nthread=args.rollout_threads or None)
        rows.append(r)
        ref = r["env_steps_per_s"]
    if args.linear_batch:
        rows.append(bench.linear_jax(veh.mass_kg, veh.ctrl_dt_s, args.linear_batch, sc.n_steps))
    if args.distributed_batch:
        rows.append(_global_row(sc, law, veh, args.distributed_batch))
    if args.tune_preset:
        rows += _tune_rows(args.tune_preset, Path(args.out) / "tune", quick=args.quick)
    print()
    print(bench.format_table(rows, ref))
    scaling = []
    if args.devices:
        counts = [int(x) for x in args.devices.split(",") if x and int(x) <= jax.device_count()]
        base_out = None
        for nd in counts:
            b = args.scaling_batch_per_device * nd
            r = bench.mjx_forward(sc, law, b, devices=jax.devices()[:nd], vehicle=veh)
            out = r.pop("out")
            if base_out is None:
                base_out, base_rate, base_n = out, r["episodes_per_s"], nd
            n = min(len(base_out["scale"]), len(out["scale"]))
            same = all(np.allclose(base_out[k][:n], out[k][:n], rtol=1e-5, atol=1e-7, equal_nan=True)
                       for k in out)
            r["efficiency"] = r["episodes_per_s"] / (base_rate * nd / base_n)
            r["per_episode_results_match"] = bool(same)
            scaling.append(r)
        print()
        print(f"{'devices':>8}{'batch':>9}{'episodes/s':>12}{'Menv-steps/s':>14}{'efficiency':>12}{'same results':>14}")
        for r in scaling:
            print(f"{r['devices']:>8}{r['batch']:>9}{r['episodes_per_s']:>12.1f}{r['env_steps_per_s'] / 1e6:>14.1f}"
                  f"{100 * r['efficiency']:>11.1f}%{str(r['per_episode_results_match']):>14}")
    out = Path(args.out)
    dio.write_json_atomic(out / "benchmark.json", {"device": info, "git_rev": dio.git_rev(), "rows": rows,
                                                   "scaling": scaling, "args": vars(args),
                                                   "reference_env_steps_per_s": ref})
    print(f"\nwrote {out / 'benchmark.json'}")
    return 0


def _global_row(sc, law, veh, batch: int) -> dict:
    """The forward pass over every device of every process (diffscale.distributed's global mesh)."""
    import jax
    from diffscale import bench
    r = bench.mjx_forward(sc, law, batch, devices=jax.devices(), vehicle=veh)
    r.pop("out")
    r.update(row="forward_global", processes=jax.process_count())
    return r


def _tune_rows(preset: str, out: Path, *, quick: bool = False) -> list[dict]:
    """The main tuning job at ``preset`` on its default distribution, run here: one row per phase of its
    ``timings.json`` (``tune:<phase>``) and one for the whole job (``tune:job``), in episodes/s of simulated
    hard-law and surrogate rollouts (env-steps are not comparable: phases use different episode lengths)."""
    import jax
    from diffscale import config, tune
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from tune_thresholds import ENVELOPE
    scenario = config.load_scenarios(str(ENVELOPE))
    base = config.load_profile_law(str(ENVELOPE)) or config.LawConfig()
    tc = tune.PRESETS[preset]
    if quick:       # a smoke test of the row, not a measurement
        scenario = config.ScenarioConfig(duration_s=3.0)
        base = config.LawConfig(alpha=10.0, window_samples=10, n_windows=2, n_windows_stable=2, timeout_s=3.0)
        tc = tune.SMOKE
    res = tune.run(scenario, tc, out, base=base, overwrite=True, progress=False, report=False, log=lambda s: None)
    t = res["timings"]
    nd = len(jax.devices())
    rows = [{"row": f"tune:{k}", "batch": float("nan"), "devices": nd, "run_s": v["wall_s"],
             "env_steps_per_s": float("nan"), "episodes_per_s": v["episodes_per_s"], "episodes": v["episodes"]}
            for k, v in t["phases"].items()]
    n = sum(t["episodes_simulated_this_process"].values())
    rows.append({"row": "tune:job", "batch": float("nan"), "devices": nd, "run_s": t["wall_s"],
                 "env_steps_per_s": float("nan"), "episodes_per_s": t["episodes_per_s"], "episodes": n,
                 "preset": preset, "shipped": res["ship"],
                 "shipped_test_median_abs_error": res["summaries"][res["ship"]]["median_abs_scale_error"]})
    return rows


def _distributed_only(args) -> int:
    """Several processes: the global-mesh forward row alone, reported by process 0."""
    import jax
    from diffscale import bench, distributed, io as dio
    from diffscale.config import LawConfig
    sc = bench.scenario_for(args.duration_s)
    veh = bench.vehicle_with_substeps(sc, args.substeps)
    r = _global_row(sc, LawConfig(alpha=10.0), veh, args.distributed_batch or 1024 * jax.device_count())
    if distributed.is_writer():
        info = bench.device_info()
        print(f"device: {info['device_kind']} x{info['device_count']} over {r['processes']} processes "
              f"({info['platform']}), jax {info['jax']}, {info['cpu_count']} CPU cores on process 0")
        print(bench.format_table([r], None))
        out = Path(args.out)
        dio.write_json_atomic(out / "benchmark.json", {"device": info, "git_rev": dio.git_rev(), "rows": [r],
                                                       "scaling": [], "args": vars(args),
                                                       "reference_env_steps_per_s": None})
        print(f"\nwrote {out / 'benchmark.json'}")
    distributed.share(None)
    return 0


if __name__ == "__main__":
    sys.exit(main())
