import numpy as np

from vo.camera import PinholeCamera
from vo.config import R_BODY_CAM_FORWARD
from vo.geometry import rot_z
from vo.render import Renderer, corridor_scene, procedural_texture, wall_scene

CAM = PinholeCamera.default(320, 240)
C0 = np.zeros(3)


def test_same_seed_same_image_and_noise_varies_with_frame():
    a = Renderer(CAM, wall_scene(4.0, seed=1), seed=5).render(R_BODY_CAM_FORWARD, C0, frame_index=7)
    b = Renderer(CAM, wall_scene(4.0, seed=1), seed=5).render(R_BODY_CAM_FORWARD, C0, frame_index=7)
    assert np.array_equal(a, b)
    r = Renderer(CAM, wall_scene(4.0, seed=1), seed=5)
    c = r.render(R_BODY_CAM_FORWARD, C0, frame_index=8)
    assert not np.array_equal(a, c)
    # the noise is the only difference between frames at the same pose
    assert np.abs(a.astype(int) - c.astype(int)).mean() < 6
    d = Renderer(CAM, wall_scene(4.0, seed=1), seed=6).render(R_BODY_CAM_FORWARD, C0, frame_index=7)
    assert not np.array_equal(a, d)


def test_texture_deterministic_and_corner_rich():
    import cv2
    t1, t2 = procedural_texture(256, 3), procedural_texture(256, 3)
    assert np.array_equal(t1, t2)
    assert not np.array_equal(t1, procedural_texture(256, 4))
    assert len(cv2.goodFeaturesToTrack(t1, 500, 0.01, 5)) > 200


def test_wall_moves_like_a_plane_at_distance():
    """Translating the camera sideways by b shifts the fronto-parallel wall by f*b/d pixels."""
    import cv2
    r = Renderer(CAM, wall_scene(4.0, seed=2), seed=0, noise_sigma=0.0)
    a = r.render_clean(R_BODY_CAM_FORWARD, C0).astype(np.float32)
    b = r.render_clean(R_BODY_CAM_FORWARD, np.array([0.0, -0.1, 0.0])).astype(np.float32)  # 0.1 m to the right
    (dx, dy), _ = cv2.phaseCorrelate(a, b)
    assert abs(-dx - CAM.fx_px * 0.1 / 4.0) < 0.3 and abs(dy) < 0.3


def test_exposure_gain_and_object_and_corridor():
    r = Renderer(CAM, wall_scene(6.0, seed=1), seed=0, noise_sigma=0.0)
    base = r.render(R_BODY_CAM_FORWARD, C0)
    bright = r.render(R_BODY_CAM_FORWARD, C0, exposure_gain=1.2)
    assert bright.mean() > base.mean() * 1.1
    with_obj = Renderer(CAM, wall_scene(6.0, with_object=True, seed=1), seed=0, noise_sigma=0.0).render(R_BODY_CAM_FORWARD, C0)
    diff = with_obj != base
    assert 0.02 < diff.mean() < 0.5  # a board covers part of the view
    corr = Renderer(CAM, corridor_scene(), seed=0).render(rot_z(0.05) @ R_BODY_CAM_FORWARD, np.array([3.0, 0, 0]))
    assert corr.shape == (240, 320) and corr.std() > 20
