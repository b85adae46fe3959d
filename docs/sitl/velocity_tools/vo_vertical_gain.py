"""Per-segment VO vertical gain (VO height x λ_map against the true height at capture) of a flight log dir (twin probes or
vo_vertical_openloop.py): regression on true z, vz, x, y, then one slope per segment of constant k."""
import sys, json, numpy as np
sys.path[:0]=['src','.']
from deploy.log import read_log
def num(a): return np.asarray([float(x) if x not in ('',None,'nan') else np.nan for x in a])
for d in sys.argv[1:]:
    c=read_log(d+'/flight_log.csv'); s=json.load(open(d+'/summary.json'))
    t=num(c['t_s']); k=num(c['k']); ft=num(c['frame_t_s']); new=np.nan_to_num(num(c['frame_new']))>0.5
    voz=num(c['vo_z']); lam=s.get('scale_true')
    on=np.isfinite(k)&new&np.isfinite(voz)
    y=voz[on]*lam
    cols={n:np.interp(ft[on], t, num(c[n])) for n in ('true_z_m','true_vz_mps','true_x_m','true_y_m')}
    A=np.stack([cols['true_z_m'],cols['true_vz_mps'],cols['true_x_m'],cols['true_y_m'],np.ones(on.sum())],1)
    co,*_=np.linalg.lstsq(A,y,rcond=None); r=y-A@co
    print(d.split('/')[-1], 'z %.3f vz %.5f s  x %.4f y %.4f  resid %.4f mm; x rms %.2f mm y rms %.2f mm' % (co[0],co[1],co[2],co[3],np.std(r)*1e3, np.std(cols['true_x_m'])*1e3, np.std(cols['true_y_m'])*1e3))
    # per probe segment gain
    seg=np.cumsum(np.r_[0,np.diff(k[on])!=0])
    gs=[]
    for sgi in np.unique(seg):
        m=seg==sgi
        if m.sum()<30: continue
        x=cols['true_z_m'][m]; yy=y[m]
        gs.append((round(float(np.median(k[on][m]))/lam,1), round(float(np.polyfit(x,yy,1)[0]),3), round(float(np.std(x))*1e3,2)))
    print('   per segment (K/λ, gain, rms mm):', gs)
