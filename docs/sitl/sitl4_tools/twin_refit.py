"""Re-fit deploy.twin's SITL probe flights offline with another thrust growth-band floor (default 2 Hz in
diffscale.twin.GROWTH_BAND_HZ): usage twin_refit.py TWIN_DIR LO_HZ. Prints K_cr/λ_map per point: AR (the band),
and the model-free envelope growth's zero crossing."""
import sys, json, numpy as np
from pathlib import Path
from deploy.twin import ProbeController, clamped, growth_rate, envelope_growth, zero_crossing
from deploy.artifact import load_artifact
from deploy.runtime import law_static
from deploy.log import read_log
d = Path(sys.argv[1]); lo = float(sys.argv[2])
doc = json.loads((d / 'twin.json').read_text())
art = load_artifact(doc['args']['artifact'].replace('/work/main/', '') if not Path(doc['args']['artifact']).exists() else doc['args']['artifact'])
u_max = law_static(art).u_max
out = []
for r in doc['rows']:
    fd = d / 'flights' / f"s{r['scale_requested']:g}_d{r['distance_m']:g}"
    summ = json.loads((fd / 'summary.json').read_text())
    t_off = summ.get('t_takeover_s', 7.0)
    cols = read_log(fd / 'flight_log.csv')
    t, vz, uz = (np.asarray(cols[k], float) for k in ('t_s', 'true_vz_mps', 'cmd_u_z'))
    pc = ProbeController(r['gains'], control='thrust', dt_s=art.dt_s, mass_kg=art.vehicle['mass_kg'], u_max=u_max, lam_h=r['scale_requested'])
    g, e = [], []
    for s0, kick, end, k in pc.segments:
        tk = t_off + kick * art.dt_s
        e.append(envelope_growth(t, vz, tk))
        g.append(float('inf') if clamped(t, uz, tk, u_max) else growth_rate(t, vz, tk, freq_hz=(lo, 45.0)))
    lam = r['scale_map']
    gg = [x if np.isfinite(x) else np.inf for x in g]
    k_ar = zero_crossing(r['gains'], np.where(np.isinf(gg), np.inf, gg)); k_env = zero_crossing(r['gains'], e)
    out.append((r['scale_requested'], r['distance_m'], k_ar / lam, k_env / lam, r['alpha_sitl'], r['alpha_study']))
    print(f"λ {r['scale_requested']:g} @ {r['distance_m']:g} m: SITL K_cr/λ AR[{lo:g}-45 Hz] {k_ar/lam:.3f}  envelope {k_env/lam:.3f}  "
          f"(twin.json, AR[2-45]: {r['alpha_sitl']:.3f}; study {r['alpha_study']:.3f})  growth {np.round(g, 2).tolist()}", flush=True)
a = np.array(out)
print(f"median: AR {np.nanmedian(a[:,2]):.3f}, envelope {np.nanmedian(a[:,3]):.3f}, twin.json {np.median(a[:,4]):.3f}, study {np.median(a[:,5]):.3f}")
