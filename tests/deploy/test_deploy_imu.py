"""The accelerometer path of the inertial estimator (issue 18): MuJoCo's sensor in the SITL, its HIGHRES_IMU
publication, and the MAVLink readers' units (HIGHRES_IMU m/s², SCALED_IMU milli-g)."""
import os

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from deploy.vehicles.imu import (G_STANDARD, ImuNoise, ImuSample, ImuWire, highres_imu_fields,  # noqa: E402
                                 imu_from_mavlink, world_vertical_accel)

M = mavutil.mavlink


def _wire(msg):
    """``msg`` packed and parsed as it crosses a MAVLink link (float32 / int16 fields)."""
    tx, rx = M.MAVLink(None, srcSystem=1, srcComponent=1), M.MAVLink(None)
    return rx.parse_buffer(bytes(msg.pack(tx)))[-1]


def test_scaled_imu_is_read_in_milli_g():
    # level at rest: FRD specific force (0, 0, -1 g) = zacc -1000 mG; 1 mG = 9.80665e-3 m/s²
    for cls in (M.MAVLink_scaled_imu_message, M.MAVLink_scaled_imu2_message, M.MAVLink_scaled_imu3_message):
        s = imu_from_mavlink(_wire(cls(12345, 100, -50, -1000, 0, 0, 0, 0, 0, 0, 0)))
        assert s.source == cls.msgname and s.valid
        np.testing.assert_allclose(s.accel_frd_mps2, [0.980665, -0.4903325, -G_STANDARD], rtol=1e-12)
        assert s.t_s == pytest.approx(12.345)            # time_boot_ms


def test_highres_imu_is_read_in_mps2_and_needs_its_accel_flags():
    fields = highres_imu_fields(ImuSample(t_s=3.25, accel_frd_mps2=np.array([0.5, -0.25, -9.75])))
    s = imu_from_mavlink(_wire(M.MAVLink_highres_imu_message(**fields)))
    assert s.source == "HIGHRES_IMU" and s.valid and s.t_s == pytest.approx(3.25)       # time_usec
    np.testing.assert_allclose(s.accel_frd_mps2, [0.5, -0.25, -9.75], rtol=1e-7)       # float32 on the wire
    bad = imu_from_mavlink(_wire(M.MAVLink_highres_imu_message(**dict(fields, fields_updated=0b1000))))
    assert not bad.valid                                                                # gyro only: no accel
    assert imu_from_mavlink(_wire(M.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3))) is None


def test_world_vertical_accel_rotates_body_frd_and_removes_gravity():
    level = ImuSample(0.0, np.array([0.0, 0.0, -9.81]))
    assert world_vertical_accel(level, np.eye(3)) == pytest.approx(0.0, abs=1e-12)
    # tilted 20° about body x (FLU) while climbing at 1 m/s²: the body reads (0, sin, cos)·|f| in FLU
    a = np.radians(20.0)
    R = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    f_world = np.array([0.0, 0.0, 9.81 + 1.0])
    f_flu = R.T @ f_world
    s = ImuSample(0.0, f_flu * np.array([1.0, -1.0, -1.0]))
    assert world_vertical_accel(s, R) == pytest.approx(1.0, abs=1e-12)


def test_sitl_accelerometer_is_the_integrated_acceleration():
    """MuJoCo's accelerometer averaged over a tick's substeps, rotated to the world, is exactly Δv/T + g (Euler)."""
    from deploy.vehicles.simquad import SimQuad
    q = SimQuad("ardrone", start_on_ground=False, seed=3)
    q.armed = True
    for k in range(40):
        v = q.vel
        q.step(0.6 * np.sin(0.3 * k), (0.4, -0.3))
        np.testing.assert_allclose(q.specific_force_world, (q.vel - v) / q.dt_s + [0.0, 0.0, 9.81], atol=1e-9)
        np.testing.assert_allclose(q.R_wb @ q.specific_force_flu, q.specific_force_world, atol=0.05)


