"""Per flight: what the velocity-mode detector sees before the first detection: mean |e| = mean|u|/K (metric x λ),
and of the VO position error (VO·λ_map − truth at capture) in the same ticks."""
import sys, json, numpy as np
sys.path.insert(0, '.')
from deploy.log import read_log
for d in sys.argv[1:]:
    try:
        L = read_log(d + '/flight_log.csv'); s = json.load(open(d + '/summary.json'))
    except Exception as e:
        continue
    lam = s.get('scale_true') or np.nan
    ph = L['phase']; k = L['k']; u = L['law_u_z']
    act = np.isfinite(ph)
    i0 = np.flatnonzero(act)[0]
    det = np.flatnonzero(act & (ph >= 1))
    i1 = det[0] if det.size else len(ph)
    sel = np.arange(i0 + 50, i1)
    e = lam * u[sel] / k[sel]                  # metric position error the law acts on
    # VO error vs truth at capture over the same ticks
    zv = L['vo_z'][sel]; zt = np.interp(L['frame_t_s'][sel], L['t_s'], L['true_z_m'])
    ok = np.isfinite(zv) & np.isfinite(zt)
    r = lam * zv[ok] - zt[ok]; r = r - np.mean(r)
    # per 0.5 s window mean|e|
    W = 50; nw = len(e) // W
    mw = np.abs(e[:nw * W]).reshape(nw, W).mean(1) if nw else np.array([np.nan])
    print(d.rstrip('/').split('/')[-1], f"lam {lam:.3f} rising {len(sel)/100:.1f}s K/lam {k[sel][0]/lam:.1f}..{k[sel][-1]/lam:.1f}",
          f"mean|e| {np.mean(np.abs(e))*1e3:.3f} mm (windows {np.min(mw)*1e3:.3f}-{np.max(mw)*1e3:.3f})",
          f"true z std {np.std(zt[ok])*1e3:.3f} mm, VO err std {np.std(r)*1e3:.3f} mm, VO err diff-std/sqrt2 {np.std(np.diff(r[np.r_[True, np.diff(zv[ok]) != 0]]))/np.sqrt(2)*1e3:.3f} mm")
