# usage: PYTHONPATH=src:. python docs/sitl/sitl4_tools/noise_truth.py runs/sitl4/ident d2_s0 d4.5_s1 d7_s2
"""VO noise of the identification flights against ground truth: position residual of vo_z vs a*true_z+b at the
capture stamp, high-passed at 0.8 Hz (identify's band edge); velocity: VO velocity vs the VO's own filter run on
lambda*true positions at the same stamps (removes the filter's lag, as identify does with its model)."""
import sys, pandas as pd, numpy as np
from scipy.signal import butter, sosfiltfilt
from deploy.ident_fit import _kf_velocity, robust_sigma
root = sys.argv[1]
for d in sys.argv[2:]:
    f = pd.read_csv(f'{root}/flights/{d}/flight_log.csv')
    a = f[(f.flight_mode == 'adapt') & (f.frame_new == 1) & (f.vo_ok == 1)]
    t = a.frame_t_s.values
    tz = np.interp(t, f.t_s.values, f.true_z_m.values)
    z, vz = a.vo_z.values, a.vo_vz.values
    A = np.c_[tz, np.ones_like(tz)]; c = np.linalg.lstsq(A, z, rcond=None)[0]; lam = c[0]
    vkf = _kf_velocity(lam * tz, t, 10.0, 0.002)
    m = (t > t[0] + 2.5) & (t < t[-1] - 1)
    sos = butter(2, 0.8, 'hp', fs=30, output='sos')
    rp = sosfiltfilt(sos, (z - A @ c)[m]) / lam
    rv = sosfiltfilt(sos, (vz - vkf)[m]) / lam
    print(f'{d}: VO gain {lam:.4f}  sigma_p {robust_sigma(rp)*1e6:.2f} um (std {np.std(rp)*1e6:.2f})  '
          f'sigma_v {robust_sigma(rv)*1e3:.3f} mm/s (std {np.std(rv)*1e3:.3f})  n {m.sum()}')
