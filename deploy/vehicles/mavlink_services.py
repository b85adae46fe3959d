"""What the companion reads from the autopilot besides telemetry: target ids from the vehicle's heartbeat,
AUTOPILOT_VERSION, parameters, message intervals and their arrival rate, TIMESYNC.

A mixin of :class:`deploy.vehicles.mavlink.MavlinkVehicle` (it uses ``self.conn``, ``self._drain`` and
``self._command``). Conventions (mavlink.io microservices; the firmware differences in
:mod:`deploy.vehicles.personality`):

* The target is the first heartbeat that pymavlink's ``probably_vehicle_heartbeat`` calls a vehicle
  (not a GCS, gimbal, ADS-B receiver or onboard controller, autopilot field not INVALID); after that only
  the target's system and component update the armed state, the mode and the link health.
* Parameters: ``PARAM_REQUEST_READ`` by name, ``PARAM_VALUE`` decoded bytewise when the autopilot's
  capabilities say ``PARAM_ENCODE_BYTEWISE`` (PX4), else cast (ArduPilot); ``PARAM_SET`` encoded the same
  way, confirmed by the echoed ``PARAM_VALUE``.
* Streams: ``MAV_CMD_SET_MESSAGE_INTERVAL`` per message; the arrival rate is measured over a wall-clock
  window at connect and, on the autopilot's clock (``time_boot_ms``), over the last second before take-over.
* TIMESYNC: ``tc1 = 0, ts1 = companion ns`` out; the reply's ``tc1`` is the autopilot's clock, so
  ``offset = tc1 - (ts1 + t_rx) / 2`` (half the round trip each way) maps companion time to autopilot time.
"""
from __future__ import annotations

import collections
import logging
import time

from deploy.vehicles.personality import INT32, M, decode_param, encode_param, version_text

log = logging.getLogger(__name__)
AUTOPILOT_NAMES = {M.MAV_AUTOPILOT_PX4: "px4", M.MAV_AUTOPILOT_ARDUPILOTMEGA: "ardupilot"}


