"""Open-loop check of the VO's vertical scale in the SITL (velocity mode, realism off by default): prescribed vertical
sinusoids of several amplitudes (VT_AMPS, m; 3 s each at 1.6 Hz, the boundary oscillation), then per segment the slope of the
VO height (x λ_map) on the true height at capture.  python docs/sitl/velocity_tools/vo_vertical_openloop.py 6.6 runs/ol_d6.6 [on]
then python docs/sitl/velocity_tools/vo_vertical_gain.py runs/ol_d6.6 (docs/sitl/velocity_mode.md, 2026-12-15 twin)."""
import os, sys, json, math, numpy as np
sys.path[:0]=['src','.']
import logging
from pathlib import Path
from deploy.twin import ProbeController
from deploy.runtime import RuntimeCommand
class OL(ProbeController):
    def __init__(self, amps_m, f_hz, seg_s, **kw):
        super().__init__([1.0], **kw)
        self.amps=amps_m; self.f=f_hz; self.nseg=int(seg_s/self.dt); self.n_ticks=self.nseg*len(amps_m)
    def step(self, pos, vel, valid=True):
        pos=np.asarray(pos,float); vel=np.asarray(vel,float)
        if valid and np.all(np.isfinite(pos)): self._last=(pos,vel)
        pos,vel=self._last
        i=min(self.tick//self.nseg, len(self.amps)-1); tt=(self.tick % self.nseg)*self.dt
        A=self.amps[i]; w=2*math.pi*self.f
        u = A*w*math.cos(w*tt) + 1.0*(self.pos0[2]-pos[2])*self.lam_h*0.3  # weak hold
        self.tick+=1
        a = self.lam_h * (-self.kp * (pos[:2] - self.pos0[:2]) - self.kd * vel[:2])
        return RuntimeCommand(u_z=u, a_xy=a, d=0.0, k=float(i+1), phase=0, scale=self.lam_h)
def fly(d, out, realism_on=False, f=1.6, amps=(0.0003,0.001,0.003,0.01)):
    import dataclasses
    from deploy.artifact import load_artifact
    from deploy.flight import Flight, FlightConfig
    from deploy.log import FlightLog
    from deploy.vehicles.realism import RealismConfig
    from deploy.vehicles.sim import SimVehicle
    from deploy.vo_adapter import VOAdapter
    logging.getLogger("deploy").setLevel(logging.WARNING)
    art=load_artifact('deploy/estimator_sitl_velocity.json')
    veh=SimVehicle(vehicle=art.vehicle["name"], control='velocity', rate_hz=art.rate_hz, seed=300, scene_distance_m=d,
                   camera_fps=30.0, camera_latency_s=0.05, realism=RealismConfig() if realism_on else RealismConfig.off())
    import os, json as _j
    vo=VOAdapter(veh.camera.camera, config=_j.loads(os.environ.get('VT_VOCFG','{}')), sim_scale=1.0, truth_center=veh.camera.true_center)
    print('exact?', vo.vo._att.exact_below_deg)
    c=OL(list(amps), f, 3.0, control='velocity', dt_s=art.dt_s, mass_kg=art.vehicle['mass_kg'], u_max=2.0, lam_h=1.0)
    flog=FlightLog(Path(out))
    cfg=FlightConfig(duration_s=c.n_ticks*art.dt_s+5.0, rtf_hover_s=0.0)
    fl=Flight(art, veh, vo, veh.frame, flog, cfg, meta={}, camera={"rate_hz":30.0,"latency_s":0.05}, truth_at=veh.camera.true_center, controller=c)
    with fl: fl.run()
    print('measured attitude sigma deg', vo.vo._att.measured_sigma_deg(), 'exact', vo.vo._att.is_exact())
if __name__=='__main__':
    fly(float(sys.argv[1]), sys.argv[2], len(sys.argv)>3 and sys.argv[3]=='on', amps=tuple(float(a) for a in os.environ.get('VT_AMPS','0.0003,0.001,0.003,0.01').split(',')))
