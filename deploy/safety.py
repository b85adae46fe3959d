"""Failsafes and output clamps of the flight loop (pure logic; no I/O, no vehicle access).

:class:`SafetyMonitor` is fed once per control tick and returns the action the flight must take:

============================  ==================================================================
condition                     action
============================  ==================================================================
VO invalid > ``vo_lost_s``     ``LEVEL_HOLD``: level attitude, hover thrust (thrust mode) or zero
                              vertical velocity (velocity mode), estimator paused
still invalid after            ``LAND`` (the autopilot's own LAND on its baro/IMU)
``level_hold_s`` more, or the
VO came back on a new map
no heartbeat > ``link_lost_s``  ``LAND`` (the autopilot also lands by itself on setpoint loss)
oscillation amplitude          ``LAND`` (adaptation aborted)
> ``osc_amp_limit_m`` (scaled
by ``osc_scale``: the flight
passes ``K / α_0``)
RTF: outside the geofence      ``LAND``
(``geofence_radius_m``
horizontally, ``geofence_height_m``
vertically, λ̂-scaled, about the RTF hold point)
============================  ==================================================================

Every action change is recorded as an event ``(t_s, name, detail)``. :func:`clamp_command` limits
every command sent to the vehicle (|u_z|, tilt).
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np

log = logging.getLogger(__name__)
G = 9.81

NOMINAL, LEVEL_HOLD, LAND = "nominal", "level_hold", "land"


@dataclass
class SafetyEvent:
    t_s: float
    name: str
    detail: str

    def as_dict(self) -> dict:
        return {"t_s": round(self.t_s, 4), "name": self.name, "detail": self.detail}


@dataclass
class SafetyMonitor:
    """Failsafe state machine. ``limits``: the artifact's ``limits`` table (units in LIMIT_SPECS)."""
    limits: dict
    dt_s: float
    action: str = NOMINAL
    events: list = field(default_factory=list)
    _vo_bad_s: float = 0.0
    _hold_s: float = 0.0
    _map_id: int | None = None
    _z_ema: float | None = None
    peak_amp_m: float = 0.0

    def event(self, t_s: float, name: str, detail: str) -> SafetyEvent:
        ev = SafetyEvent(float(t_s), name, detail)
        self.events.append(ev)
        log.warning("failsafe %s at t = %.2f s: %s", name, t_s, detail)
        return ev

    def _escalate(self, t_s: float, action: str, name: str, detail: str) -> list:
        if action == self.action or self.action == LAND:
            return []
        self.action = action
        return [self.event(t_s, name, detail)]

    def update(self, t_s: float, *, vo_ok: bool, map_id: int, heartbeat_age_s: float, adapting: bool,
               in_rtf: bool, scale: float, vo_pos=None, hold_vo=None, osc_scale: float | None = None) -> list:
        """Feed one tick; returns the new events (``self.action`` is the action to take now).

        Args:
            vo_ok: the VO is tracking this tick; map_id: its map (a change means a new scale).
            heartbeat_age_s: time since the last autopilot heartbeat, s.
            adapting: the estimator is adapting (oscillation check); in_rtf: RTF mode (geofence).
            scale: λ' or λ̂ (m per VO unit); vo_pos: VO position (3,), VO units; hold_vo: RTF hold point.
            osc_scale: the scale of the oscillation check while adapting (default ``scale``; the flight passes
                :attr:`deploy.runtime.Estimator.monitor_scale`, ``K / α_0``).
        """
        lim, new = self.limits, []
        if heartbeat_age_s > lim["link_lost_s"]:
            new += self._escalate(t_s, LAND, "link_lost",
                                  f"no heartbeat for {heartbeat_age_s:.2f} s (limit {lim['link_lost_s']} s)")
        if self._map_id is None and vo_ok:
            self._map_id = map_id
        if vo_ok and self._map_id is not None and map_id != self._map_id:
            new += self._escalate(t_s, LAND, "vo_new_map",
                                  f"VO re-initialized (map {self._map_id} -> {map_id}): the scale changed")
        if vo_ok:
            self._vo_bad_s = 0.0
            if self.action == LEVEL_HOLD:
                self.action = NOMINAL
                new.append(self.event(t_s, "vo_recovered", f"after {self._hold_s:.2f} s of level hold"))
                self._hold_s = 0.0
        else:
            self._vo_bad_s += self.dt_s
            if self.action == LEVEL_HOLD:
                self._hold_s += self.dt_s
                if self._hold_s > lim["level_hold_s"]:
                    new += self._escalate(t_s, LAND, "vo_lost_land",
                                          f"VO still lost after {self._hold_s:.2f} s of level hold "
                                          f"(limit {lim['level_hold_s']} s)")
            elif self._vo_bad_s > lim["vo_lost_s"]:
                new += self._escalate(t_s, LEVEL_HOLD, "vo_lost_level_hold",
                                      f"VO lost for {self._vo_bad_s:.2f} s (limit {lim['vo_lost_s']} s)")
        if vo_ok and vo_pos is not None and math.isfinite(scale):
            z = float(vo_pos[2])
            a = self.dt_s / 1.0
            self._z_ema = z if self._z_ema is None else (1 - a) * self._z_ema + a * z
            s_osc = scale if osc_scale is None or not math.isfinite(osc_scale) else osc_scale
            amp = abs(s_osc * (z - self._z_ema))
            if adapting:
                self.peak_amp_m = max(self.peak_amp_m, amp)
                if amp > lim["osc_amp_limit_m"]:
                    new += self._escalate(t_s, LAND, "oscillation_abort",
                                          f"oscillation amplitude {amp:.3f} m > {lim['osc_amp_limit_m']} m "
                                          f"(scale {s_osc:.4g}, λ' = {scale:.4g}): adaptation aborted")
            if in_rtf and hold_vo is not None:
                d = scale * (np.asarray(vo_pos, float) - np.asarray(hold_vo, float))
                r, h = float(np.hypot(d[0], d[1])), abs(float(d[2]))
                if r > lim["geofence_radius_m"] or h > lim["geofence_height_m"]:
                    new += self._escalate(t_s, LAND, "geofence",
                                          f"{r:.2f} m horizontally / {h:.2f} m vertically from the hold point "
                                          f"(limits {lim['geofence_radius_m']} / {lim['geofence_height_m']} m)")
        return new


def clamp_command(u_z: float, a_xy, *, u_max: float, max_tilt_rad: float) -> tuple:
    """Clamp ``|u_z| <= u_max`` and the horizontal acceleration to the tilt limit (``g tan(max_tilt)``).

    Returns ``(u_z, a_xy, clamped)`` where ``clamped`` names the clamps that acted. NaN -> 0.
    """
    clamped = []
    u = float(u_z) if math.isfinite(float(u_z)) else 0.0
    if abs(u) > u_max:
        u = math.copysign(u_max, u)
        clamped.append("u_z")
    a = np.nan_to_num(np.asarray(a_xy, float).reshape(2))
    a_lim = G * math.tan(max_tilt_rad)
    n = float(np.hypot(a[0], a[1]))
    if n > a_lim:
        a = a * (a_lim / n)
        clamped.append("tilt")
    return u, a, tuple(clamped)
