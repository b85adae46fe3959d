"""What the flight loop needs from a vehicle (simulated or MAVLink), and its per-tick state.

A vehicle streams one command per control tick (:meth:`Vehicle.tick`), so the autopilot is never
without a setpoint. Before the companion takes over (``offboard``) the autopilot flies its own mode
(``pilot``: the pilot's or ALT_HOLD hover, take-off and the VO-initialization sway); ``land`` is the
autopilot's own LAND on its own sensors (baro/IMU), which needs no VO and no scale.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class VehicleState:
    """One tick of vehicle telemetry.

    Attributes:
        t_s: vehicle clock, s (simulation time in SITL/lockstep, monotonic wall time otherwise).
        heartbeat_age_s: time since the last autopilot heartbeat, s (inf before the first one).
        R_wb: attitude, body(FLU)-to-world(ENU-like, z up) rotation, or None when not available.
        armed, landed: autopilot flags; mode: "pilot", "offboard", "land" (the autopilot's mode).
        true_pos_m, true_vel_mps, true_R_wb: simulator ground truth (SITL only; never used for control).
        ap_time_boot_ms: the autopilot's clock of this state (``time_boot_ms`` of its attitude), ms.
        ap_mode: the autopilot's own name of its mode (``OFFBOARD``, ``GUIDED_NOGPS``, ``ALTCTL``, ...), or None.
    """
    t_s: float
    heartbeat_age_s: float
    R_wb: np.ndarray | None
    armed: bool
    landed: bool
    mode: str
    true_pos_m: np.ndarray | None = None
    true_vel_mps: np.ndarray | None = None
    true_R_wb: np.ndarray | None = None
    ap_time_boot_ms: int | None = None
    ap_mode: str | None = None


class Vehicle:
    """Interface (duck-typed). Attributes: ``kind``, ``control`` ("thrust"|"velocity"), ``rate_hz``, ``mass_kg``."""
    kind = "abstract"
    control = "thrust"
    rate_hz = 100.0
    mass_kg = float("nan")

    def connect(self, timeout_s: float = 10.0) -> None:
        """Wait for the autopilot (heartbeat); raise ``ConnectionError`` naming what is missing."""

    def state(self) -> VehicleState:
        raise NotImplementedError

    def arm(self) -> None:
        raise NotImplementedError

    def takeoff(self) -> None:
        """Autopilot/pilot take-off to the hover height (pilot mode)."""
        raise NotImplementedError

    def pilot_sway(self, amplitude_m: float, period_s: float) -> None:
        """Ask the pilot mode for one sideways sway (VO initialization parallax)."""

    def set_offboard(self) -> None:
        raise NotImplementedError

    def land(self) -> None:
        raise NotImplementedError

    def tick(self, u_z: float = 0.0, a_xy=(0.0, 0.0)) -> VehicleState:
        """Send this tick's command (used in offboard mode), advance one tick, return the new state."""
        raise NotImplementedError

    def send_vision(self, t_s: float, pos_m, vel_mps, R_wb=None, **sigmas) -> None:
        """Optionally forward scaled VO to the autopilot's EKF (after the estimate)."""

    def close(self) -> None:
        pass
