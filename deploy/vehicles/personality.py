"""What PX4 and ArduPilot do with the messages ``fly.py`` sends: the loopback autopilot's personalities.

A :class:`Personality` holds a firmware's parameters (settable over the MAVLink parameter protocol, as on
the real firmware), its mode numbers (pymavlink's tables, via :mod:`deploy.vehicles.mavlink`), its
parameter encoding, its setpoint-loss rule and its default telemetry rates, so that the tests fly the
companion against each firmware's documented conventions rather than against the companion's own
assumptions. Sources:

* PX4 offboard (docs.px4.io, "Offboard Mode"): the vehicle must be armed and already receive a setpoint
  stream (> 2 Hz) before OFFBOARD is accepted; without setpoints for ``COM_OF_LOSS_T`` seconds the
  offboard-loss failsafe ``COM_OBL_RC_ACT`` runs (0 Position, 1 Altitude, 2 Manual, 3 Return, 4 Land,
  5 Hold). ``SET_ATTITUDE_TARGET.thrust`` is the normalized collective (hover at ``MPC_THR_HOVER``).
  PX4 encodes integer parameters bytewise in ``PARAM_VALUE.param_value``
  (``MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE``).
* ArduCopter GUIDED_NOGPS (``ModeGuided::set_attitude_target_provides_thrust``, ArduCopter
  ``GCS_Mavlink.cpp`` SET_ATTITUDE_TARGET handling): ``thrust`` is a climb-rate demand (0.5 = hold,
  1 = ``WPNAV_SPEED_UP``, 0 = ``WPNAV_SPEED_DN``, cm/s) unless ``GUID_OPTIONS`` bit 3 (8,
  ``SetAttitudeTarget_ThrustAsThrust``) is set; an attitude target older than ``GUID_TIMEOUT`` s is
  replaced by level attitude and zero climb rate (the vehicle stays in GUIDED_NOGPS); only
  SET_ATTITUDE_TARGET flies GUIDED_NOGPS. ArduPilot casts integer parameters to float
  (``MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST``).

The default telemetry intervals are the loopback's, chosen lower than the flight loop needs (ArduPilot
streams no ATTITUDE_QUATERNION unless asked), so a companion that does not send ``SET_MESSAGE_INTERVAL``
is caught; they are not a claim about either firmware's stream defaults.
"""
from __future__ import annotations

import os
import struct

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

M = mavutil.mavlink
INT32, REAL32 = M.MAV_PARAM_TYPE_INT32, M.MAV_PARAM_TYPE_REAL32
GUID_OPTIONS_THRUST = 8            # ArduCopter GUID_OPTIONS bit 3: SetAttitudeTarget_ThrustAsThrust


def encode_param(value: float, ptype: int, bytewise: bool) -> float:
    """``PARAM_VALUE.param_value`` of a parameter: integers bytewise (PX4) or cast to float (ArduPilot)."""
    if bytewise and ptype == INT32:
        return struct.unpack("<f", struct.pack("<i", int(value)))[0]
    return float(value)


def decode_param(wire: float, ptype: int, bytewise: bool) -> float:
    """The parameter's value from ``PARAM_VALUE.param_value`` (the inverse of :func:`encode_param`)."""
    if bytewise and ptype == INT32:
        return float(struct.unpack("<i", struct.pack("<f", wire))[0])
    return float(wire)


def version_word(major: int, minor: int, patch: int, release: int = M.FIRMWARE_VERSION_TYPE_OFFICIAL) -> int:
    """``AUTOPILOT_VERSION.flight_sw_version``: major, minor, patch, release type, one byte each."""
    return (major << 24) | (minor << 16) | (patch << 8) | release


def version_text(word: int) -> str:
    return f"{(word >> 24) & 0xFF}.{(word >> 16) & 0xFF}.{(word >> 8) & 0xFF}"


