"""A loopback autopilot served in a thread of the test process, and a companion connected to it."""
from __future__ import annotations

import contextlib
import threading

from deploy.vehicles.loopback_autopilot import LoopbackAutopilot
from deploy.vehicles.mavlink import MavlinkVehicle
from tests.deploy.conftest import free_udp_port


@contextlib.contextmanager
def loopback(personality="px4", *, params=None, connect=True, vehicle_kw=None, max_wall_s=20.0, **ap_kw):
    port = free_udp_port()
    ap = LoopbackAutopilot(port, personality_name=personality, params=params, max_wall_s=max_wall_s, **ap_kw)
    th = threading.Thread(target=ap.serve, daemon=True)
    th.start()
    kw = dict(mass_kg=ap.quad.cfg.mass_kg, hover_thrust_norm=0.5, autopilot=personality)
    kw.update(vehicle_kw or {})
    v = MavlinkVehicle(f"udpout:127.0.0.1:{port}", **kw)
    try:
        if connect:
            v.connect(timeout_s=5.0)
        yield ap, v
    finally:
        ap.max_wall_s = 0.0            # serve() returns at its next loop
        th.join(timeout=5)
        v.close()
