"""The inertial estimator's flight logic (deploy/runtime_inertial.py, issue 18) on a synthetic vertical plant:
VO at 30 fps with latency and white noise, an accelerometer per tick, the controller's own thrust closing the
loop. No MuJoCo, no VO: what is asserted is the estimator's behaviour (excitation, alignment, convergence
against its own std, failures that hold instead of guessing). The SITL flight is in test_deploy_sitl.py."""
import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from deploy.artifact import load_artifact
from deploy.runtime_inertial import InertialConfig, InertialEstimator, vo_noise_at_window, vo_noise_from_frames
from deploy.vehicles.imu import ImuSample
from diffscale import law as L

ART = load_artifact(Path(__file__).resolve().parents[2] / "deploy" / "estimator_sitl.json")


class Plant:
    """m z'' = u + disturbance (thrust offset, N); the VO sees z / λ + noise at ``fps`` after ``latency_s``."""

    def __init__(self, scale, *, seed=0, vo_sigma_m=1e-3, accel_density=2e-3, bias=0.03, fps=30.0, latency_s=0.05,
                 respond=True, imu_until_s=math.inf, map_change_at_s=math.inf):
        self.lam, self.rng = scale, np.random.default_rng(seed)
        self.dt, self.m = ART.dt_s, float(ART.vehicle["mass_kg"])
        self.z, self.v, self.t = 1.5, 0.0, 0.0
        self.sig, self.N, self.bias, self.respond = vo_sigma_m, accel_density, bias, respond
        self.fps, self.lat, self.imu_until, self.map_at = fps, latency_s, imu_until_s, map_change_at_s
        self.pending, self.sample, self.imu_q, self.next_frame = [], None, [], 0.0

    def imu(self):
        out, self.imu_q = self.imu_q, []
        return out

    def tick(self, u):
        a = (u / self.m if self.respond else 0.0) + 0.02 * self.rng.normal()
        self.v += a * self.dt
        self.z += self.v * self.dt
        self.t = round(self.t + self.dt, 9)
        if self.t <= self.imu_until:
            f = a + 9.81 + self.bias + self.N / math.sqrt(self.dt) * self.rng.normal()
            self.imu_q.append(ImuSample(self.t, np.array([0.0, 0.0, -f])))      # FRD, level
        if self.t >= self.next_frame - 1e-9:                                      # capture
            self.next_frame += 1.0 / self.fps
            map_id = int(self.t >= self.map_at)
            k = 1.0 if map_id == 0 else 1.5                                        # a new map has a new scale
            pos = np.array([0.0, 0.0, (self.z + self.sig * self.rng.normal()) / (self.lam * k)])
            self.pending.append((self.t + self.lat, SimpleNamespace(t_s=self.t, pos=pos, vel=np.array(
                [0.0, 0.0, self.v / (self.lam * k)]), ok=True, map_id=map_id)))
        new = False
        while self.pending and self.pending[0][0] <= self.t + 1e-9:                # arrival after the latency
            self.sample, new = self.pending.pop(0)[1], True
        return SimpleNamespace(t_s=self.t, R_wb=np.eye(3)), new


def fly(plant, cfg=None, seconds=40.0, stop_when_done=True):
    est = InertialEstimator(ART, plant.imu, cfg or InertialConfig())
    st, new = plant.tick(0.0)
    while plant.sample is None:
        st, new = plant.tick(0.0)
    est.reset(plant.sample.pos)
    cmds, events = [], []
    for _ in range(int(seconds / plant.dt)):
        events += est.observe(st, plant.sample, new)
        cmd = est.step(plant.sample.pos, plant.sample.vel, True)
        cmds.append(cmd)
        st, new = plant.tick(cmd.u_z)
        if stop_when_done and est.in_rtf and len(cmds) > 0 and est.phase_name == "failed":
            break
    return est, cmds, events


def test_vo_noise_measures():
    rng = np.random.default_rng(0)
    z = 0.3 + 2e-3 * rng.normal(size=3000)
    assert vo_noise_from_frames(z) == pytest.approx(2e-3, rel=0.06)
    t = np.arange(3000) / 30.0
    # white frame noise interpolated at the window's points: sqrt(6 σ²)/√6 = σ at most
    assert 0.6 * 2e-3 < vo_noise_at_window(t, z, 0.25) <= 1.1 * 2e-3
    # a tracked VO's error wanders (a random walk here): frame to frame it looks small, at the window it is not
    wander = 0.3 + 2e-4 * rng.normal(size=3000) + np.cumsum(3e-4 * rng.normal(size=3000))
    assert vo_noise_at_window(t, wander, 0.25) > 1.5 * vo_noise_from_frames(wander)


