"""The simulated autopilot's own modes, shared by the in-process SITL (:mod:`deploy.vehicles.sim`) and the
loopback MAVLink autopilot (:mod:`deploy.vehicles.loopback_autopilot`), so both fly the same pilot.

``pilot``: take off to and hold the home point (the SimQuad's ALT_HOLD/position hold on the true state),
with the VO-initialization sway on request (one sideways raised-cosine of ``amplitude_m`` over
``period_s``), or hold where the vehicle was when the pilot took over; ``offboard``: the companion's
command; ``land``: the autopilot's LAND (disarms at touchdown).
"""
from __future__ import annotations

import math

import numpy as np

MODES = ("pilot", "offboard", "land")


class SimAutopilot:
    """The autopilot modes of one :class:`~deploy.vehicles.simquad.SimQuad`."""

    def __init__(self, quad):
        self.quad = quad
        self.sway = None            # (t0_s, amplitude_m, period_s) of the current sway
        self.hold = None            # where the pilot holds after taking over (None: home)

    def start_sway(self, amplitude_m: float, period_s: float) -> None:
        self.sway = (self.quad.t_s, float(amplitude_m), float(period_s))

    def hold_here(self) -> None:
        self.hold = self.quad.pos.copy()

    def pilot_target(self) -> np.ndarray:
        if self.hold is not None:
            return self.hold
        tgt = self.quad.home.copy()
        if self.sway is not None:
            t0, a, T = self.sway
            s = (self.quad.t_s - t0) / T
            if 0.0 <= s < 1.0:
                tgt[1] += a * 0.5 * (1.0 - math.cos(2.0 * math.pi * s))
            else:
                self.sway = None
        return tgt

    def step(self, mode: str, u_z: float = 0.0, a_xy=(0.0, 0.0)) -> None:
        """One control tick in ``mode`` (``u_z``, ``a_xy``: the companion's command, used in offboard)."""
        if mode == "offboard":
            self.quad.step(u_z, a_xy, mode="offboard")
        elif mode == "land":
            self.quad.step(0.0, (0.0, 0.0), mode="land")
        elif mode == "pilot":
            self.quad.step(0.0, (0.0, 0.0), mode="pilot", pilot_target=self.pilot_target())
        else:
            raise ValueError(f"mode = {mode!r}: expected one of {', '.join(MODES)}")
