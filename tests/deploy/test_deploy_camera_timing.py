"""Camera rate and latency in the flight loop: frames at the camera rate, stamped at capture, arriving
``latency`` later, held between frames; the preflight refuses a camera the artifact was not tuned for."""
import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from deploy.artifact import ArtifactError, build_artifact, check_matches, load_artifact, validate, write_artifact
from deploy.frame_feed import FrameFeed
from deploy.vehicles.realism import RealismConfig
from vo.geometry import rodrigues
from deploy.vehicles.sim import SimVehicle

ROOT = Path(__file__).resolve().parents[2]
SITL_ARTIFACT = ROOT / "deploy" / "estimator_sitl_handset.json"     # frozen before the camera block existed
TICK_S = 0.01


class _FakeVO:
    """Records what the flight loop feeds the VO; 'position' = how far the image is from the first one."""

    def __init__(self):
        self.calls, self.ref = [], None

    def process(self, img, t_s, attitude=None):
        from deploy.vo_adapter import VOSample
        if self.ref is None:
            self.ref = img.astype(float)
        d = float(np.mean(np.abs(img.astype(float) - self.ref)))
        self.calls.append((t_s, None if attitude is None else np.array(attitude)))
        return VOSample(t_s=t_s, ok=True, pos=np.array([d, 0.0, 0.0]), vel=np.zeros(3), state="tracking", map_id=0,
                        n_tracked=100, n_map_points=100)


def _fly_ground(fps, latency_s, *, seconds=1.5, step_at_s=None, step_m=0.8):
    """Tick a SITL vehicle standing on the ground through a FrameFeed; optionally teleport it towards the
    wall at ``step_at_s``. Returns per-tick (t, new, sample stamp, 'position') and the vehicle."""
    veh = SimVehicle(camera_fps=fps, camera_latency_s=latency_s, realism=RealismConfig.off(), scene_distance_m=3.0,
                     image_px=(160, 120))
    vo = _FakeVO()
    feed = FrameFeed(veh.frame, vo)
    st = veh.state()
    rows = []
    while st.t_s < seconds - 1e-9:
        feed.record_attitude(st)
        s = feed.update(st)
        rows.append((st.t_s, feed.new, s.t_s if s else np.nan, s.pos[0] if s else np.nan))
        if step_at_s is not None and abs(st.t_s - step_at_s) < 1e-6:
            veh.quad.data.qpos[0] += step_m
        st = veh.tick(0.0, (0.0, 0.0))
    return np.array(rows, float), veh, vo


@pytest.mark.parametrize("fps,latency_s", [(30.0, 0.050), (60.0, 0.030), (100.0, 0.0)])
def test_frames_arrive_at_the_camera_rate_stamped_at_capture(fps, latency_s):
    rows, veh, vo = _fly_ground(fps, latency_s, seconds=2.0)
    t, new, stamp = rows[:, 0], rows[:, 1] > 0, rows[:, 2]
    k = np.arange(int(np.floor((2.0 - TICK_S - latency_s) * fps + 1e-6)) + 1)
    assert new.sum() == len(k)                                            # one frame per camera period
    np.testing.assert_allclose(stamp[new], k / fps, atol=1e-12)           # capture at k / fps
    age = t[new] - stamp[new]                                             # the latency the companion sees
    assert np.all(age >= latency_s - 1e-9) and np.all(age < latency_s + TICK_S)
    # between frames the last sample is held (same stamp, no VO call)
    assert len(vo.calls) == new.sum()
    held = ~new & np.isfinite(stamp)
    assert held.sum() == len(t) - new.sum() - np.count_nonzero(~np.isfinite(stamp))
    i = np.flatnonzero(held)
    np.testing.assert_array_equal(stamp[i], stamp[i - 1])
    # the attitude handed to the VO is the one at capture time; the truth of a frame is its capture pose
    assert all(np.allclose(R, veh.quad.R_wb) for _, R in vo.calls)
    assert np.allclose(veh.camera.true_center(stamp[new][3]), veh.quad.pos)