def test_estimate_lands_within_its_own_std_and_hands_over_to_rtf():
    zs = []
    for seed in range(10):
        lam = [0.4, 1.3, 3.5][seed % 3]
        est, cmds, events = fly(Plant(lam, seed=seed), seconds=30.0)
        assert est.estimated and est.phase == L.DONE and est.vision_ok, (seed, est.failure)
        names = [e[0] for e in events]
        assert names[:2] == ["inertial_excite", "inertial_estimate"]
        sd = est.rel_sd_at_estimate
        assert 0 < sd < est.cfg.tol
        zs.append((est.scale / lam - 1.0) / sd)
        f = est.summary_fields()
        assert f["estimator"] == "inertial" and f["scale_est"] == est.scale and f["inertial"]["windows"] >= 10
        assert f["inertial"]["excitation_vo2"] >= f["inertial"]["required_excitation_vo2"]
        assert all(abs(c.u_z) <= est.static.u_max for c in cmds)
        i = next(k for k, c in enumerate(cmds) if c.phase == L.DONE)
        assert all(c.k == 0.0 for c in cmds[i:])             # the excitation stopped at the estimate
        assert max(abs(c.k) for c in cmds[:i]) == pytest.approx(est.mass_kg * est.accel_amp, rel=0.02)
        np.testing.assert_allclose(est.rtf_hold_vo()[2] * est.scale, est.law.state.z_hold)
    zs = np.abs(zs)
    # calibrated: |z| mostly below 2 and never beyond 4 (the tolerance is the filter's own std, not the data's)
    assert np.mean(zs < 2.0) >= 0.7 and zs.max() < 4.0, zs


def test_no_excitation_means_no_estimate_hold_and_land():
    """A vehicle that does not move (the thrust does nothing): the filter must say 'not enough excitation'."""
    cfg = InertialConfig(timeout_s=12.0)
    est, cmds, events = fly(Plant(1.3, seed=3, respond=False), cfg, seconds=20.0, stop_when_done=False)
    assert est.phase_name == "failed" and not est.estimated and est.in_rtf and est.phase == L.FAILED
    assert not est.vision_ok                                  # no scaled VO to the autopilot's EKF without a scale
    assert [e[0] for e in events][-1] == "not_enough_excitation"
    assert "not enough excitation" in est.failure
    i = next(k for k, c in enumerate(cmds) if c.phase == L.FAILED)
    assert all(c.k == 0.0 for c in cmds[i:])                  # no excitation after the failure, the hold goes on
    f = est.summary_fields()
    assert f["scale_est"] is None and f["t_est_s"] is None and f["inertial"]["failure"] == est.failure
    assert f["inertial"]["excitation_vo2"] < f["inertial"]["required_excitation_vo2"]
    est.set_rtf_offset([1.0, 0.0, 0.0])                       # no metric scale: no waypoint
    np.testing.assert_allclose(est.rtf_hold_vo(), est._pos0)


def test_imu_loss_fails_the_estimate():
    est, cmds, events = fly(Plant(1.3, seed=4, imu_until_s=5.0), seconds=10.0, stop_when_done=False)
    assert est.phase_name == "failed" and [e[0] for e in events][-1] == "imu_lost"
    assert not est.estimated


def test_new_vo_map_restarts_the_filter():
    est, cmds, events = fly(Plant(1.3, seed=5, map_change_at_s=4.5), seconds=30.0)
    names = [e[0] for e in events]
    assert "inertial_restart" in names and est.estimated
    # the estimate is of the new map's scale (1.5 λ), from windows after the restart only
    assert est.scale / (1.3 * 1.5) - 1.0 == pytest.approx(0.0, abs=4 * est.rel_sd_at_estimate)


def test_config_is_checked():
    with pytest.raises(ValueError, match="accel_mps2"):
        InertialConfig(accel_mps2=3.0)
    with pytest.raises(ValueError, match="freq_hz"):
        InertialConfig(freq_hz=20.0)
    with pytest.raises(ValueError, match="timeout_s"):
        InertialConfig(timeout_s=float("nan"))