def test_sitl_publishes_one_highres_imu_sample_per_tick():
    from deploy.vehicles.sim import SimVehicle
    v = SimVehicle(seed=5, imu=ImuNoise(noise_density=1e-9, bias_initial=0.0, bias_walk=0.0), link_loss_at_s=0.5)
    v.arm()
    v.takeoff()
    assert v.imu_samples() == []
    got, truth, air = [], [], []
    for _ in range(40):
        vz, air_before = v.quad.vel[2], not v.quad.on_ground
        st = v.tick(0.0, (0.0, 0.0))
        truth.append((v.quad.vel[2] - vz) / v.quad.dt_s)
        air.append(air_before and not v.quad.on_ground)
        got += [(st, s) for s in v.imu_samples()]
    assert len(got) == 40 and all(s.source == "HIGHRES_IMU" and s.valid for _, s in got)
    assert [s.t_s for _, s in got] == [st.t_s for st, _ in got]                      # stamped at the tick's end
    a = np.array([world_vertical_accel(s, st.R_wb) for st, s in got])
    air = np.array(air)
    assert air.sum() >= 20
    # in the air: the true acceleration (float32 on the wire, the tick-end attitude); on the ground: at rest
    np.testing.assert_allclose(a[air], np.array(truth)[air], atol=2e-3)
    assert np.ptp(np.array(truth)[air]) > 0.5                 # it took off: there was acceleration to see
    np.testing.assert_allclose(a[:2], 0.0, atol=1e-5)
    for _ in range(10):
        v.tick(0.0, (0.0, 0.0))
    assert len(v.imu_samples()) == 9                          # 0.41 .. 0.49 s
    for _ in range(20):                                       # the link is down from 0.5 s: nothing arrives
        v.tick(0.0, (0.0, 0.0))
    assert v.imu_samples() == []


def test_sitl_imu_noise_and_bias_follow_the_grade():
    from deploy.vehicles.imu import ImuModel
    m = ImuModel(ImuNoise(noise_density=4e-3, bias_initial=0.0, bias_walk=0.0), seed=1)
    dt = 0.01
    x = np.array([m.sample(i * dt, [0.0, 0.0, 9.81], dt).accel_flu_mps2 for i in range(20000)])
    np.testing.assert_allclose(x.std(axis=0), 4e-3 / np.sqrt(dt), rtol=0.03)         # N √rate per sample
    np.testing.assert_allclose(x.mean(axis=0), [0.0, 0.0, 9.81], atol=2e-3)
    b = ImuModel(ImuNoise(noise_density=1e-9, bias_initial=0.3, bias_walk=0.0), seed=2)
    s0 = b.sample(0.0, [0.0, 0.0, 9.81], dt).accel_flu_mps2
    s1 = b.sample(dt, [0.0, 0.0, 9.81], dt).accel_flu_mps2
    np.testing.assert_allclose(s0, s1, atol=1e-6)               # a constant bias (no walk)
    assert np.abs(s0 - [0.0, 0.0, 9.81]).max() > 1e-3


def test_imu_wire_roundtrip_and_mavlink_vehicle_reads_one_imu_kind():
    s = ImuWire().roundtrip(ImuSample(1.5, np.array([0.1, 0.2, -9.7])))
    assert s.source == "HIGHRES_IMU" and s.t_s == pytest.approx(1.5)
    from deploy.vehicles.mavlink import MavlinkVehicle
    v = MavlinkVehicle("udpout:127.0.0.1:9", mass_kg=0.42, hover_thrust_norm=0.5, lockstep=True)
    v._handle_imu(_wire(M.MAVLink_scaled_imu2_message(2000, 0, 0, -1000, 0, 0, 0, 0, 0, 0, 0)), "SCALED_IMU2")
    hi = M.MAVLink_highres_imu_message(**highres_imu_fields(ImuSample(2.01, np.array([0.0, 0.0, -9.0]))))
    v._handle_imu(_wire(hi), "HIGHRES_IMU")          # a second IMU kind: ignored, one IMU feeds the filter
    out = v.imu_samples()
    assert v.imu_source == "SCALED_IMU2" and len(out) == 1
    assert out[0].t_s == pytest.approx(2.0) and out[0].accel_frd_mps2[2] == pytest.approx(-G_STANDARD)
    assert v.imu_samples() == []