@pytest.mark.parametrize("fps,latency_s", [(100.0, 0.050), (30.0, 0.050), (30.0, 0.080)])
def test_a_step_in_position_reaches_the_vo_latency_later(fps, latency_s):
    step_at = 0.5
    rows, _, _ = _fly_ground(fps, latency_s, seconds=1.0, step_at_s=step_at)
    t, stamp, d = rows[:, 0], rows[:, 2], rows[:, 3]
    seen = np.flatnonzero(d > 10.0)[0]                     # first tick whose VO sample shows the step
    t_moved = step_at + TICK_S                             # the pose recorded after that tick has moved
    first_capture = np.ceil((t_moved - 0.5 * TICK_S) * fps) / fps
    assert stamp[seen] == pytest.approx(first_capture)
    assert t[seen] - stamp[seen] == pytest.approx(latency_s, abs=TICK_S)
    if fps == 100.0:                                       # a frame per tick: the delay is the latency itself
        assert t[seen] - t_moved == pytest.approx(latency_s, abs=TICK_S + 1e-9)
    assert not np.any(d[:seen] > 10.0)


def test_attitude_from_the_buffer_at_the_capture_stamp():
    """A real camera gives no attitude: the loop looks it up from the autopilot attitudes it buffered."""
    from deploy.vehicles.base import VehicleState
    Rs = {}
    frames = {0.30: (np.zeros((4, 4), np.uint8), 0.25, None)}
    vo = _FakeVO()
    feed = FrameFeed(lambda st: frames.get(round(st.t_s, 2)), vo)
    for i in range(40):
        t = round(i * TICK_S, 2)
        c, s = np.cos(0.1 * i), np.sin(0.1 * i)
        Rs[t] = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
        st = VehicleState(t_s=t, heartbeat_age_s=0.0, R_wb=Rs[t], armed=True, landed=False, mode="offboard")
        feed.record_attitude(st)
        feed.update(st)
    assert len(vo.calls) == 1 and vo.calls[0][0] == 0.25
    np.testing.assert_allclose(vo.calls[0][1], Rs[0.25])
    assert not feed.ok(0.39 + 0.01 + feed.stale_s)         # no new frame for longer than stale_s: invalid
    assert feed.ok(0.30 + feed.stale_s - 0.01)


# --------------------------------------------------------------------------- preflight

def _with_camera(tmp_path, rate_hz=30.0, latency_s=0.05):
    base = load_artifact(SITL_ARTIFACT)
    art = build_artifact(base.law, control=base.control, rate_hz=base.rate_hz, vehicle=base.vehicle,
                         limits=base.limits, metrics=base.metrics, provenance=base.provenance,
                         camera={"rate_hz": rate_hz, "latency_s": latency_s})
    p = write_artifact(art, tmp_path / "cam.json")
    return load_artifact(p), p


def test_artifact_camera_block_round_trip_and_old_artifacts(tmp_path):
    art, p = _with_camera(tmp_path)
    assert art.camera == {"rate_hz": 30.0, "latency_s": 0.05}
    old = load_artifact(SITL_ARTIFACT)                      # frozen before the block existed: unknown
    assert old.camera is None and old.to_json_obj()["sha256"] == old.sha256
    obj = json.loads(p.read_text())
    for bad, msg in [({"rate_hz": 30.0}, "camera.latency_s is missing"),
                     ({"rate_hz": 0.0, "latency_s": 0.05}, "camera.rate_hz [frames/s] = 0.0"),
                     ({"rate_hz": 30.0, "latency_s": 0.05, "fps": 1}, "camera.fps is unknown")]:
        o = dict(obj, camera=bad)
        from deploy.artifact import checksum
        o["sha256"] = checksum(o)
        with pytest.raises(ArtifactError, match=msg.replace("[", r"\[").replace("]", r"\]")):
            validate(o)


def test_preflight_refuses_a_camera_the_artifact_was_not_tuned_for(tmp_path):
    art, _ = _with_camera(tmp_path)
    kw = dict(control="thrust", rate_hz=100.0, mass_kg=0.42)
    assert check_matches(art, **kw, camera_rate_hz=31.0, camera_latency_s=0.059) == []      # within 5 % / 1 tick
    with pytest.raises(ArtifactError, match="camera 60 fps but the artifact was tuned for 30 fps"):
        check_matches(art, **kw, camera_rate_hz=60.0, camera_latency_s=0.05)
    with pytest.raises(ArtifactError, match="camera latency 80 ms but the artifact was tuned for 50 ms"):
        check_matches(art, **kw, camera_rate_hz=30.0, camera_latency_s=0.08)
    with pytest.raises(ArtifactError, match="tuned for a 30 fps camera with 50 ms latency"):
        check_matches(art, **kw, camera_rate_hz=None, camera_latency_s=None)
    old = load_artifact(SITL_ARTIFACT)
    w = check_matches(old, **kw, camera_rate_hz=60.0, camera_latency_s=0.05)              # unknown: warn only
    assert len(w) == 1 and "no camera block" in w[0]
    assert dataclasses.replace(art, camera=None).camera is None


