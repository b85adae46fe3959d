import json, sys, glob, numpy as np
def load(paths):
    out = {}
    for p in paths:
        for r in json.load(open(p))['flights']:
            out[(r['scale_requested'], r['scene_distance_m'], r['seed'])] = r
    return out
old = load(sys.argv[1].split(','))
new = load(sys.argv[2].split(','))
keys = sorted(set(old) & set(new), key=lambda k: (k[2], k[0], k[1]))
err = lambda r: abs(r['scale_error']) if r['scale_error'] is not None else np.inf
print('| λ | wall m | seed | before | after |\n|---|---|---|---|---|')
for k in keys:
    c = [f"{100*r['scale_error']:+.1f} % ({r['t_est_s']:.1f} s)" if r['scale_error'] is not None else f"no estimate ({r['ended_by']})" for r in (old[k], new[k])]
    print(f"| {k[0]:g} | {k[1]:g} | {k[2]} | {c[0]} | {c[1]} |")
for name, d in (('before', old), ('after', new)):
    e = np.array([err(d[k]) for k in keys]); s = [d[k]['scale_error'] for k in keys if d[k]['scale_error'] is not None]
    t = [d[k]['t_est_s'] for k in keys if d[k]['t_est_s'] is not None]
    print(f"{name}: n {len(keys)} median {100*np.median(e):.1f} % max {100*e.max():.1f} % <=10 % {(e<=0.1).sum()} <=5 % {(e<=0.05).sum()} mean signed {100*np.mean(s):+.1f} % max t_est {max(t):.1f}")
d = np.array([err(new[k]) - err(old[k]) for k in keys])
rng = np.random.default_rng(0); bs = [np.median(rng.choice(d, d.size)) for _ in range(4000)]
print(f"paired after-before median {100*np.median(d):+.1f} pp, 95 % [{100*np.percentile(bs,2.5):+.1f}, {100*np.percentile(bs,97.5):+.1f}], better on {(d<0).sum()}/{d.size}")
