"""The KLT sub-pixel gain on the SITL renders (no flight): two frames of the wall at D m, the second moved up by dz, tracked
by vo.frontend.track_klt; median vertical shift / (f dz / D). Then the same on Gaussian-blurred frames.
python docs/sitl/velocity_tools/klt_subpixel_gain.py 6.6 [noise_sigma] (docs/sitl/velocity_mode.md, 2026-12-15 twin)."""
import sys, numpy as np, cv2
sys.path[:0]=['src','.']
from deploy.vehicles.sim_camera import SimCamera
from vo.frontend import track_klt
from vo.config import VOConfig
d=float(sys.argv[1])
cam=SimCamera(d, seed=1, noise_sigma=float(sys.argv[2]) if len(sys.argv)>2 else 2.0)
R=np.eye(3); p0=np.array([0.0,0.0,1.5])
f=cam.camera.K[0,0] if hasattr(cam.camera,'K') else None
img0=cam.render(0.0,R,p0)
cfg=VOConfig()
pts=cv2.goodFeaturesToTrack(img0, 200, 0.01, 8).reshape(-1,2)
def pyr(img):
    from vo.frontend import build_pyramid; return build_pyramid(img, cfg.klt_window_px, cfg.klt_levels)
    _, p = cv2.buildOpticalFlowPyramid(img, (cfg.klt_window_px,cfg.klt_window_px), cfg.klt_levels)
    return p
P0=pyr(img0)
print('f', f)
for dz in [0.0001,0.0003,0.001,0.003,0.01,0.03]:
    img1=cam.render(0.033,R,p0+np.array([0,0,dz]))
    px,ok=track_klt(P0, pyr(img1), pts, None, cfg.klt_window_px, cfg.klt_levels, img0.shape, 1.0)
    dv=np.median(px[ok,1]-pts[ok,1]); expect=f*dz/d
    print(f"dz {dz*1e3:.1f} mm expect {expect:+.4f} px got {dv:+.4f} px ratio {abs(dv)/expect:.3f}  mean ratio {abs(np.mean(px[ok,1]-pts[ok,1]))/expect:.3f}")
for sig in [0.7, 1.0, 1.5]:
    b=lambda im: cv2.GaussianBlur(im,(0,0),sig)
    P0b=pyr(b(img0)); print('blur sigma', sig)
    for dz in [0.0003,0.001,0.003,0.01,0.03]:
        img1=b(cam.render(0.033,R,p0+np.array([0,0,dz])))
        px,ok=track_klt(P0b, pyr(img1), pts, None, cfg.klt_window_px, cfg.klt_levels, img0.shape, 1.0)
        dv=np.median(px[ok,1]-pts[ok,1]); expect=f*dz/d
        print(f"   dz {dz*1e3:.1f} mm ratio {abs(dv)/expect:.3f}")
