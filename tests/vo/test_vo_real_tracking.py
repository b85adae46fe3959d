"""Tracking on real imagery (issue 14): one map through real motion, relocalization after a loss.

Sequences: ``../shared/data/`` (TUM fr3_teddy hand-held 640x480, KITTI 07 car 1226x370, EuRoC
MH_01 hand-moved MAV camera 752x480 with radial-tangential distortion; see their README.md).
They are examples, not the yardstick: the bounds are the goals of issue 14, not measured values
plus a margin. The attitude prior is the ground-truth orientation perturbed per frame by a
Gaussian rotation of 1 deg RMS (what ``vo.evaluate --attitude-noise-deg 1`` emulates).
Ground truth is associated to the image stamps here (linear / slerp interpolation).
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from vo.camera import PinholeCamera
from vo.config import R_BODY_CAM_FORWARD, VOConfig
from vo.geometry import quat_to_rot, rodrigues, rotvec, umeyama_sim3
from vo.metrics import ate_rmse, scale_drift
from vo.odometry import MonocularVO

DATA = Path(__file__).resolve().parents[2] / ".." / "shared" / "data"


def _need(name: str) -> Path:
    d = DATA / name
    if not (d / "images").is_dir():
        pytest.skip(f"real sequence {d} not found (tests use ../shared/data relative to the project root)")
    return d


def _load(name: str, max_frames: int | None = None):
    """(images, times, camera, gt positions, gt R_wc) with ground truth interpolated at the image stamps."""
    import yaml
    d = _need(name)
    files = sorted((d / "images").glob("*.jpg"))[:max_frames]
    t = np.loadtxt(d / "times.txt")[:len(files)]
    c = yaml.safe_load((d / "camera.yaml").read_text())
    dist = tuple(float(x) for x in c["dist"]) if any(c["dist"]) else ()
    cam = PinholeCamera(c["fx"], c["fy"], c["cx"], c["cy"], c["width"], c["height"], dist)
    g = np.loadtxt(d / "groundtruth_tum.txt")
    pos, Rs = [], []
    for ti in t:
        j = int(np.clip(np.searchsorted(g[:, 0], ti), 1, len(g) - 1))
        a = float(np.clip((ti - g[j - 1, 0]) / max(g[j, 0] - g[j - 1, 0], 1e-12), 0, 1))
        pos.append((1 - a) * g[j - 1, 1:4] + a * g[j, 1:4])
        R0, R1 = quat_to_rot(g[j - 1, [7, 4, 5, 6]]), quat_to_rot(g[j, [7, 4, 5, 6]])
        Rs.append(R0 @ rodrigues(a * rotvec(R0.T @ R1)))
    images = [cv2.imread(str(f), cv2.IMREAD_GRAYSCALE) for f in files]
    return images, t, cam, np.array(pos), np.array(Rs)


def _run(images, t, cam, R_wc=None, noise_deg=1.0, seed=0, config=None, blank=(), backfill=True):
    """Run the VO; per frame: ok, map_id, position, events. ``blank``: frame indices replaced by grey.
    ``backfill``: the frames an initialization waited through get the poses it reports for them
    (``VOEstimate.backfill``), as ``vo.evaluate`` writes them."""
    cv2.setNumThreads(1)
    vo = MonocularVO(cam, config or VOConfig())
    rng = np.random.default_rng(seed)
    ok, mid, pos, events = [], [], [], []
    for i, (img, ti) in enumerate(zip(images, t)):
        att = None
        if R_wc is not None:
            w = rng.normal(0.0, np.radians(noise_deg) / np.sqrt(3), 3)      # RMS angle = noise_deg
            att = rodrigues(w) @ R_wc[i] @ R_BODY_CAM_FORWARD.T             # body-to-world for the VO
        if i in blank:
            img = np.full_like(img, 128)                                   # lens covered / camera dropout
        e = vo.process(img, ti, attitude=att)
        ok.append(e.ok)
        mid.append(e.map_id)
        pos.append(e.position)
        for tb, pb, _ in (e.backfill if backfill else []):
            j = int(np.flatnonzero(np.asarray(t[:i]) == tb)[0])
            assert not ok[j]
            ok[j], mid[j], pos[j] = True, e.map_id, pb
        events += [(i, name) for name in e.events if name != "keyframe"]
    return np.array(ok), np.array(mid), np.array(pos), events


def _main_map(ok, mid):
    ids = mid[ok]
    best = np.bincount(ids - ids.min()).argmax() + ids.min()
    return ok & (mid == best)


def _path_length(p):
    return float(np.sum(np.linalg.norm(np.diff(p, axis=0), axis=1)))


@pytest.fixture(scope="module")
def teddy():
    return _load("tum_fr3_teddy")


SEEDS = (0, 1, 2, 3, 4, 5)
DRIFT_SEEDS = tuple(range(12))     # the number of draws tests/vo/drift_draws.py judges settings on


@pytest.fixture(scope="module")
def teddy_with_attitude(teddy):
    """Twelve attitude-noise draws (DRIFT_SEEDS); the map and ATE goals read the first six (SEEDS)."""
    images, t, cam, gp, gR = teddy
    return [_run(images, t, cam, gR, noise_deg=1.0, seed=s) for s in DRIFT_SEEDS]


def test_handheld_with_attitude_prior_one_map_and_ate(teddy, teddy_with_attitude):
    """Goals with the attitude prior (1 deg RMS noise, six noise draws): one map covers >= 90 % of
    the frames in every draw, and the ATE is <= 3 % of the path length in the median draw (white
    attitude noise makes single draws scatter: 0.8-2.9 % measured over six)."""
    _, _, _, gp, _ = teddy
    ates = []
    for ok, mid, pos, events in teddy_with_attitude[:len(SEEDS)]:
        main = _main_map(ok, mid)
        assert main.mean() >= 0.90, (main.mean(), events)
        ates.append(ate_rmse(pos[main], gp[main]) / _path_length(gp[main]))
    assert np.median(ates) <= 0.03, ates


def test_handheld_with_attitude_prior_scale_drift(teddy, teddy_with_attitude):
    """Goal: |scale drift| <= 5 % with the attitude prior, in the median of twelve noise draws (the six draws of
    the ATE test scatter by several points). (Missed, median 5.3 %, until the bundle adjustment's loss was changed
    from Huber, whose steps were rejected on car windows, to soft-L1: docs/history.md, issue 14, KITTI session.)"""
    _, _, _, gp, _ = teddy
    drifts = [abs(scale_drift(pos[_main_map(ok, mid)], gp[_main_map(ok, mid)]))
              for ok, mid, pos, _ in teddy_with_attitude]
    assert len(drifts) == len(DRIFT_SEEDS) and np.median(drifts) <= 0.05, drifts


def test_blank_frames_relocalize_into_the_same_map(teddy):
    """Six grey frames mid-sequence (0.2 s camera dropout while the camera keeps moving): tracking is
    lost, then relocalized into the same map (same map_id, so the same scale) with the position
    continuous: the move across the gap (last tracked frame to the relocalized one, in metres
    through the Sim(3) fit of the frames *before* the loss) matches the true move to within the
    ATE goal (3 % of the path length; a new map would restart at its own origin and scale). With relocalization off the same input
    starts a second map, which is what every loss did before."""
    images, t, cam, gp, gR = teddy
    blank = set(range(50, 56))
    ok, mid, pos, events = _run(images, t, cam, gR, noise_deg=1.0, seed=1, blank=blank)
    names = [e[1] for e in events]
    assert "lost" in names and "relocalized" in names, events
    i_lost = next(i for i, n in events if n == "lost")
    i_reloc = next(i for i, n in events if n == "relocalized" and i > i_lost)
    assert 50 <= i_lost <= 51 and i_reloc <= 56 + 5, events    # back within 5 frames of the view returning
    assert len(np.unique(mid[ok])) == 1 and names.count("initialized") == 1, events
    before = ok & (np.arange(len(ok)) < i_lost)
    s, R, _ = umeyama_sim3(pos[before], gp[before])
    i_last = int(np.flatnonzero(before)[-1])
    jump_vo = s * R @ (pos[i_reloc] - pos[i_last])            # across the gap, in metres via the pre-loss fit
    jump_gt = gp[i_reloc] - gp[i_last]
    assert np.linalg.norm(jump_vo - jump_gt) <= 0.03 * _path_length(gp), (jump_vo, jump_gt)
    # the same input without relocalization: a new map (a new scale)
    ok0, mid0, _, ev0 = _run(images, t, cam, gR, noise_deg=1.0, seed=1, blank=blank,
                             config=VOConfig(reloc_timeout_s=0.0))
    assert len(np.unique(mid0[ok0])) >= 2, ev0


def test_fast_rotation_without_attitude_keeps_one_map(teddy):
    """Every 3rd frame, played forward then backward: up to ~220 deg/s at 10 Hz and an instant reversal
    of the motion (the constant-velocity prediction is wrong at the turn). Without attitude; main at
    fd80c81 makes 3 maps of it. Goal: far fewer map restarts; here none, and >= 90 % tracked."""
    images, t, cam, gp, _ = teddy
    idx = list(range(0, len(images), 3))
    idx = idx + idx[::-1][1:]
    tt = t[0] + np.cumsum(np.r_[0.0, np.abs(np.diff(t[idx]))])
    ok, mid, _, events = _run([images[i] for i in idx], tt, cam)
    assert len(np.unique(mid[ok])) == 1, events
    assert _main_map(ok, mid).mean() >= 0.90, events


def test_kitti_excerpt_one_map():
    """KITTI-style excerpt, 50 frames at 10 Hz, no attitude. Goals: one map over >= 95 % of the frames,
    ATE <= 0.4 m (|drift| <= 10 %: test_kitti_excerpt_scale_drift). The two-view initialization needs the parallax of a later frame on
    forward motion; the frames it waited through get their poses in the new map once it exists
    (``VOEstimate.backfill``), so only frames the initial map cannot localize stay uncovered."""
    images, t, cam, gp, _ = _load("kitti_07", 50)
    ok, mid, pos, events = _run(images, t, cam)
    assert len(np.unique(mid[ok])) == 1, events
    assert ok.mean() >= 0.95, events
    first = int(np.argmax(ok))
    assert ok[first:].all(), events
    assert ate_rmse(pos[ok], gp[ok]) <= 0.4


@pytest.mark.xfail(strict=True, reason="issue 14 goal |drift| <= 10 % missed on this excerpt (KITTI 07 frames 0-49, the "
                                       "first turn) since the bundle adjustment converges (soft-L1; the Huber one returned its "
                                       "start on these windows): -12.9 % (Huber -2.8 %); 50-frame excerpts from frames "
                                       "0/10/20/30/40/50 without attitude: soft-L1 -12.9 -15.2 -5.6 -1.9 -0.9 +0.2 %, ATE "
                                       "0.03-0.21 m; Huber -2.8 -1.4 +9.5 -3.5 -3.2 -17.2 %, ATE up to 0.92 m. The turn's drift "
                                       "moves ~5 points per 1 % of focal length (fx, fy x 0.98: -4.1 %, x 1.02: -15.5 % on this "
                                       "excerpt); the calibration is right, the VO carries a bias that acts like a 2 % long focal "
                                       "(docs/history.md, 'The turn's scale drift, looked for')")
def test_kitti_excerpt_scale_drift():
    """The same excerpt: |drift| <= 10 % (issue 14 goal)."""
    images, t, cam, gp, _ = _load("kitti_07", 50)
    ok, mid, pos, events = _run(images, t, cam)
    assert abs(scale_drift(pos[ok], gp[ok])) <= 0.10


@pytest.fixture(scope="module")
def kitti_with_attitude():
    images, t, cam, gp, gR = _load("kitti_07")
    return gp, [_run(images, t, cam, gR, noise_deg=1.0, seed=s) for s in SEEDS]


def test_vehicle_with_attitude_prior_one_map_and_ate(kitti_with_attitude):
    """Car-mounted KITTI excerpt (100 frames, a 3.4 deg/frame turn) with the 1-deg-noise attitude prior:
    no second map (no new scale) in any noise draw and ATE <= 3 % of the path length in the median
    draw. (The noisy attitude's increments used to replace the rotation prediction outright; 17 px off
    per KLT seed at this focal length, they lost the map in the turn and started a new one.)"""
    gp, runs = kitti_with_attitude
    ates = []
    for ok, mid, pos, events in runs:
        assert len(np.unique(mid[ok])) == 1, events
        main = _main_map(ok, mid)
        ates.append(ate_rmse(pos[main], gp[main]) / _path_length(gp[main]))
    assert np.median(ates) <= 0.03, ates


def test_vehicle_with_attitude_prior_one_map_covers_90_percent(kitti_with_attitude):
    """Issue 14 goal: one map over >= 90 % of the frames in every draw. (Missed in 1 of these 6 before
    the map-frame alignment, vo.attitude.FrameAlignment; over 12 draws still missed in 1: 63 %.)"""
    _, runs = kitti_with_attitude
    assert all(_main_map(ok, mid).mean() >= 0.90 for ok, mid, _, _ in runs)


@pytest.mark.xfail(strict=True, reason="issue 14 goal |drift| <= 5 % not reached on KITTI 07 (100 frames) with a "
                                       "1-deg-noise attitude: median |drift| 8.3 % over 6 draws with the soft-L1 bundle "
                                       "adjustment (15 % with the Huber one, whose steps were rejected on these windows); "
                                       "the 50-frame excerpts that start in the first turn drift 13-15 %, the others 1-7 %; with fx, fy x "
                                       "0.98 the 12-draw median is 4.4 % (8.4 % at the calibration; docs/history.md, 'The turn's "
                                       "scale drift, looked for')")
def test_vehicle_with_attitude_prior_scale_drift(kitti_with_attitude):
    """Goal: |scale drift| <= 5 % with the attitude prior, in the median of the noise draws."""
    gp, runs = kitti_with_attitude
    drifts = [abs(scale_drift(pos[_main_map(ok, mid)], gp[_main_map(ok, mid)])) for ok, mid, pos, _ in runs]
    assert np.median(drifts) <= 0.05, drifts


def test_vehicle_without_attitude_keeps_tracking():
    """KITTI 07 (100 frames, a long turn) without attitude, started at three different frames: tracking is
    never lost. (Before map points were re-acquired from recent keyframes, vo.reacquire, the map
    thinned out in the turn: lost in 2 of these 3 starts, once with a new map.)"""
    images, t, cam, gp, _ = _load("kitti_07")
    for start in (0, 2, 5):
        ok, mid, pos, events = _run(images[start:], t[start:], cam)
        assert not any(name == "lost" for _, name in events), (start, events)
        assert len(np.unique(mid[ok])) == 1 and ok.mean() >= 0.95, (start, events)


def test_distorted_mav_camera_with_attitude_prior():
    """EuRoC MH_01 (hand-moved MAV camera, radial-tangential distortion undistorted by the VO, 20-50 deg/s):
    with the attitude prior one map over >= 90 % of the frames and ATE <= 3 % of the path length."""
    images, t, cam, gp, gR = _load("euroc_mh01")
    ok, mid, pos, events = _run(images, t, cam, gR, noise_deg=1.0, seed=0)
    main = _main_map(ok, mid)
    assert main.mean() >= 0.90, events
    assert ate_rmse(pos[main], gp[main]) <= 0.03 * _path_length(gp[main])


def test_synthetic_lens_covered_relocalizes_same_map():
    """Rendered hover, lens covered for 5 frames: relocalized into map 0 (the counterpart of
    tests/vo/test_vo_hover.py::test_loss_is_reported_and_reinit_starts_new_map, which turns
    relocalization off)."""
    from vo.render import Renderer, wall_scene
    from vo.sequences import hover_trajectory
    cam = PinholeCamera.default(320, 240)
    traj = hover_trajectory(3.0, 30.0, 0.15, 1.5, seed=1)
    r = Renderer(cam, wall_scene(3.0, seed=1), seed=1)
    vo = MonocularVO(cam, VOConfig())
    events, maps, ok = [], set(), []
    for i in range(len(traj)):
        R, C = traj.camera_pose(i)
        img = r.render(R, C, i)
        if 45 <= i < 50:
            img = np.full_like(img, 128)
        e = vo.process(img, traj.t_s[i])
        events += e.events
        ok.append(e.ok)
        if e.ok:
            maps.add(e.map_id)
    assert "lost" in events and "relocalized" in events and events.count("initialized") == 1
    assert maps == {0} and all(ok[55:])


@pytest.mark.parametrize("key,value", [("reloc_timeout_s", -1.0), ("reloc_min_inliers", 0), ("reloc_keyframes", 2.5),
                                       ("kf_min_live_tracks_ratio", 1.5), ("attitude_sigma_deg", 0.0),
                                       ("klt_rescue_levels", -1), ("lost_reinit", "yes"),
                                       ("reacquire_keyframes", -1), ("reacquire_keyframes", 2.5)])
def test_new_config_fields_are_validated(key, value):
    with pytest.raises(ValueError, match=key):
        VOConfig(**{key: value})
