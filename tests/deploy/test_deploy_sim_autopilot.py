"""One simulated autopilot (deploy/vehicles/sim_autopilot.py) flies the pilot modes of both the in-process
SITL and the loopback MAVLink autopilot: the same take-off and VO-initialization sway, tick for tick."""
import numpy as np
import pytest

from deploy.vehicles.loopback_autopilot import LoopbackAutopilot
from deploy.vehicles.realism import RealismConfig
from deploy.vehicles.sim import SimVehicle


def test_in_process_sitl_and_loopback_fly_the_same_pilot():
    sim = SimVehicle(seed=5, realism=RealismConfig.off(), camera_fps=30.0)
    ap = LoopbackAutopilot(0, seed=5)
    sim.arm()
    sim.takeoff()
    ap.quad.armed = True
    ap.mode = "pilot"
    zs = []
    for k in range(500):
        if k == 250:                                           # the VO-initialization sway, 0.3 m over 2 s
            sim.pilot_sway(0.3, 2.0)
            ap.sim.start_sway(0.3, 2.0)
        sim.tick(0.0, (0.0, 0.0))
        ap.step()
        np.testing.assert_allclose(ap.quad.pos, sim.quad.pos, atol=1e-12)
        zs.append(sim.quad.pos.copy())
    zs = np.array(zs)
    assert zs[249, 2] == pytest.approx(sim.quad.home[2], abs=0.05)          # took off to the home point
    swing = zs[250:, 1].max() - zs[249, 1]
    assert 0.15 < swing <= 0.32, swing                          # swayed sideways (the hold lags the 0.3 m target)


def test_pilot_holds_where_it_took_over():
    ap = LoopbackAutopilot(0, seed=5)
    ap.quad.armed = True
    for _ in range(300):
        ap.step()
    ap.sim.start_sway(0.3, 2.0)
    for _ in range(100):
        ap.step()
    ap.sim.hold_here()
    here = ap.quad.pos.copy()
    for _ in range(200):
        ap.step()
    np.testing.assert_allclose(ap.quad.pos[:2], here[:2], atol=0.03)      # not back home, not swaying on


def test_sitl_link_loss_keeps_the_last_mode_seen():
    """With the link dead the companion hears no heartbeat: the in-process SITL must not report the landing
    its autopilot does on setpoint loss (a pilot take-over would be read into it)."""
    sim = SimVehicle(seed=5, link_loss_at_s=3.0)
    sim.arm()
    sim.takeoff()
    for _ in range(250):
        sim.tick()
    sim.set_offboard()
    for _ in range(200):
        st = sim.tick()
    assert sim.mode == "land" and st.mode == "offboard" and st.heartbeat_age_s > 0.5
