"""Hover in front of a textured wall: tracking, scale consistency, accuracy, outputs."""
import numpy as np
import pytest

from vo.geometry import rotvec
from vo.metrics import align, ate_rmse, scale_drift
from vo.odometry import TrackingState

from vo_testlib import run_hover


@pytest.mark.parametrize("distance_m", [2.0, 4.0, 6.0])
def test_hover_tracks_with_constant_scale(distance_m):
    vo, run, traj = run_hover(distance_m, duration_s=8.0, amplitude_m=0.1, frequency_hz=1.0)
    first = np.argmax(run.ok)
    assert run.t_s[first] < 1.0                           # initialized within a second
    assert run.ok[first:].mean() >= 0.99                  # tracked >= 99 % after initialization
    assert len(np.unique(run.map_id[run.ok])) == 1        # never re-initialized (one scale)
    est, gt = run.position[run.ok], traj.position_m[run.ok]
    assert abs(scale_drift(est, gt)) <= 0.02
    assert ate_rmse(est, gt) <= 0.01 * distance_m
    # with attitude the output frame is the world frame: the alignment is (almost) a pure translation+scale
    s, R, _, _ = align(est, gt)
    assert np.degrees(np.linalg.norm(rotvec(R))) < 2.0
    # the scale is not metric by accident: the initial map has median depth 1 VO unit => λ ≈ distance
    assert 0.8 * distance_m < s < 1.25 * distance_m


def test_velocity_follows_truth_and_rescale_sets_lambda():
    vo, run, traj = run_hover(4.0, duration_s=5.0, amplitude_m=0.15, frequency_hz=1.0)
    m = run.ok
    s, R, _, _ = align(run.position[m], traj.position_m[m])
    v = s * run.velocity[m] @ R.T
    vz, tz = v[:, 2], traj.velocity_mps[m][:, 2]
    assert np.corrcoef(vz, tz)[0, 1] > 0.97
    # simulator hook: choose λ from the true first baseline
    i0 = int(np.flatnonzero([e[2] == "initialized" for e in run.events])[0])
    k_init = run.events[i0][0]
    ref_idx = int(np.argmin(np.abs(traj.t_s - vo.kfs[0].t_s)))
    b_true = np.linalg.norm(traj.position_m[k_init] - traj.position_m[ref_idx])
    vo.set_scale_lambda(b_true, 2.5)
    assert np.isclose(vo.kfs[1].center @ vo.kfs[1].center, (b_true / 2.5) ** 2, rtol=1e-3)


def test_rescale_map_multiplies_positions():
    vo, run, traj = run_hover(4.0, duration_s=1.5)
    X0 = vo.map_X.copy()
    c0 = vo.kfs[-1].center.copy()
    vo.rescale_map(3.0)
    assert np.allclose(vo.map_X, 3 * X0) and np.allclose(vo.kfs[-1].center, 3 * c0)
    with pytest.raises(ValueError, match="factor"):
        vo.rescale_map(-1.0)


def test_loss_is_reported_and_reinit_starts_new_map():
    from vo.camera import PinholeCamera
    from vo.config import VOConfig
    from vo.odometry import MonocularVO
    from vo.render import Renderer, wall_scene
    from vo.sequences import hover_trajectory
    cam = PinholeCamera.default(320, 240)
    traj = hover_trajectory(3.0, 30.0, 0.15, 1.5, seed=1)
    r = Renderer(cam, wall_scene(3.0, seed=1), seed=1)
    # relocalization off: a loss starts a new map at once (the default relocalizes into the same
    # map, see tests/vo/test_vo_real_tracking.py)
    vo = MonocularVO(cam, VOConfig(reloc_timeout_s=0.0))
    states, events = [], []
    for i in range(len(traj)):
        R, C = traj.camera_pose(i)
        img = r.render(R, C, i)
        if 45 <= i < 50:
            img = np.full_like(img, 128)  # lens covered
        e = vo.process(img, traj.t_s[i])
        states.append(e.state)
        events += e.events
    assert "lost" in events and events.count("initialized") >= 2
    assert states[-1] == TrackingState.TRACKING and vo.map_id >= 1
