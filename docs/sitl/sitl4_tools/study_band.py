"""The study's fixed-gain K_cr/λ (λ 1, 4 m) with the thrust growth-fit band's floor at BAND_LO Hz (default 2):
usage: study_band.py LO PROFILE|fps/ms ..."""
import sys, argparse, numpy as np
import diffscale.twin as T
from deploy.twin import study_scenario
from diffscale.config import load_scenarios
lo = float(sys.argv[1]); T.GROWTH_BAND_HZ["thrust"] = (lo, 45.0)
for spec in sys.argv[2:]:
    if '/' in spec and not spec.endswith('.toml'):
        fps, ms = (float(x) for x in spec.split('/'))
        sc = study_scenario(argparse.Namespace(profile=None, sim_camera_latency_ms=ms, sim_camera_fps=fps, rate_hz=100.0, control='thrust'))
    else:
        sc = load_scenarios(spec)
    n = int(round(0.5 * (sc.delay_steps[0] + sc.delay_steps[1])))
    r = T.critical_gain_ratio(sc, np.array([1.0]), n, np.array([4.0]))
    print(f'band floor {lo:g} Hz, {spec} (N {n}): study K_cr/λ {r[0]:.3f}', flush=True)
