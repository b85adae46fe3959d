"""α_0(N) = K_cr/λ (λ 1 @ 4 m, noise off, before alpha_table's pooling) for N = 0..14 with the thrust growth-band
floor at 2 Hz (before sitl5) vs 0.5 Hz (sitl5), on the envelope law's scenario (deploy/estimator_default.json's
tuning scenario) and the shipped 30/50 SITL profile. usage: alpha0_floors.py [envelope|sitl]..."""
import json, sys
import numpy as np
import diffscale.twin as T
from diffscale.config import load_scenarios, scenarios_from_dict

def scenario(name):
    if name == "envelope":
        d = dict(json.load(open("deploy/calibration/envelope_tuned_params.json"))["scenario"])
        veh = dict(d.pop("vehicle_overrides") or {})
        if d.get("vo_noise") is None:
            d.pop("vo_noise", None)
        return scenarios_from_dict({"scenarios": d, **({"vehicle": veh} if veh else {})})
    return load_scenarios("deploy/calibration/sitl_vehicle_profile.toml")

N = np.arange(15)
for name in sys.argv[1:]:
    sc = scenario(name)
    res = {}
    for lo in (2.0, 0.5):
        T.GROWTH_BAND_HZ["thrust"] = (lo, 45.0)
        res[lo] = T.critical_gain_ratio(sc, np.ones(15), N, np.full(15, 4.0))
        print(f"{name} floor {lo:g} Hz:", " ".join(f"{x:.3f}" for x in res[lo]), flush=True)
    print(f"{name} ratio 0.5/2:", " ".join(f"{x:.3f}" for x in res[0.5] / res[2.0]), flush=True)
