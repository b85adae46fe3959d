"""Per flight log: the estimate's detection in the slow rise — was the detector blind just before (d == 0)?"""
import sys, json, numpy as np
sys.path.insert(0, '.')
from deploy.log import read_log
for d in sys.argv[1:]:
    try:
        L = read_log(d + '/flight_log.csv'); s = json.load(open(d + '/summary.json'))
    except Exception as e:
        print(d, e); continue
    ph = L['phase']; D = L['d']; k = L['k']
    # phase column may be string
    ph = np.asarray(ph)
    done = np.flatnonzero(np.char.find(ph.astype(str), 'rtf') >= 0) if ph.dtype.kind in 'US' else np.flatnonzero(ph >= 2)
    if not done.size:
        print(d.rstrip('/').split('/')[-1], 'no estimate'); continue
    i = done[0]
    back = D[max(0, i - 60):i - 1]
    zeros = np.flatnonzero(back == 0)
    last0 = (len(back) - 1 - zeros[-1]) if zeros.size else None
    print(d.rstrip('/').split('/')[-1], f"err {s.get('scale_error')}", f"t_est {s.get('t_est_s')}", f"ticks since d was 0: {last0}",
          f"d before {np.round(D[i-4:i],4)} thr-crossing at blind end: {last0 == 0 or (back[-1] == 0)}")
