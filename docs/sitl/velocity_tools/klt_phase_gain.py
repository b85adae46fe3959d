"""Why KLT over-reads sub-pixel motion, separated into renderer and tracker (no flight).
(A) tracker: a render of the wall at D m and an *ideal* band-limited shift of it by s px (FFT of the mirrored
image), tracked from anchors at the corner detector's integer pixels, at sub-pixel refined corners, or at
dithered anchors; local gain d(track)/ds at base offsets s0 (the drift since the anchor's keyframe).
(B) renderer: the same with the second image rendered at dz instead of FFT-shifted.
python docs/sitl/velocity_tools/klt_phase_gain.py 6.6 [noise]"""
import sys, numpy as np, cv2
sys.path[:0] = ['src', '.']
from deploy.vehicles.sim_camera import SimCamera
from vo.frontend import track_klt
from vo.config import VOConfig

def fft_shift_v(img, s):
    """img moved down by s px (content at row r appears at r+s), ideal interpolation (mirror-extended)."""
    a = img.astype(np.float64)
    m = np.concatenate([a, a[::-1]], 0); m = np.concatenate([m, m[:, ::-1]], 1)
    fy = np.fft.fftfreq(m.shape[0])[:, None]
    out = np.fft.ifft2(np.fft.fft2(m) * np.exp(-2j * np.pi * fy * s)).real
    return out[:a.shape[0], :a.shape[1]]

def q(a): return np.clip(np.round(a), 0, 255).astype(np.uint8)

d = float(sys.argv[1]); noise = float(sys.argv[2]) if len(sys.argv) > 2 else 0.0
cam = SimCamera(d, seed=1, noise_sigma=0.0)
cfg = VOConfig(); W, L = cfg.klt_window_px, cfg.klt_levels
R = np.eye(3); p0 = np.array([0.0, 0.0, 1.5]); f = cam.camera.K[1, 1]
img0 = cam.render(0.0, R, p0)
rng = np.random.default_rng(0)
def noisy(a): return q(a + (rng.normal(0, noise, a.shape) if noise > 0 else 0))
pts_int = cv2.goodFeaturesToTrack(img0, 200, 0.01, 8).reshape(-1, 2).astype(np.float32)
pts_sub = cv2.cornerSubPix(img0, pts_int.copy().reshape(-1, 1, 2), (3, 3), (-1, -1),
                           (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 1e-3)).reshape(-1, 2)
rs = ((np.arange(len(pts_int))[:, None] + 1) * np.array([0.7548776662, 0.5698402910])) % 1.0   # R2 sequence
pts_dit = (pts_int + rs - 0.5).astype(np.float32)
print('f %.1f px, D %.1f m, %d corners; subpix frac y spread %.2f' % (f, d, len(pts_int), np.std(pts_sub[:, 1] % 1)))
base = noisy(img0.astype(float))
def track(img1, pts):
    px, ok = track_klt(base, img1, pts, None, W, L, img0.shape, 1.0)
    return px[:, 1] - pts[:, 1], ok
for name, pts in (('integer', pts_int), ('subpix', pts_sub), ('dither', pts_dit)):
    row = []
    for s0 in (0.0, 0.125, 0.25, 0.375, 0.5):
        h = 0.02
        a, oka = track(noisy(fft_shift_v(img0, s0 - h)), pts); b, okb = track(noisy(fft_shift_v(img0, s0 + h)), pts)
        ok = oka & okb
        row.append('%.3f' % (np.mean(b[ok] - a[ok]) / (2 * h)))
    print('(A) ideal shift, anchors %-8s local gain at s0 = 0, .125, .25, .375, .5 px:' % name, ' '.join(row))
for name, pts in (('integer', pts_int), ('subpix', pts_sub), ('dither', pts_dit)):
    row = []
    for dz in (0.0001, 0.0003, 0.001, 0.003, 0.01, 0.03):
        s = f * dz / d
        a, ok = track(noisy(cam.render(0.033, R, p0 + np.array([0, 0, dz])).astype(float)), pts)
        b, okb = track(noisy(fft_shift_v(img0, s)), pts)
        row.append('%.3f/%.3f' % (np.mean(a[ok]) / s, np.mean(b[okb]) / s))
    print('(B) rendered/ideal, anchors %-8s gain at dz 0.1 .3 1 3 10 30 mm:' % name, ' '.join(row))
