"""Preflight against the autopilot itself: its identity, the parameters each mode needs, the stream rates.

:func:`check_autopilot` reads the parameters of :func:`param_rules` from a MAVLink vehicle and returns the
problems, each naming the parameter, its value and the value needed (``set_params=True``, ``fly.py
--set-params``: the settable ones are set first, with the firmware's encoding, and read back). The rules
(deploy/README.md, "Autopilot parameters"):

PX4 (docs.px4.io: Offboard Mode, Safety/failsafes, EKF2 external vision)
  * ``COM_OF_LOSS_T`` in (0, link_lost_s]: the autopilot must notice a dead companion no later than the companion would.
  * ``COM_OBL_RC_ACT`` = 4 (Land): without GPS neither Position (0) nor Hold (5) can hold position.
  * ``COM_RC_OVERRIDE`` bit 1 (2): stick movement takes the vehicle out of OFFBOARD (the pilot can always take over).
  * ``MPC_THR_HOVER`` = the artifact's ``hover_thrust_norm`` within 0.02 (thrust mode: the hover-thrust mapping).
  * with ``--send-vision``: ``EKF2_EV_CTRL`` bits 0 and 2 (horizontal position, velocity) and not bit 3
    (yaw: the attitude sent is the autopilot's own); ``EKF2_EV_DELAY`` = the camera latency within one tick.
ArduPilot (ArduCopter GUIDED_NOGPS, ardupilot.org "Copter Commands in Guided Mode", EKF source selection)
  * control mode thrust only: GUIDED_NOGPS flies SET_ATTITUDE_TARGET and nothing else.
  * ``GUID_OPTIONS`` bit 3 (8, SetAttitudeTarget_ThrustAsThrust): without it ``thrust`` is a climb rate.
  * ``GUID_TIMEOUT`` in (0, link_lost_s]; ``MOT_THST_HOVER`` = ``hover_thrust_norm`` within 0.02.
  * with ``--send-vision``: ``VISO_TYPE`` = 1 (MAVLink), ``EK3_SRC1_POSXY`` = 6 and ``EK3_SRC1_VELXY`` = 6 (ExternalNAV).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

HOVER_TOL = 0.02


@dataclass(frozen=True)
class ParamRule:
    """One parameter the flight needs: ``ok(value)``; ``needed`` says what in words; ``set_to(value)`` the value
    ``--set-params`` writes (None: it cannot be set for you, e.g. the hover thrust is the vehicle's)."""
    name: str
    needed: str
    ok: Callable[[float], bool]
    set_to: Callable[[float], float] | None
    why: str


def _bits(mask: int, *, on: int = 0, off: int = 0) -> Callable[[float], bool]:
    return lambda v: (int(v) & on) == on and (int(v) & off) == 0


def param_rules(autopilot: str, *, control: str, send_vision: bool, hover_thrust_norm: float,
                link_lost_s: float, camera_latency_s: float | None, dt_s: float) -> list:
    R = ParamRule
    rules = []
    hover = lambda v: abs(v - hover_thrust_norm) <= HOVER_TOL     # noqa: E731
    if autopilot == "px4":
        rules += [
            R("COM_OF_LOSS_T", f"0 < COM_OF_LOSS_T <= {link_lost_s:g} s", lambda v: 0 < v <= link_lost_s,
              lambda v: min(link_lost_s, 0.5), "the autopilot must act on a dead companion"),
            R("COM_OBL_RC_ACT", "4 (Land)", lambda v: int(v) == 4, lambda v: 4,
              "offboard loss without GPS: Position/Hold cannot hold position"),
            R("COM_RC_OVERRIDE", "bit 1 set (2: sticks take over from OFFBOARD)", _bits(0, on=2),
              lambda v: int(v) | 2, "the pilot can always take over"),
        ]
        if control == "thrust":
            rules.append(R("MPC_THR_HOVER", f"{hover_thrust_norm:g} ± {HOVER_TOL:g} (the artifact's hover_thrust_norm)",
                           hover, None, "the hover-thrust mapping; re-freeze the artifact with the vehicle's value"))
        if send_vision:
            rules.append(R("EKF2_EV_CTRL", "bits 0 and 2 set, bit 3 clear (5 or 7)", _bits(0, on=5, off=8),
                           lambda v: (int(v) | 5) & ~8, "fuse the scaled VO position and velocity, not its yaw"))
            if camera_latency_s is not None:
                lat_ms = camera_latency_s * 1000
                rules.append(R("EKF2_EV_DELAY", f"{lat_ms:g} ms ± {dt_s * 1000:g} (the camera latency)",
                               lambda v: abs(v - lat_ms) <= dt_s * 1000 + 1e-6, lambda v: lat_ms,
                               "the vision samples' age"))
    else:
        rules += [
            R("GUID_OPTIONS", "bit 3 set (8, SetAttitudeTarget_ThrustAsThrust)", _bits(0, on=8), lambda v: int(v) | 8,
              "without it GUIDED_NOGPS reads SET_ATTITUDE_TARGET.thrust as a climb rate"),
            R("GUID_TIMEOUT", f"0 < GUID_TIMEOUT <= {link_lost_s:g} s", lambda v: 0 < v <= link_lost_s,
              lambda v: min(link_lost_s, 0.5), "the autopilot must act on a dead companion"),
            R("MOT_THST_HOVER", f"{hover_thrust_norm:g} ± {HOVER_TOL:g} (the artifact's hover_thrust_norm)", hover,
              None, "the hover-thrust mapping; re-freeze the artifact with the vehicle's value"),
        ]
        if send_vision:
            rules += [R("VISO_TYPE", "1 (MAVLink)", lambda v: int(v) == 1, lambda v: 1, "accept vision messages"),
                      R("EK3_SRC1_POSXY", "6 (ExternalNAV)", lambda v: int(v) == 6, lambda v: 6, "fuse the VO position"),
                      R("EK3_SRC1_VELXY", "6 (ExternalNAV)", lambda v: int(v) == 6, lambda v: 6, "fuse the VO velocity")]
    return rules


def mode_problems(autopilot: str, control: str) -> list:
    if autopilot == "ardupilot" and control != "thrust":
        return [f"control mode {control}: ArduPilot GUIDED_NOGPS flies SET_ATTITUDE_TARGET only (no velocity "
                "setpoints without a position estimate); fly a thrust-mode artifact"]
    return []


def check_autopilot(vehicle, *, control: str, send_vision: bool, hover_thrust_norm: float, link_lost_s: float,
                    camera_latency_s: float | None, dt_s: float, set_params: bool = False,
                    need_rate_hz: float | None = None) -> tuple:
    """(report, problems): the autopilot's identity and parameters as read (and what ``set_params`` changed),
    and the refusals (empty: fly)."""
    rules = param_rules(vehicle.autopilot, control=control, send_vision=send_vision,
                        hover_thrust_norm=hover_thrust_norm, link_lost_s=link_lost_s,
                        camera_latency_s=camera_latency_s, dt_s=dt_s)
    problems = mode_problems(vehicle.autopilot, control)
    values = vehicle.read_params([r.name for r in rules])
    changed = {}
    for r in rules:
        v = values[r.name]
        if v is not None and not r.ok(v) and set_params and r.set_to is not None:
            new = vehicle.set_param(r.name, r.set_to(v))
            changed[r.name] = {"from": v, "to": new}
            values[r.name] = v = new
        if v is None:
            problems.append(f"{r.name}: not read from the autopilot (no PARAM_VALUE); needs {r.needed}")
        elif not r.ok(v):
            hint = " (fly.py --set-params sets it)" if r.set_to is not None and not set_params else ""
            problems.append(f"{r.name} = {v:g}: needs {r.needed}: {r.why}{hint}")
    rates = dict(getattr(vehicle, "stream_rates_hz", {}) or {})
    if need_rate_hz:
        problems += stream_problems(rates, {"ATTITUDE_QUATERNION": need_rate_hz}, tolerance=0.75)
    report = dict(autopilot=vehicle.autopilot, target=list(vehicle.target) if vehicle.target else None,
                  firmware_version=vehicle.firmware_version, capabilities=vehicle.capabilities,
                  params=values, params_set=changed, streams_accepted=dict(getattr(vehicle, "streams_accepted", {})),
                  stream_rates_hz=rates, timesync_offset_s=vehicle.timesync_offset_s,
                  timesync_rtt_s=vehicle.timesync_rtt_s)
    return report, problems


def stream_problems(rates: dict, need_hz: dict, tolerance: float) -> list:
    """Streams arriving below ``tolerance`` x the rate the flight needs, naming both rates."""
    return [f"{k} arrives at {rates.get(k, 0.0):.1f} Hz; the artifact's loop needs {hz:g} Hz (SET_MESSAGE_INTERVAL "
            "not honoured, or the link is too slow)" for k, hz in need_hz.items() if rates.get(k, 0.0) < tolerance * hz]
