# inputs: runs/sitl4/f25_7576 (sitl_eval of docs/sitl/heldout_cam25_c25s_artifact.json, seed 7576, 25/100) and runs/sitl4/mc25 (monte_carlo on that profile at N = 10)
"""Vertical excitation while the law rises below K_cr: mean and std of the true vertical velocity (mm/s) and
its std band-passed at 1-3 Hz (the critical mode), SITL flight logs vs study traces (25/100 sliding chain)."""
import pandas as pd, numpy as np, json
from scipy.signal import butter, sosfiltfilt
sos = butter(2, [1.0, 3.0], 'bp', fs=100, output='sos')
def ex(k, vz, ph, kcr):
    r = k / kcr; m = (ph == 0) & (r >= 0.5) & (r < 1.0)
    vb = sosfiltfilt(sos, vz)
    return np.mean(vz[m]) * 1e3, np.std(vz[m]) * 1e3, np.std(vb[m]) * 1e3
fl = json.load(open('runs/sitl4/f25_7576/flights.json'))['flights']
S = []
for f in fl:
    d = f"runs/sitl4/f25_7576/lam{f['scale_requested']:g}_d{f['scene_distance_m']:g}_s7576"
    g = pd.read_csv(d + '/flight_log.csv'); g = g[g.phase.notna()]
    S.append(ex(g.k.values, g.true_vz_mps.values, g.phase.values, 3.469 * f['scale_true']))
    print('SITL λ %g @ %g m: mean %.3f std %.3f band %.3f' % (f['scale_requested'], f['scene_distance_m'], *S[-1]))
z = np.load('runs/sitl4/mc25/chunks/0342cc4e8b161798_traces_8.npz'); T = []
for i in range(8):
    T.append(ex(z['k'][i], z['vz_mps'][i], z['phase'][i], 3.419 * float(z['scale'][i])))
    print('study λ %.2f @ %.1f m: mean %.3f std %.3f band %.3f' % (z['scale'][i], z['scene_distance_m'][i], *T[-1]))
print('median SITL', np.round(np.median(S, 0), 3), 'study', np.round(np.median(T, 0), 3))

# the law's D (mean |K v_vo| / m over W ticks, in d_thr) while rising at K/K_cr in [0.5, 1): offset vs oscillation
import sys; sys.path.insert(0, __import__('os').path.dirname(__file__)); from fall_stats import dslide, D_THR, M
def dstat(k, vvo, ph, kcr):
    D = dslide(k, vvo); r = k / kcr; m = (ph == 0) & (r >= 0.5) & (r < 1.0) & np.isfinite(D)
    dc = np.abs(np.convolve(k * vvo, np.ones(50) / 50, 'same')) / M      # |mean u| / m: the steady part
    return np.median(D[m]) / D_THR, np.median(dc[m]) / D_THR
print('D / d_thr while rising below K_cr (median; and its steady |mean u|/m part)')
for f in fl:
    d = f"runs/sitl4/f25_7576/lam{f['scale_requested']:g}_d{f['scene_distance_m']:g}_s7576"
    g = pd.read_csv(d + '/flight_log.csv'); g = g[g.phase.notna()]
    print('SITL λ %g @ %g m: D %.3f, steady %.3f' % (f['scale_requested'], f['scene_distance_m'], *dstat(g.k.values, g.vo_vz.values, g.phase.values, 3.469 * f['scale_true'])))
for i in range(8):
    if np.isnan(T[i][0]): continue
    print('study λ %.2f @ %.1f m: D %.3f, steady %.3f' % (z['scale'][i], z['scene_distance_m'][i], *dstat(z['k'][i], z['vz_vo'][i], z['phase'][i], 3.419 * float(z['scale'][i]))))
