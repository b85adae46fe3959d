import json, sys, numpy as np
fs = [json.load(open(f + '/flights.json')) for f in sys.argv[1:]]
key = lambda r: (r['scale_requested'], r['scene_distance_m'], r['seed'])
rows = {}
for i, F in enumerate(fs):
    for r in F['flights']:
        rows.setdefault(key(r), [None] * len(fs))[i] = r
print('| λ | wall m | seed | ' + ' | '.join(sys.argv[1:]) + ' |')
for k in sorted(rows):
    cells = []
    for r in rows[k]:
        if r is None or r['scale_error'] is None:
            cells.append('no estimate' + (f" ({r['ended_by']})" if r else ''))
        else:
            cells.append(f"{100*r['scale_error']:+.1f} % ({r['t_est_s']:.1f} s)")
    print(f"| {k[0]:g} | {k[1]:g} | {k[2]} | " + ' | '.join(cells) + ' |')
for f, F in zip(sys.argv[1:], fs):
    e = np.array([abs(r['scale_error']) if r['scale_error'] is not None else np.inf for r in F['flights']])
    s = [r['scale_error'] for r in F['flights'] if r['scale_error'] is not None]
    print(f, f"median {100*np.median(e):.1f} % max {100*np.max(e):.1f} % estimated {np.isfinite(e).sum()}/{e.size} <=10 %: {(e<=0.10).sum()} mean signed {100*np.mean(s):+.1f} %")