def test_fly_refuses_to_arm_with_a_mismatched_camera(tmp_path):
    _, p = _with_camera(tmp_path)
    log = tmp_path / "log"
    r = subprocess.run([sys.executable, str(ROOT / "deploy" / "fly.py"), "--vehicle", "sim", "--artifact", str(p),
                        "--sim-camera-fps", "60", "--sim-camera-latency-ms", "50", "--log", str(log)],
                       capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert r.returncode == 2, r.stderr[-2000:]
    s = json.loads((log / "summary.json").read_text())
    assert "camera 60 fps but the artifact was tuned for 30 fps" in s["refused"]
    assert s["camera"] == {"rate_hz": 60.0, "latency_s": 0.05}


def test_capture_frames_stamps_a_real_camera_at_read_time_minus_latency(tmp_path):
    """``deploy.camera.CaptureFrames`` on a video file: new frames only, stamped read time - latency, no attitude."""
    import time

    import cv2

    from deploy.camera import CaptureFrames
    from deploy.vehicles.base import VehicleState
    from vo.camera import PinholeCamera
    path = str(tmp_path / "clip.avi")
    w = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"MJPG"), 50.0, (64, 48), False)
    if not w.isOpened():
        pytest.skip("OpenCV cannot write MJPG here")
    for i in range(20):
        w.write(np.full((48, 64), 10 * i, np.uint8))
    w.release()
    cam = PinholeCamera(60.0, 60.0, 32.0, 24.0, 64, 48, ())
    src = CaptureFrames(path, cam, latency_s=0.040)
    try:
        got, t0 = [], time.monotonic()
        while len(got) < 5 and time.monotonic() - t0 < 5.0:
            t = time.monotonic() - t0
            fr = src(VehicleState(t_s=t, heartbeat_age_s=0.0, R_wb=np.eye(3), armed=True, landed=False, mode="x"))
            if fr is not None:
                got.append((t, fr))
            time.sleep(0.005)
    finally:
        src.close()
    assert len(got) == 5
    for t, (img, t_cap, R) in got:
        assert img.shape == (48, 64) and R is None
        assert t - 0.040 - 0.05 < t_cap <= t - 0.040 + 1e-9           # read at most a few ms before this tick
    assert np.all(np.diff([fr[1] for _, fr in got]) > 0)


def test_attitude_buffer_gives_the_gyro_rate_at_a_capture_stamp():
    from deploy.frame_feed import AttitudeBuffer
    w = np.array([0.3, -1.1, 0.6])                  # body rate, rad/s
    buf = AttitudeBuffer()
    R0 = rodrigues([0.05, 0.1, -0.2])
    for i in range(40):                              # 100 Hz ticks
        buf.record(i * 0.01, R0 @ rodrigues(w * i * 0.01))
    np.testing.assert_allclose(buf.rate_at(0.2), w, rtol=1e-6)
    np.testing.assert_allclose(buf.rate_at(0.39), w, rtol=1e-6)      # newest record: one-sided
    assert AttitudeBuffer().rate_at(0.0) is None


def test_frame_feed_hands_the_vo_the_body_rate_only_for_a_rolling_shutter_camera():
    from types import SimpleNamespace
    from vo.camera import PinholeCamera
    seen = []

    class VO:
        def __init__(self, readout_s):
            self.camera = dataclasses.replace(PinholeCamera.default(64, 48), readout_s=readout_s)

        def process(self, img, t, attitude=None, **kw):
            seen.append(kw.get("body_rate"))
            return SimpleNamespace(ok=True)

    w = np.array([0.0, 0.8, 0.0])
    for readout in (0.0, 0.02):
        feed = FrameFeed(lambda st: (np.zeros((48, 64), np.uint8), st.t_s - 0.05, None), VO(readout))
        for i in range(10):
            st = SimpleNamespace(t_s=i * 0.01, R_wb=rodrigues(w * i * 0.01))
            feed.record_attitude(st)
            feed.update(st)
    assert all(b is None for b in seen[:10])
    np.testing.assert_allclose(seen[-1], w, rtol=1e-6)
