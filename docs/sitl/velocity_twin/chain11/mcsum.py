import pandas as pd, numpy as np, sys, glob
for dd in sys.argv[1:]:
    d = pd.read_csv(dd + '/episodes.csv')
    e = np.abs(d['scale_error']); est = d['estimated'].astype(bool)
    b = pd.cut(d['scale'], [0.3, 1.2, 2.5, 3.5, 5.01])
    fail_by = (1 - d.groupby(b, observed=True)['estimated'].mean()).round(3).tolist()
    print(dd.split('/')[-1], f"median {np.median(e[est])*100:.2f} % p90 {np.percentile(e[est],90)*100:.1f} % fail {100*(1-est.mean()):.1f} % "
          f"(by λ bin {fail_by}) signed median {np.median(d['scale_error'][est])*100:+.2f} % t_est median {np.median(d['t_est_s'][est]):.1f}")
