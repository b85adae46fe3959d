"""quick grid: law overrides on a profile, alpha fitted (zero intercept) on the estimates; median |err|, fail."""
import sys, dataclasses, itertools, json
import numpy as np
from diffscale import config, montecarlo
prof, lawf, n = sys.argv[1], sys.argv[2], int(sys.argv[3])
grid = {}
for a in sys.argv[4:]:
    k, v = a.split("=")
    grid[k] = v.split(",")
sc = config.load_scenarios(prof)
base = config.load_law(lawf)
keys = list(grid)
for combo in itertools.product(*[grid[k] for k in keys]):
    law = base
    for k, v in zip(keys, combo):
        t = type(getattr(base, k))
        law = dataclasses.replace(law, **{k: t(v)})
    m = montecarlo.evaluate(sc, law, n, 11)
    ok = m["estimated"].astype(bool)
    a, r2 = montecarlo.fit_alpha(m["k_cr_est"][ok], m["scale"][ok])
    # median-calibrated alpha (what the study's calibration does approximately)
    ratio = m["k_cr_est"][ok] / m["scale"][ok]
    am = np.median(ratio) if ok.any() else np.nan
    err = np.abs(ratio / am - 1) if ok.any() else np.array([np.nan])
    errf = np.concatenate([err, np.full((~ok).sum(), 1.0)])
    print(dict(zip(keys, combo)), f"est {ok.mean():.2f} alpha_med {am:.2f} med|err| {np.median(err)*100:.1f}% "
          f"p90 {np.percentile(err,90)*100:.1f}% med_incl_fail {np.median(errf)*100:.1f}% t_est {np.nanmedian(m['t_est_s']):.1f} "
          f"peak_amp {np.nanmedian(m['peak_amp_m']):.3f}/{np.nanmax(m['peak_amp_m']):.3f} crash {m['crashed'].mean():.2f}", flush=True)
