"""The study's fixed-gain K_cr/λ (diffscale.twin.critical_gain_ratio, as deploy.twin) on a profile with the
vehicle overrides replaced, one point (λ 1, 4 m) at the profile's nominal delay."""
import sys, dataclasses, numpy as np
from diffscale.config import load_scenarios
from diffscale.twin import critical_gain_ratio
sc = load_scenarios(sys.argv[1])
n = int(round(0.5 * (sc.delay_steps[0] + sc.delay_steps[1])))
for spec in sys.argv[2:]:
    ov = dict(sc.vehicle_overrides or {})
    for kv in spec.split(','):
        if kv:
            k, v = kv.split('='); ov[k] = float(v)
    s2 = dataclasses.replace(sc, vehicle_overrides=tuple(sorted(ov.items())))
    r = critical_gain_ratio(s2, np.array([1.0]), n, np.array([4.0]))
    print(f'{spec or "profile as is"}: overrides {ov} N {n}: K_cr/λ {r[0]:.3f}', flush=True)
