"""SITL realism effects: each one on vs off changes what it should; all off = today's SITL step, bit for bit."""
import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from diffscale.vehicle import G, autopilot, drag_force
from deploy.vehicles import realism as RE
from deploy.vehicles.realism import RealismConfig, RealismError
from deploy.vehicles.sim_camera import SimCamera
from deploy.vehicles.simquad import SimQuad

ROOT = Path(__file__).resolve().parents[2]
OFF = RealismConfig.off()


def _only(*effects) -> RealismConfig:
    return dataclasses.replace(OFF, **{e: True for e in effects})


def _airborne(realism, seed=3) -> SimQuad:
    q = SimQuad("ardrone", seed=seed, start_on_ground=False, realism=realism)
    q.armed = True
    return q


# --------------------------------------------------------------------------- off = the study's twin

def test_all_off_is_todays_sitl_step_bit_for_bit():
    """The offboard step with every effect off equals the pre-realism step (written out here)."""
    q = _airborne(OFF)
    ref = _airborne(None)                   # the same start; stepped by hand below as the SITL did
    rng = np.random.default_rng(0)
    for i in range(150):
        u, a = float(rng.normal(0, 0.3)), rng.normal(0, 0.5, 2)
        q.step(u, a, mode="offboard")
        for _ in range(ref.vs.n_substeps):
            qp, qv = ref.data.qpos, ref.data.qvel
            ref.data.ctrl[:] = autopilot(ref.vs, qp, qv, u, a, np)
            ref.data.xfrc_applied[1, 0:3] = drag_force(ref.vs, qv[0:3].copy(), ref.wind + ref.gust, np)
            ref._mujoco.mj_step(ref.model, ref.data)
        ref.t_s += ref.dt_s
    np.testing.assert_array_equal(q.data.qpos, ref.data.qpos)
    np.testing.assert_array_equal(q.data.qvel, ref.data.qvel)
    assert np.all(np.abs(q.pos - q.home) < 1.0)


def test_camera_effects_off_render_exactly_as_before():
    cam = SimCamera(4.0, width_px=160, height_px=120, camera_fps=100.0, camera_latency_s=0.0, realism=OFF, seed=5)
    ref = SimCamera(4.0, width_px=160, height_px=120, camera_fps=100.0, camera_latency_s=0.0, seed=5)
    R, C = np.eye(3), np.array([0.0, 0.0, 1.0])
    fr = cam.poll(0.0, lambda t: (R, C + [0.0, t, 0.0]))
    np.testing.assert_array_equal(fr.image, ref.render(0.0, R, C))


# --------------------------------------------------------------------------- vehicle effects

def test_thrust_curve_hover_is_right_the_slope_is_not():
    f_max, f_h, kappa = 2.5, 0.42 * G / 4, 0.4
    at = lambda f: float(RE.rotor_forces(f, f_max_n=f_max, f_hover_n=f_h, kappa=kappa, thrust_scale=1.0))  # noqa
    assert at(f_h) == pytest.approx(f_h, rel=1e-12)            # the autopilot's hover setting is right at first
    slope = (at(1.01 * f_h) - at(0.99 * f_h)) / (0.02 * f_h)
    x_h = RE.curve_hover_fraction(f_h / f_max, kappa)
    assert slope == pytest.approx(x_h * f_max * (1 - kappa + 2 * kappa * x_h) / f_h, rel=1e-3)
    assert abs(slope - 1.0) > 0.1                               # but the local thrust slope differs
    assert at(0.5 * f_h) < 0.5 * f_h                            # a convex curve: less thrust below hover
    # in the SITL: the same rotor command gives another thrust with the curve on, the same at hover
    q_on, q_off = _airborne(_only("thrust_curve")), _airborne(OFF)
    cmd = np.array([0.5, 1.0, 1.5, 2.0])
    assert np.allclose(q_off._rotors(cmd), cmd)
    on = q_on._rotors(cmd)
    assert np.all(np.abs(on - cmd) > 1e-3) and on[0] < cmd[0]
    assert q_on._rotors(np.full(4, f_h)) == pytest.approx(np.full(4, f_h))


def test_battery_sag_makes_the_hover_thrust_drift():
    cfg = _only("battery_sag")
    q = _airborne(cfg)
    f_h = q.cfg.mass_kg * G / 4
    assert q._rotors(np.full(4, f_h)) == pytest.approx(np.full(4, f_h))
    for _ in range(100):                                        # 1 s armed: the clock runs
        q.step(0.0, (0.0, 0.0), mode="offboard")
    assert q.armed_s == pytest.approx(1.0)
    q.armed_s = 600.0                                           # 10 min: -10 % with the default 1 %/min
    assert q._rotors(np.full(4, f_h)) == pytest.approx(np.full(4, 0.9 * f_h))
    # the command that hovers rises by 1/0.9 (the mixer is linear)
    assert q._rotors(np.full(4, f_h / 0.9)) == pytest.approx(np.full(4, f_h))
    assert _airborne(OFF)._rotors(np.full(4, f_h)) == pytest.approx(np.full(4, f_h))


