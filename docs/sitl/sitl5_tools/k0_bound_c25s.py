"""α_0(N) for N 9..11 on the 25/100 sliding chain's profile with the thrust band floor at 2 vs 0.5 Hz, and the tuning's
k0 bound (smallest_critical_gain = min α_0(N) · λ_min, before alpha_table's pooling)."""
import numpy as np
import diffscale.twin as T
from diffscale.config import load_scenarios
sc = load_scenarios("docs/sitl/heldout_cam25_c25s_vehicle_profile.toml"); N = np.arange(9, 12)
for lo in (2.0, 0.5):
    T.GROWTH_BAND_HZ["thrust"] = (lo, 45.0)
    a = T.critical_gain_ratio(sc, np.ones(3), N, np.full(3, 4.0))
    print(f"floor {lo:g} Hz: alpha_0(9..11) =", " ".join(f"{x:.3f}" for x in a), f"k0 bound {a.min() * sc.scale[0]:.3f}", flush=True)
