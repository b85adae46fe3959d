"""KLT's gain on sub-pixel motion depends on where the tracks' anchors sit against the pixel grid
(vo.frontend.detect_corners, docs/sitl/velocity_mode.md "KLT phase" section)."""
import numpy as np
import pytest

from vo.camera import PinholeCamera
from vo.config import R_BODY_CAM_FORWARD, VOConfig
from vo.frontend import detect_corners, track_klt
from vo.render import Renderer, wall_scene


def _local_gains(cam, distance_m, subpixel, offsets_px=(0.0, 0.25, 0.5), h_px=0.05):
    """d(tracked vertical shift)/d(true shift) of the anchors detected in the first frame, around a camera
    that has moved up by ``offsets_px`` (in image px) since that frame."""
    r = Renderer(cam, wall_scene(distance_m, seed=3), seed=0, noise_sigma=0.0)
    up = lambda px: np.array([0.0, 0.0, px * distance_m / cam.fy_px])   # camera up: the wall moves down
    img0 = r.render(R_BODY_CAM_FORWARD, np.zeros(3))
    pts = detect_corners(img0, 200, 0.01, 8.0, subpixel=subpixel)
    c = VOConfig()
    out = []
    for s0 in offsets_px:
        dy = []
        for s in (s0 - h_px, s0 + h_px):
            img = r.render(R_BODY_CAM_FORWARD, up(s))
            px, ok = track_klt(img0, img, pts, None, c.klt_window_px, c.klt_levels, img0.shape, 1.0)
            dy.append((px[:, 1] - pts[:, 1], ok))
        ok = dy[0][1] & dy[1][1]
        assert ok.sum() > 50
        out.append(float(np.mean(dy[1][0][ok] - dy[0][0][ok]) / (2 * h_px)))
    return np.array(out)


@pytest.mark.parametrize("cam", [PinholeCamera.default(320, 240, 65.0), PinholeCamera.default(640, 480, 90.0)],
                         ids=["320x240_65deg", "640x480_90deg"])
@pytest.mark.parametrize("distance_m", [2.4, 6.6])
def test_dithered_anchors_read_subpixel_motion_at_unit_gain(cam, distance_m):
    g = _local_gains(cam, distance_m, "dither")
    assert np.all(np.abs(g - 1.0) < 0.06), g
    # the control: anchors on the integer grid read the same motion with a gain that swings with the offset
    g0 = _local_gains(cam, distance_m, "none")
    assert g0.max() - g0.min() > 2 * (g.max() - g.min()), (g0, g)


def test_dither_keeps_the_corners_and_spreads_their_phases():
    r = Renderer(PinholeCamera.default(320, 240), wall_scene(4.0, seed=1), seed=0, noise_sigma=2.0)
    img = r.render(R_BODY_CAM_FORWARD, np.zeros(3))
    a, b = detect_corners(img, 300, 0.01, 14.0), detect_corners(img, 300, 0.01, 14.0, subpixel="dither")
    assert len(a) == len(b) > 100
    assert np.all(np.abs(b - a) <= 0.5) and np.allclose(a, np.round(a))
    frac = (b - np.floor(b)).ravel()
    hist = np.histogram(frac, bins=4, range=(0, 1))[0]
    assert hist.min() > 0.6 * hist.mean()
    with pytest.raises(ValueError):
        detect_corners(img, 10, 0.01, 14.0, subpixel="bilinear")
    with pytest.raises(ValueError):
        VOConfig(corner_subpixel="refine")
