"""The study's fixed-gain α_0(N) = K_cr/λ (λ 1, 4 m) for N = 0..14 on a profile, growth-band floor 2 vs 0.5 Hz."""
import sys, numpy as np
import diffscale.twin as T
from diffscale.config import load_scenarios
sc = load_scenarios(sys.argv[1]); N = np.arange(15)
res = {}
for lo in (2.0, 0.5):
    T.GROWTH_BAND_HZ["thrust"] = (lo, 45.0)
    res[lo] = T.critical_gain_ratio(sc, np.ones(15), N, np.full(15, 4.0))
    print(f'floor {lo:g} Hz:', ' '.join(f'{x:.3f}' for x in res[lo]), flush=True)
print('ratio 0.5/2:', ' '.join(f'{x:.3f}' for x in res[0.5] / res[2.0]))