class AutopilotServices:
    """Mixin: the target's identity and the services of :mod:`deploy.vehicles.mavlink_services`."""

    def _init_services(self) -> None:
        self.target = None                       # (system, component) of the vehicle's autopilot
        self.heartbeat_autopilot = None          # MAV_AUTOPILOT_* of the target's heartbeat
        self.foreign_heartbeats = 0              # heartbeats of other components / systems (ignored)
        self.capabilities = None
        self.firmware_version = None
        self.params: dict = {}                   # name -> (value, MAV_PARAM_TYPE) as read
        self._arrivals = {k: collections.deque(maxlen=400) for k in self.STREAMS}      # (wall s, time_boot_ms)
        self.timesync_offset_s = None
        self.timesync_rtt_s = None
        self._ts_sent_ns = None

    # ------------------------------------------------------------------ heartbeat / identity
    def _is_target(self, msg) -> bool:
        return self.target is not None and (msg.get_srcSystem(), msg.get_srcComponent()) == self.target

    def _pick_target(self, msg) -> None:
        if msg.get_type() == "HEARTBEAT" and self.conn.probably_vehicle_heartbeat(msg):
            self.target = (msg.get_srcSystem(), msg.get_srcComponent())
            self.heartbeat_autopilot = msg.autopilot
            log.info("MAVLink: vehicle heartbeat from system %d component %d (autopilot %s)", *self.target,
                     AUTOPILOT_NAMES.get(msg.autopilot, msg.autopilot))

    @property
    def bytewise(self) -> bool:
        if self.capabilities is not None:
            return bool(self.capabilities & M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE)
        return self.autopilot == "px4"

    def _service_message(self, msg, t: str) -> bool:
        """Handle the service replies (from the target); True if it was one."""
        if t == "AUTOPILOT_VERSION":
            self.capabilities, self.firmware_version = msg.capabilities, version_text(msg.flight_sw_version)
        elif t == "PARAM_VALUE":
            name = msg.param_id.rstrip("\x00") if isinstance(msg.param_id, str) else msg.param_id.decode().rstrip("\x00")
            self.params[name] = (decode_param(msg.param_value, msg.param_type, self.bytewise), msg.param_type)
        elif t == "TIMESYNC":
            if msg.tc1 != 0 and self._ts_sent_ns is not None and msg.ts1 == self._ts_sent_ns:
                now = time.monotonic_ns()
                self.timesync_rtt_s = (now - msg.ts1) / 1e9
                self.timesync_offset_s = (msg.tc1 - (msg.ts1 + now) / 2) / 1e9
        else:
            return False
        return True

    def _note_arrival(self, name: str, time_boot_ms: int | None) -> None:
        if name in self._arrivals:
            self._arrivals[name].append((time.monotonic(), time_boot_ms))

    # ------------------------------------------------------------------ requests
    def request_streams(self) -> dict:
        """SET_MESSAGE_INTERVAL for :attr:`STREAMS` at their rates; {message: accepted}."""
        out = {}
        for name, hz in self.stream_hz.items():
            msg_id = getattr(M, f"MAVLINK_MSG_ID_{name}")
            out[name] = self._command(M.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / hz, wait_ack_s=1.0)
        return out

    def request_version(self, timeout_s: float = 1.0) -> None:
        self._command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION, wait_ack_s=timeout_s)
        w0 = time.monotonic()
        while self.firmware_version is None and time.monotonic() - w0 < timeout_s:
            self._drain(0.05)

    def timesync(self, timeout_s: float = 0.5) -> None:
        self._ts_sent_ns = time.monotonic_ns()
        self.conn.mav.timesync_send(0, self._ts_sent_ns)
        w0 = time.monotonic()
        while self.timesync_offset_s is None and time.monotonic() - w0 < timeout_s:
            self._drain(0.02)

    def read_params(self, names, timeout_s: float = 1.0, tries: int = 3) -> dict:
        """{name: value or None (no PARAM_VALUE)} of the target's parameters."""
        want = [n for n in names]
        for _ in range(tries):
            missing = [n for n in want if n not in self.params]
            if not missing:
                break
            for n in missing:
                self.conn.mav.param_request_read_send(*self.target, n.encode(), -1)
            w0 = time.monotonic()
            while time.monotonic() - w0 < timeout_s / tries and any(n not in self.params for n in missing):
                self._drain(0.02)
        return {n: (self.params[n][0] if n in self.params else None) for n in want}

    def set_param(self, name: str, value: float, timeout_s: float = 1.0) -> float | None:
        """PARAM_SET with the firmware's encoding; the value the autopilot echoes (None: no echo)."""
        ptype = self.params.get(name, (None, INT32 if float(value).is_integer() else M.MAV_PARAM_TYPE_REAL32))[1]
        self.params.pop(name, None)
        self.conn.mav.param_set_send(*self.target, name.encode(), encode_param(value, ptype, self.bytewise), ptype)
        w0 = time.monotonic()
        while name not in self.params and time.monotonic() - w0 < timeout_s:
            self._drain(0.02)
        return self.params[name][0] if name in self.params else None

    # ------------------------------------------------------------------ stream rates
    def measure_stream_rates(self, window_s: float = 0.5) -> dict:
        """Arrival rate (Hz, wall clock) of each stream over the next ``window_s``."""
        w0 = time.monotonic()
        while time.monotonic() - w0 < window_s:
            self._drain(0.01)
        now = time.monotonic()
        return {k: sum(1 for w, _ in q if w >= w0) / max(now - w0, 1e-9) for k, q in self._arrivals.items()}

    def stream_rates_autopilot_clock(self, span_s: float = 1.0) -> dict:
        """Rate (Hz) of distinct ``time_boot_ms`` stamps of each stream over the last ``span_s`` of the
        autopilot's clock (repeats of a stamp, a lockstep autopilot waiting, do not count)."""
        out = {}
        for k, q in self._arrivals.items():
            stamps = sorted({t for _, t in q if t is not None})
            if len(stamps) < 2:
                out[k] = 0.0
                continue
            recent = [t for t in stamps if t >= stamps[-1] - span_s * 1000]
            out[k] = (len(recent) - 1) / max((recent[-1] - recent[0]) / 1000.0, 1e-9) if len(recent) > 1 else 0.0
        return out
