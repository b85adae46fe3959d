"""The loopback autopilot's MAVLink services that are not flight: the parameter protocol, message
intervals, AUTOPILOT_VERSION, TIMESYNC and the check of the vision messages it receives.

Each follows the MAVLink microservice documents (mavlink.io, "Parameter Protocol", "Message Interval",
"Time Synchronization") with the firmware's encoding from the :class:`~deploy.vehicles.personality.Personality`:

* ``PARAM_REQUEST_READ`` (by name, ``param_index`` -1, or by index) -> ``PARAM_VALUE``; an unknown name
  gets no answer (the requester times out, as with both firmwares); ``PARAM_SET`` of a known name sets it
  and echoes ``PARAM_VALUE``; ``PARAM_REQUEST_LIST`` -> every ``PARAM_VALUE``. Integer values travel
  bytewise (PX4) or cast to float (ArduPilot) in both directions.
* ``MAV_CMD_SET_MESSAGE_INTERVAL`` (param1 message id, param2 interval us; -1 off, 0 the default).
* ``MAV_CMD_REQUEST_MESSAGE`` (param1 = 148) and ``MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES`` -> ``AUTOPILOT_VERSION``.
* ``TIMESYNC`` with ``tc1 == 0`` is answered with ``tc1`` = the autopilot's clock (ns) and the request's ``ts1``.
* ``ODOMETRY`` / ``VISION_POSITION_ESTIMATE``: PX4 takes ODOMETRY only in ``MAV_FRAME_LOCAL_NED`` or
  ``MAV_FRAME_LOCAL_FRD`` with ``child_frame_id`` ``MAV_FRAME_BODY_FRD`` (docs.px4.io, "Using Vision or
  Motion Capture Systems"); others are counted as rejected. Accepted positions are compared, displacement
  against displacement since the first one, with the simulator's truth at the message's time stamp (the
  autopilot's clock), which measures both the λ̂ scaling and the time stamps.
"""
from __future__ import annotations

import math

import numpy as np

from deploy.vehicles.frames import ned_to_enu
from deploy.vehicles.personality import M, decode_param, encode_param

ODOMETRY_FRAMES_PX4 = (M.MAV_FRAME_LOCAL_NED, M.MAV_FRAME_LOCAL_FRD)


def _name(param_id) -> str:
    return (param_id.decode(errors="replace") if isinstance(param_id, bytes) else str(param_id)).rstrip("\x00")


class Services:
    """The non-flight services of one loopback autopilot ``ap`` (a LoopbackAutopilot)."""

    def __init__(self, ap):
        self.ap = ap
        self.vision = dict(accepted=0, rejected=0, sq_err_sum=0.0, max_stamp_err_s=0.0, first=None, kinds=[])

    # ------------------------------------------------------------------ parameters
    def _param_value(self, name: str) -> None:
        pers = self.ap.pers
        names = sorted(pers.params)
        value, ptype = pers.params[name]
        self.ap.conn.mav.param_value_send(name.encode(), encode_param(value, ptype, pers.bytewise), ptype,
                                          len(names), names.index(name))

    def handle(self, msg) -> bool:
        """Handle a non-flight message; True if it was one."""
        t = msg.get_type()
        pers = self.ap.pers
        if t == "PARAM_REQUEST_READ":
            names = sorted(pers.params)
            name = _name(msg.param_id) if msg.param_index < 0 else (
                names[msg.param_index] if msg.param_index < len(names) else "")
            if name in pers.params:
                self._param_value(name)
            return True
        if t == "PARAM_REQUEST_LIST":
            for name in sorted(pers.params):
                self._param_value(name)
            return True
        if t == "PARAM_SET":
            name = _name(msg.param_id)
            if name in pers.params:
                pers.set(name, decode_param(msg.param_value, pers.params[name][1], pers.bytewise))
                self.ap.counters["params_set"] += 1
                self._param_value(name)
            return True
        if t == "TIMESYNC":
            if msg.tc1 == 0:
                self.ap.conn.mav.timesync_send(max(1, int(round(self.ap.clock_s() * 1e9))), msg.ts1)
            return True
        if t in ("ODOMETRY", "VISION_POSITION_ESTIMATE"):
            self._vision(msg, t)
            return True
        return False

    def command(self, c: int, msg) -> bool | None:
        """COMMAND_LONG services: True/False = the ACK result, None = not a service command."""
        if c == M.MAV_CMD_SET_MESSAGE_INTERVAL:
            cls = M.mavlink_map.get(int(msg.param1))
            if cls is None:
                return False
            iv = float(msg.param2)
            name = cls.msgname
            self.ap.intervals[name] = (self.ap.pers.default_intervals_us.get(name, -1) if iv == 0 else
                                       -1 if iv < 0 else iv)
            self.ap.write_state()
            return True
        if c in (M.MAV_CMD_REQUEST_MESSAGE, M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES):
            if c == M.MAV_CMD_REQUEST_MESSAGE and int(msg.param1) != M.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
                return False
            self.autopilot_version()
            return True
        return None

    def autopilot_version(self) -> None:
        from deploy.vehicles.personality import version_word
        pers = self.ap.pers
        self.ap.conn.mav.autopilot_version_send(pers.capabilities, version_word(*pers.version), 0, 0, 0,
                                                [0] * 8, [0] * 8, [0] * 8, 0, 0, 0)

    # ------------------------------------------------------------------ vision
    def _vision(self, msg, t: str) -> None:
        v = self.vision
        ap = self.ap
        if t == "ODOMETRY":
            ok = ap.pers.name != "px4" or (msg.frame_id in ODOMETRY_FRAMES_PX4
                                           and msg.child_frame_id == M.MAV_FRAME_BODY_FRD)
            stamp_s, p_ned = msg.time_usec / 1e6, (msg.x, msg.y, msg.z)
        else:
            ok, stamp_s, p_ned = True, msg.usec / 1e6, (msg.x, msg.y, msg.z)
        if not ok or not all(math.isfinite(x) for x in p_ned):
            v["rejected"] += 1
            return
        v["accepted"] += 1
        if t not in v["kinds"]:
            v["kinds"].append(t)
        now = ap.clock_s()
        # stamped in the future of the autopilot's clock (in whole microseconds, the stamp's resolution)
        v["max_stamp_err_s"] = max(v["max_stamp_err_s"], max(0, round(stamp_s * 1e6) - round(now * 1e6)) / 1e6)
        _, true_p = ap.quad.history.at(min(stamp_s, now))
        p = ned_to_enu(p_ned)
        if v["first"] is None:
            v["first"] = (p.copy(), np.asarray(true_p, float).copy())
        p0, t0 = v["first"]
        v["sq_err_sum"] += float(np.sum(((p - p0) - (np.asarray(true_p) - t0)) ** 2))

    def vision_summary(self) -> dict:
        v = self.vision
        n = v["accepted"]
        return dict(vision=n, vision_rejected=v["rejected"], vision_kinds=list(v["kinds"]),
                    vision_rms_m=math.sqrt(v["sq_err_sum"] / n) if n else None,
                    vision_future_stamp_s=v["max_stamp_err_s"])
