"""VO z error vs truth of flight logs, in bands; args: flight dirs."""
import sys, json, numpy as np
from scipy.signal import butter, sosfiltfilt, welch
sys.path.insert(0, '.')
from deploy.log import read_log
for d in sys.argv[1:]:
    L = read_log(d + '/flight_log.csv')
    s = json.load(open(d + '/summary.json'))
    t = L['t_s']; new = L['frame_new'] > 0; ok = L['vo_ok'] > 0
    sel = new & ok & np.isfinite(L['vo_z'])
    tf = L['frame_t_s'][sel]; zv = L['vo_z'][sel]
    zt = np.interp(tf, t, L['true_z_m'])
    # frames unique
    tf, iu = np.unique(tf, return_index=True); zv = zv[iu]; zt = zt[iu]
    lam = s.get('scale_true') or 1.0
    A = np.column_stack([zv, np.ones_like(zv)])
    c = np.linalg.lstsq(A, zt, rcond=None)[0]
    e = zt - A @ c
    fs = 1 / np.median(np.diff(tf))
    out = {}
    for lo, hi in ((0.05, 0.8), (0.8, None), (0.5, 3.0), (1.0, 2.5)):
        if hi is None:
            sos = butter(2, lo, 'highpass', fs=fs, output='sos')
        else:
            sos = butter(2, [lo, hi], 'bandpass', fs=fs, output='sos')
        out[f'{lo}-{hi}'] = np.std(sosfiltfilt(sos, e)) * 1e3
    print(d.split('/')[-1], f"fs {fs:.1f} lam_fit {c[0]:.4f} lam_sum {lam:.4f} total std {np.std(e)*1e3:.4f} mm", {k: round(v, 4) for k, v in out.items()})
