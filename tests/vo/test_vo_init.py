"""Two-view initialization: a single textured plane is the only structure."""
import numpy as np
import pytest

from vo.camera import PinholeCamera
from vo.config import VOConfig
from vo.geometry import rodrigues, rotvec
from vo.initializer import initialize_two_view

from vo_testlib import run_hover

CAM = PinholeCamera.default()


def _plane_views(depth, R, C, n=300, noise_px=0.3, seed=0, planar=True):
    rng = np.random.default_rng(seed)
    z = np.full(n, depth) if planar else rng.uniform(0.5, 2.0, n) * depth
    X = np.column_stack([rng.uniform(-0.5, 0.5, n) * z, rng.uniform(-0.35, 0.35, n) * z, z])
    t = -R @ C
    p1 = CAM.project(X) + rng.normal(0, noise_px, (n, 2))
    p2 = CAM.project(X @ R.T + t) + rng.normal(0, noise_px, (n, 2))
    return p1, p2, t


@pytest.mark.parametrize("depth", [2.0, 6.0, 10.0])
def test_plane_selects_homography_and_recovers_motion(depth):
    R = rodrigues([0.004, -0.003, 0.002])
    C = np.array([0.02, -0.12, 0.01])  # mostly vertical bob (camera y is down)
    p1, p2, t = _plane_views(depth, R, C)
    res = initialize_two_view(p1, p2, CAM.K)
    assert res is not None and res.model == "homography"
    assert np.degrees(np.linalg.norm(rotvec(res.R @ R.T))) < 0.2
    assert np.degrees(np.arccos(np.clip(res.t @ (t / np.linalg.norm(t)), -1, 1))) < 5.0
    # the triangulated structure is the plane: depth spread no larger than triangulation noise allows
    z = res.points[:, 2]
    expected = np.sqrt(2) * 0.3 / (CAM.fx_px * np.linalg.norm(C) / depth)
    assert np.std(z) / np.median(z) < 2 * expected + 0.01


def test_general_scene_selects_essential():
    R = rodrigues([0.01, 0.03, 0.0])
    p1, p2, t = _plane_views(5.0, R, np.array([0.5, 0.0, 0.3]), planar=False)
    res = initialize_two_view(p1, p2, CAM.K)
    assert res is not None and res.model == "essential"
    assert np.degrees(np.arccos(np.clip(res.t @ (t / np.linalg.norm(t)), -1, 1))) < 3.0


def test_no_parallax_is_refused():
    p1, p2, _ = _plane_views(6.0, rodrigues([0.0, 0.02, 0.0]), np.zeros(3), noise_px=0.1)  # pure rotation
    assert initialize_two_view(p1, p2, CAM.K, min_parallax_deg=0.2) is None


def test_rendered_planar_wall_initializes_quickly():
    vo, run, traj = run_hover(4.0, duration_s=2.0)
    inits = [e for e in run.events if e[2] == "initialized"]
    assert len(inits) == 1 and inits[0][1] < 1.0
    assert vo.kfs and len(vo.map_X) > 100
    # the map is a plane: residual of a plane fit is tiny relative to the depth
    X = vo.map_X - vo.map_X.mean(0)
    sv = np.linalg.svd(X, compute_uv=False)
    assert sv[2] / sv[0] < 0.02


def test_frames_before_initialization_are_backfilled_on_the_trajectory():
    """The frames the initialization waited through get poses in the new map (VOEstimate.backfill):
    the reference frame and those between lie on the true trajectory under the similarity that fits
    the causally tracked frames, as closely as those do."""
    from vo.metrics import align
    from vo.geometry import umeyama_sim3
    vo, run, traj = run_hover(4.0, duration_s=2.0, backfill=True)
    i_init = next(i for i, _, name in run.events if name == "initialized")
    filled = np.flatnonzero(run.backfilled)
    assert len(filled) >= 2 and filled.max() < i_init and run.ok[:i_init].sum() == len(filled)
    causal = run.ok & ~run.backfilled
    s, R, t = umeyama_sim3(run.position[causal], traj.position_m[causal])
    err = np.linalg.norm(s * run.position[filled] @ R.T + t - traj.position_m[filled], axis=1)
    *_, fitted = align(run.position[causal], traj.position_m[causal])
    ate = np.sqrt(np.mean(np.sum((fitted - traj.position_m[causal]) ** 2, 1)))
    assert err.max() <= max(3 * ate, 1e-3), (err, ate)