class Personality:
    """A firmware's conventions; ``params`` = {name: (value, MAV_PARAM_TYPE)}, settable with :meth:`set`."""
    name = "abstract"
    autopilot_id = M.MAV_AUTOPILOT_GENERIC
    bytewise = False
    version = (0, 0, 0)
    defaults: dict = {}
    # message name -> interval, us (-1: not streamed) until the companion sends SET_MESSAGE_INTERVAL
    default_intervals_us: dict = {}

    def __init__(self, overrides: dict | None = None):
        self.params = dict(self.defaults)
        for k, v in (overrides or {}).items():
            if not self.set(k, v):
                raise ValueError(f"--param {k}={v}: {self.name} has no parameter {k!r} "
                                 f"(known: {', '.join(sorted(self.params))})")

    def set(self, name: str, value: float) -> bool:
        if name not in self.params:
            return False
        ptype = self.params[name][1]
        self.params[name] = (float(int(value)) if ptype == INT32 else float(value), ptype)
        return True

    def get(self, name: str) -> float:
        return self.params[name][0]

    @property
    def capabilities(self) -> int:
        enc = M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE if self.bytewise else M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
        return M.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | M.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET | enc

    @property
    def setpoint_loss_s(self) -> float:
        raise NotImplementedError

    def loss_action(self) -> str:
        """What the vehicle does after :attr:`setpoint_loss_s` without setpoints: land / pilot / hold_level."""
        raise NotImplementedError

    def accepts(self, msg_type: str, control: str) -> bool:
        return True

    def thrust_meaning(self) -> str:
        """``SET_ATTITUDE_TARGET.thrust``: ``collective`` (normalized thrust) or ``climb_rate``."""
        return "collective"

    def climb_rate_mps(self, thrust: float) -> float:
        raise NotImplementedError

    @property
    def hover_thrust_norm(self) -> float:
        raise NotImplementedError


class PX4(Personality):
    name = "px4"
    autopilot_id = M.MAV_AUTOPILOT_PX4
    bytewise = True
    version = (1, 14, 3)
    defaults = {"COM_OF_LOSS_T": (1.0, REAL32), "COM_OBL_RC_ACT": (0.0, INT32), "MPC_THR_HOVER": (0.5, REAL32),
                "EKF2_EV_CTRL": (0.0, INT32), "EKF2_EV_DELAY": (0.0, REAL32), "COM_RC_OVERRIDE": (1.0, INT32)}
    default_intervals_us = {"ATTITUDE_QUATERNION": 20000, "LOCAL_POSITION_NED": 33333, "EXTENDED_SYS_STATE": 200000}

    @property
    def setpoint_loss_s(self) -> float:
        return self.get("COM_OF_LOSS_T")

    def loss_action(self) -> str:
        return "land" if int(self.get("COM_OBL_RC_ACT")) == 4 else "pilot"

    @property
    def hover_thrust_norm(self) -> float:
        return self.get("MPC_THR_HOVER")


class ArduPilot(Personality):
    name = "ardupilot"
    autopilot_id = M.MAV_AUTOPILOT_ARDUPILOTMEGA
    bytewise = False
    version = (4, 5, 7)
    defaults = {"GUID_OPTIONS": (0.0, INT32), "GUID_TIMEOUT": (3.0, REAL32), "MOT_THST_HOVER": (0.35, REAL32),
                "WPNAV_SPEED_UP": (250.0, REAL32), "WPNAV_SPEED_DN": (150.0, REAL32), "VISO_TYPE": (0.0, INT32),
                "EK3_SRC1_POSXY": (3.0, INT32), "EK3_SRC1_VELXY": (3.0, INT32), "EK3_SRC1_POSZ": (1.0, INT32)}
    default_intervals_us = {"ATTITUDE_QUATERNION": -1, "LOCAL_POSITION_NED": 250000, "EXTENDED_SYS_STATE": 500000}

    @property
    def setpoint_loss_s(self) -> float:
        return self.get("GUID_TIMEOUT")

    def loss_action(self) -> str:
        return "hold_level"

    def accepts(self, msg_type: str, control: str) -> bool:
        return msg_type == "SET_ATTITUDE_TARGET"       # GUIDED_NOGPS flies attitude targets only

    def thrust_meaning(self) -> str:
        return "collective" if int(self.get("GUID_OPTIONS")) & GUID_OPTIONS_THRUST else "climb_rate"

    def climb_rate_mps(self, thrust: float) -> float:
        t = min(max(float(thrust), 0.0), 1.0)
        if t >= 0.5:
            return (t - 0.5) * 2.0 * self.get("WPNAV_SPEED_UP") / 100.0
        return -(0.5 - t) * 2.0 * self.get("WPNAV_SPEED_DN") / 100.0

    @property
    def hover_thrust_norm(self) -> float:
        return self.get("MOT_THST_HOVER")


PERSONALITIES = {"px4": PX4, "ardupilot": ArduPilot}


def personality(name: str, overrides: dict | None = None) -> Personality:
    if name not in PERSONALITIES:
        raise ValueError(f"personality = {name!r}: expected one of {', '.join(PERSONALITIES)}")
    return PERSONALITIES[name](overrides)


def parse_param_flags(items) -> dict:
    """``--param NAME=VALUE`` flags -> {NAME: value}; ValueError naming the bad flag."""
    out = {}
    for it in items or ():
        name, sep, val = it.partition("=")
        try:
            out[name.strip()] = float(val)
        except ValueError:
            sep = ""
        if not sep or not name.strip():
            raise ValueError(f"--param {it!r}: expected NAME=VALUE (a number)")
    return out
