"""Detection / fall statistics of the 25/100 sliding chain's law from a tick series, scale-free (K/λ)."""
import numpy as np
D_THR = 0.5384014216136666; R = 0.37984698159343083; M = 0.42; W = 50
def dslide(k, v):
    u = np.abs(k * v) / M
    c = np.cumsum(np.r_[0, u]); out = np.full(len(u), np.nan); out[W - 1:] = (c[W:] - c[:-W]) / W
    return out
def stats(k, v, falling, z, lam, dt=0.01):
    """falling: bool per tick (step 2). D recomputed as the law's: mean |K v_vo| / m over the last W ticks."""
    i0 = int(np.argmax(falling)); rest = ~falling[i0:]
    i1 = i0 + int(np.argmax(rest)) if rest.any() else len(k)
    D = dslide(k, v)
    above = np.nonzero(D[i0:i1] > D_THR)[0]
    iq = i0 + (above[-1] + 1 if above.size else 0)          # from here on D < d_thr until the fall ends
    zf = z[i0:i1]
    return dict(kup_l=k[i0] / lam, kdn_l=k[i1 - 1] / lam, T_fall=(i1 - i0) * dt, Dpk=np.nanmax(D[i0:i1]) / D_THR,
                amp_mm=(zf.max() - zf.min()) * 500, kq_l=k[iq] / lam, t_q=(iq - i0) * dt, quiet_s=(i1 - iq) * dt,
                t_pk=(i0 + int(np.nanargmax(D[i0:i1])) - i0) * dt)
