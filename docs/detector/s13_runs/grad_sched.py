"""Gradient-only tuning at the gpu_x10 budget with another schedule (issue 13: why the gradient does not gain from
10x the batch). python .dev/h13/grad_sched.py OUT EPISODES ITERATIONS [key=value TuneConfig overrides...]"""
import dataclasses, sys
from diffscale import config, tune
out, ep, it = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
over = {}
for kv in sys.argv[4:]:
    k, v = kv.split("=")
    over[k] = type(getattr(tune.PRESETS["gpu_x10"], k))(v)
scen = "sweeps/scenarios/envelope.toml"
sc = config.load_scenarios(scen)
base = config.load_profile_law(scen) or config.LawConfig()
base = dataclasses.replace(base, noise_floor_gain=0.0, detector="mean_abs")
tc = dataclasses.replace(tune.PRESETS["gpu_x10"], episodes=ep, iterations=it, baselines=("paper",),
                         compare_alpha_models=False, tuned=config.PAPER_TUNABLE, **over)
res = tune.run(sc, tc, out, base=base, resume=True, progress=False, argv=sys.argv)
for k, s in res["summaries"].items():
    print(k, {kk: s.get(kk) for kk in ("median_abs_scale_error", "p90_abs_scale_error", "failure_rate", "objective")})
print("timings", res["timings"]["wall_s"])
