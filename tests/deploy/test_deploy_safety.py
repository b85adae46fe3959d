"""Failsafe state machine and output clamps (pure logic), and the MAVLink frame/thrust mappings."""
import math

import numpy as np
import pytest

from deploy.artifact import LIMIT_SPECS
from deploy.safety import LAND, LEVEL_HOLD, NOMINAL, SafetyMonitor, clamp_command
from deploy.vehicles import frames as F

LIM = {k: v[3] for k, v in LIMIT_SPECS.items()}
DT = 0.01


def _run(mon, n, **kw):
    base = dict(vo_ok=True, map_id=0, heartbeat_age_s=0.0, adapting=True, in_rtf=False, scale=1.0,
                vo_pos=np.zeros(3), hold_vo=None)
    base.update(kw)
    evs = []
    for i in range(n):
        evs += mon.update(mon._t, **base)
        mon._t += DT
    return [e.name for e in evs]


@pytest.fixture()
def mon():
    m = SafetyMonitor(dict(LIM), DT)
    m._t = 0.0
    return m


def test_vo_lost_level_hold_then_land(mon):
    assert _run(mon, 50) == [] and mon.action == NOMINAL
    # lost for less than vo_lost_s: nothing
    assert _run(mon, int(LIM["vo_lost_s"] / DT) - 2, vo_ok=False, vo_pos=None) == []
    assert _run(mon, 5, vo_ok=False, vo_pos=None) == ["vo_lost_level_hold"] and mon.action == LEVEL_HOLD
    assert _run(mon, int(LIM["level_hold_s"] / DT) + 2, vo_ok=False, vo_pos=None) == ["vo_lost_land"]
    assert mon.action == LAND
    assert _run(mon, 10) == [] and mon.action == LAND          # LAND is final


def test_vo_recovers_during_level_hold_on_same_map(mon):
    _run(mon, int(LIM["vo_lost_s"] / DT) + 5, vo_ok=False, vo_pos=None)
    assert mon.action == LEVEL_HOLD
    assert _run(mon, 1) == ["vo_recovered"] and mon.action == NOMINAL


def test_vo_new_map_lands(mon):
    _run(mon, 5)
    assert _run(mon, 1, map_id=1) == ["vo_new_map"] and mon.action == LAND


def test_link_lost_lands(mon):
    assert _run(mon, 1, heartbeat_age_s=LIM["link_lost_s"] * 0.9) == []
    assert _run(mon, 1, heartbeat_age_s=LIM["link_lost_s"] + 0.01) == ["link_lost"] and mon.action == LAND


def test_oscillation_amplitude_aborts_adaptation(mon):
    _run(mon, 100, vo_pos=np.zeros(3))
    # 0.3 VO units at λ' = 2 is 0.6 m > osc_amp_limit_m (0.5 m)
    assert _run(mon, 1, vo_pos=np.array([0, 0, 0.3]), scale=2.0) == ["oscillation_abort"] and mon.action == LAND


def test_oscillation_check_reads_the_amplitude_with_osc_scale(mon):
    _run(mon, 100, vo_pos=np.zeros(3))
    # λ' = 2 would read 0.6 m; the flight's K/α_0 = 1.2 reads 0.36 m: no abort (the geofence still uses `scale`)
    assert _run(mon, 1, vo_pos=np.array([0, 0, 0.3]), scale=2.0, osc_scale=1.2) == []
    assert mon.peak_amp_m == pytest.approx(0.3 * 1.2, rel=0.02)
    assert _run(mon, 1, vo_pos=np.array([0, 0, 0.5]), scale=2.0, osc_scale=1.2) == ["oscillation_abort"]


def test_geofence_only_in_rtf(mon):
    far = np.array([LIM["geofence_radius_m"] + 0.5, 0, 0])
    hold = np.zeros(3)
    assert _run(mon, 1, vo_pos=far * 0, adapting=False, in_rtf=True, hold_vo=hold) == []
    assert _run(mon, 1, vo_pos=far, adapting=False, in_rtf=False) == []
    assert _run(mon, 1, vo_pos=far, adapting=False, in_rtf=True, hold_vo=hold) == ["geofence"]


def test_clamp_command():
    u, a, c = clamp_command(10.0, [20.0, 0.0], u_max=3.0, max_tilt_rad=0.3)
    assert u == 3.0 and np.hypot(*a) == pytest.approx(9.81 * math.tan(0.3)) and c == ("u_z", "tilt")
    u, a, c = clamp_command(float("nan"), [float("nan"), 1.0], u_max=3.0, max_tilt_rad=0.3)
    assert u == 0.0 and a[0] == 0.0 and a[1] == 1.0 and c == ()


@pytest.mark.parametrize("rpy", [(0.1, -0.2, 0.3), (-0.3, 0.25, -2.0), (0.0, 0.0, 0.0)])
def test_frames_round_trip(rpy):
    R = F.euler_zyx_to_R(*rpy)
    assert np.allclose(F.R_to_euler_zyx(R), rpy)
    assert np.allclose(F.quat_to_R(F.R_to_quat(R)), R)
    assert np.allclose(F.R_frd_ned_to_flu_enu(F.R_flu_enu_to_frd_ned(R)), R)
    # a pure roll (FLU) is a roll in FRD, a yaw left (ENU, counter-clockwise) is a yaw right of north in NED
    a = np.array([0.8, -1.3])
    roll, pitch, _ = F.attitude_setpoint(a, R, 0.6)
    assert np.allclose(F.accel_from_attitude(roll, pitch, R), a)


def test_hover_thrust_mapping_inverts_and_hovers():
    R = F.euler_zyx_to_R(0.2, -0.1, 0.5)
    m, h = 0.42, 0.55
    assert F.thrust_norm_from_uz(0.0, np.eye(3), mass_kg=m, hover_thrust_norm=h) == pytest.approx(h)
    for u in (-2.0, 0.0, 1.5):
        t = F.thrust_norm_from_uz(u, R, mass_kg=m, hover_thrust_norm=h)
        assert F.uz_from_thrust_norm(t, R, mass_kg=m, hover_thrust_norm=h) == pytest.approx(u)
    assert F.thrust_norm_from_uz(100.0, R, mass_kg=m, hover_thrust_norm=h) == 1.0      # clamped