def test_rotor_drag_opposes_the_air_relative_velocity():
    k_xy, k_z = 0.07, 0.01
    f = RE.rotor_drag_force(np.eye(3), [1.0, -2.0, 0.5], k_xy, k_z)
    np.testing.assert_allclose(f, [-0.07, 0.14, -0.005])
    yaw90 = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    np.testing.assert_allclose(RE.rotor_drag_force(yaw90, [1.0, 0.0, 0.0], k_xy, k_z), [-0.07, 0.0, 0.0], atol=1e-15)
    pitch90 = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])   # body z along world x
    np.testing.assert_allclose(RE.rotor_drag_force(pitch90, [1.0, 0.0, 0.0], k_xy, k_z), [-0.01, 0.0, 0.0], atol=1e-15)
    # in the SITL: the applied force differs by the rotor drag at 1 m/s forward
    forces = {}
    for name, cfg in (("on", _only("rotor_drag")), ("off", OFF)):
        q = _airborne(cfg)
        q.data.qvel[0:3] = (1.0, 0.0, 0.0)
        q.step(0.0, (0.0, 0.0), mode="offboard")
        forces[name] = q.data.xfrc_applied[1, 0:3].copy()
    assert forces["on"][0] - forces["off"][0] == pytest.approx(-k_xy, rel=0.05)


# --------------------------------------------------------------------------- camera effects

def _cam(cfg, **kw):
    return SimCamera(3.0, width_px=160, height_px=120, camera_fps=30.0, camera_latency_s=0.0, realism=cfg, noise_sigma=0.0,
                     seed=1, **kw)


def _moving(v_mps=3.0):
    return lambda t: (np.eye(3), np.array([0.0, v_mps * t, 1.0]))


def test_motion_blur_smears_a_moving_frame_and_leaves_a_static_one():
    cfg = dataclasses.replace(_only("motion_blur"), exposure_s=0.03, blur_samples=4)     # a long exposure
    static = lambda t: (np.eye(3), np.array([0.0, 0.1, 1.0]))     # noqa: E731
    sharp = _cam(OFF).poll(0.1, static).image
    np.testing.assert_array_equal(_cam(cfg).poll(0.1, static).image, sharp)
    moving_sharp = _cam(OFF).poll(0.1, _moving()).image
    moving_blur = _cam(cfg).poll(0.1, _moving()).image
    diff = np.abs(moving_blur.astype(float) - moving_sharp.astype(float))
    assert diff.mean() > 2.0
    # blur removes high-frequency energy along the motion (image x for a sideways move)
    hf = lambda im: np.mean(np.abs(np.diff(im.astype(float), axis=1)))   # noqa: E731
    assert hf(moving_blur) < 0.95 * hf(moving_sharp)


def test_rolling_shutter_reads_rows_at_their_own_times():
    cfg = _only("rolling_shutter")
    cam = _cam(cfg)
    rows = cam.row_capture_times(1.0)
    assert rows[-1] - rows[0] == pytest.approx(cfg.rolling_shutter_readout_s * (1 - 1 / cfg.rolling_shutter_bands))
    assert np.all(np.diff(rows) >= 0) and np.mean(rows) == pytest.approx(1.0)
    np.testing.assert_array_equal(_cam(OFF).row_capture_times(1.0), np.full(120, 1.0))
    t_cap = 2 / 30
    img = cam.poll(t_cap, _moving()).image
    # each band is what a global-shutter camera sees at that band's readout time
    edges = np.linspace(0, 120, cfg.rolling_shutter_bands + 1).round().astype(int)
    for b in (0, cfg.rolling_shutter_bands - 1):
        r0, r1 = edges[b], edges[b + 1]
        t_b = t_cap + cfg.rolling_shutter_readout_s * ((r0 + r1) / (2.0 * 120) - 0.5)
        ref = _cam(OFF).render(t_b, *_moving()(t_b))          # (band warps round to within one gray level)
        assert np.abs(img[r0:r1].astype(int) - ref[r0:r1]).max() <= 1
    assert np.abs(img.astype(float) - _cam(OFF).poll(t_cap, _moving()).image).mean() > 2.0


def test_frame_jitter_moves_capture_times():
    def stamps(cfg):
        cam = _cam(cfg)
        out = []
        for i in range(300):
            fr = cam.poll(i * 0.01, lambda t: (np.eye(3), np.zeros(3) + [0, 0, 1.0]))
            if fr is not None:
                out.append(fr.capture_t_s)
        return np.array(out)
    off, on = stamps(OFF), stamps(_only("frame_jitter"))
    np.testing.assert_allclose(off, np.arange(len(off)) / 30.0, atol=1e-12)
    k = np.round(on * 30.0)
    err = on - k / 30.0
    assert 0.5e-3 < np.std(err[1:]) < 1.5e-3 and np.all(np.diff(on) > 0)


# --------------------------------------------------------------------------- config and flags

def test_config_validation_names_key_and_value():
    with pytest.raises(RealismError, match=r"realism.thrust_curve_kappa = 2.0: expected a number in \[0.0, 0.9\]"):
        RealismConfig(thrust_curve_kappa=2.0)
    with pytest.raises(RealismError, match="realism.blur_samples = 0"):
        RealismConfig(blur_samples=0)
    with pytest.raises(RealismError, match="realism.rotor_drag = 'yes'"):
        RealismConfig(rotor_drag="yes")
    with pytest.raises(RealismError, match="effect 'fog' is unknown"):
        RealismConfig().without("fog")
    assert not RE.parse_realism_flags("off", []).any_on
    c = RE.parse_realism_flags("on", ["rotor_drag", "frame_jitter"])
    assert not c.rotor_drag and not c.frame_jitter and c.thrust_curve and c.motion_blur


def test_fly_records_the_resolved_realism_config(tmp_path):
    log = tmp_path / "log"
    r = subprocess.run([sys.executable, str(ROOT / "deploy" / "fly.py"), "--vehicle", "sim", "--rate-hz", "50",
                        "--sim-no-rotor-drag", "--log", str(log)], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert r.returncode == 2                     # refused (rate): the summary still records the config
    s = json.loads((log / "summary.json").read_text())
    assert s["realism"] == dataclasses.asdict(RealismConfig(rotor_drag=False))
    assert s["camera"] == {"rate_hz": 30.0, "latency_s": 0.05}
