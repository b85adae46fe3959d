"""The default (cpu) tuning on a profile with train_duration_s overridden. python tune_td.py PROFILE OUT SEED TRAIN_S"""
import dataclasses, sys
from diffscale import config, tune
prof, out, seed, td = sys.argv[1], sys.argv[2], int(sys.argv[3]), float(sys.argv[4])
sc = config.load_scenarios(prof)
base = config.load_profile_law(prof) or config.LawConfig()
base = dataclasses.replace(base, noise_floor_gain=0.0, detector="mean_abs")
tc = dataclasses.replace(tune.PRESETS["cpu"], seed=seed, train_duration_s=td, tuned=config.PAPER_TUNABLE)
res = tune.run(sc, tc, out, base=base, resume=True, progress=False, argv=sys.argv)
from diffscale.tune_report import markdown_table
print(markdown_table(res["summaries"])); print("ship", res["ship"], res["summaries"][res["ship"]]["params"])
