"""A MAVLink test autopilot on loopback UDP that flies the SITL vehicle from received setpoints.

    python -m deploy.vehicles.loopback_autopilot --port 14560 [--personality px4|ardupilot] [--param NAME=VALUE ...]
        [--sysid N] [--state-out S.json] [--lockstep]

It listens on ``udpin:127.0.0.1:PORT`` and behaves like PX4 or ArduPilot as far as ``fly.py`` needs, with
the firmware's conventions from its personality (:mod:`deploy.vehicles.personality`: parameters, mode
numbers from pymavlink's tables, parameter encoding, setpoint-loss rule, thrust meaning) and the MAVLink
services of :mod:`deploy.vehicles.loopback_services` (parameter protocol, SET_MESSAGE_INTERVAL,
AUTOPILOT_VERSION, TIMESYNC, vision checks):

* HEARTBEAT (type quadrotor, system ``--sysid``, component 1) every 0.5 s; commands and setpoints
  addressed to another system are ignored. ``COMMAND_ACK`` for ``COMPONENT_ARM_DISARM``, ``DO_SET_MODE``,
  ``NAV_TAKEOFF``, ``NAV_LAND``, ``USER_1`` (the test pilot's VO-init sway) and the service commands.
  PX4 refuses OFFBOARD unless armed and setpoints are streaming.
* ``SET_ATTITUDE_TARGET``: PX4 (and ArduPilot with ``GUID_OPTIONS`` bit 3) reads ``thrust`` as the
  normalized collective (hover at ``MPC_THR_HOVER`` / ``MOT_THST_HOVER``); ArduPilot without the bit
  reads it as a climb rate (0.5 = hold). ``SET_POSITION_TARGET_LOCAL_NED`` (vz + horizontal acceleration)
  flies velocity mode on PX4; ArduPilot's GUIDED_NOGPS ignores it.
* Each received setpoint advances the simulation one control tick and is answered with the streams that
  are due at their intervals (defaults of the personality until ``SET_MESSAGE_INTERVAL``):
  ``LOCAL_POSITION_NED`` (ground truth, for the SITL camera and metrics only), ``EXTENDED_SYS_STATE``
  and, last, ``ATTITUDE_QUATERNION`` (sim time in ``time_boot_ms``), which closes the reply; every simulated
  tick also sends ``HIGHRES_IMU`` (the accelerometer of :mod:`deploy.vehicles.imu`, m/s², body FRD). Without
  setpoints for the personality's loss time (PX4 ``COM_OF_LOSS_T``, ArduPilot ``GUID_TIMEOUT``; wall
  clock) it runs in real time, and in OFFBOARD/GUIDED_NOGPS runs the firmware's loss action (PX4
  ``COM_OBL_RC_ACT``: 4 = LAND, else the pilot's hold; ArduPilot: level attitude, zero climb rate).
* ``--lockstep`` (for ``fly.py --lockstep``): the simulation advances only on setpoints, so a flight is
  the same flight whatever the machine's load. Before the first setpoint the clock stands still at 0
  (telemetry of that state is repeated at the stream intervals, wall clock, so the companion can connect;
  arming and take-off are commands, the climb starts with the first setpoint, as in ``--vehicle sim``);
  gaps in the stream shorter than ``--lockstep-stall-s`` (default 10 s) pause it; a longer gap, or a
  dropped link, is setpoint loss (real time).
* Fault injection: ``--drop-link-after-s T`` cuts the link at sim time T (nothing sent or received);
  ``--pilot-takeover-at-s T`` the pilot switches to ALTCTL / ALT_HOLD at sim time T, holds where the
  vehicle is and lands ``--pilot-land-after-s`` later; ``--foreign-heartbeat`` a camera component
  (``MAV_COMP_ID_CAMERA`` of the same system) sends heartbeats that say "disarmed, mode 0".

``--state-out`` gets a JSON status (personality, parameters, intervals, mode, armed, landed, land reason,
position, counters, the vision check) at every change and at exit.
"""
from __future__ import annotations

import argparse
import json
import logging
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from deploy.vehicles.frames import (R_flu_enu_to_frd_ned, R_frd_ned_to_flu_enu, R_to_euler_zyx, R_to_quat,  # noqa: E402
                                    accel_from_attitude, enu_to_ned, ned_to_enu, quat_to_R, uz_from_thrust_norm)
from deploy.vehicles.loopback_services import Services  # noqa: E402
from deploy.vehicles.mavlink import custom_mode_of, decode_mode, px4_custom_mode  # noqa: E402
from deploy.vehicles.personality import parse_param_flags, personality  # noqa: E402
from deploy.vehicles.imu import ImuModel, send_highres_imu  # noqa: E402
from deploy.vehicles.sim_autopilot import SimAutopilot  # noqa: E402
from deploy.vehicles.simquad import SimQuad  # noqa: E402

log = logging.getLogger(__name__)
M = mavutil.mavlink
STREAMS = ("LOCAL_POSITION_NED", "EXTENDED_SYS_STATE", "ATTITUDE_QUATERNION")     # the reply order: attitude last


class LoopbackAutopilot:
    def __init__(self, port: int, *, personality_name: str | None = None, autopilot: str = "px4",
                 params: dict | None = None, sysid: int = 1, vehicle: str = "ardrone", control: str = "thrust",
                 rate_hz: float = 100.0, seed: int = 0, hover_thrust_norm: float | None = None,
                 offboard_loss_s: float | None = None, drop_link_after_s: float | None = None,
                 state_out: str | None = None, max_wall_s: float = 600.0, lockstep_stall_s: float | None = None,
                 lockstep: bool = False, pilot_takeover_at_s: float | None = None, pilot_land_after_s: float = 3.0,
                 foreign_heartbeat: bool = False):
        self.pers = personality(personality_name or autopilot, params)
        self.autopilot, self.control, self.sysid = self.pers.name, control, int(sysid)
        if hover_thrust_norm is not None:          # --hover-thrust-norm: the firmware's hover parameter
            self.pers.set("MPC_THR_HOVER" if self.pers.name == "px4" else "MOT_THST_HOVER", hover_thrust_norm)
        if offboard_loss_s is not None:            # --offboard-loss-s: the firmware's setpoint-loss parameter
            self.pers.set("COM_OF_LOSS_T" if self.pers.name == "px4" else "GUID_TIMEOUT", offboard_loss_s)
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=self.sysid, source_component=1)
        self.quad = SimQuad(vehicle, control=control, rate_hz=rate_hz, seed=seed)
        self.sim = SimAutopilot(self.quad)          # the pilot/land modes (shared with the in-process SITL)
        self.imu = ImuModel(seed=seed)              # HIGHRES_IMU once per simulated tick (deploy.vehicles.imu)
        self._imu_sent_t = 0.0
        # lockstep: a companion that stalls (a busy CPU, a bundle adjustment) for less than this long
        # neither advances the physics in real time nor counts as setpoint loss, so a lockstep flight
        # is the same flight whatever the machine's load; a dropped link still fails over at once
        self.lockstep = bool(lockstep)
        self._stall_arg = lockstep_stall_s
        self.drop_link_after_s = drop_link_after_s
        self.state_out = Path(state_out) if state_out else None
        self.max_wall_s = float(max_wall_s)
        self.mode = "pilot"
        self.custom_mode = custom_mode_of(self.autopilot, "pilot")
        self.setpoint = ("thrust", 0.0, np.zeros(2))     # (kind: thrust offset N / climb m/s / velocity m/s, value, a_xy)
        self.intervals = dict(self.pers.default_intervals_us)
        self._sent_sim = {k: -math.inf for k in STREAMS}
        self._sent_wall = {k: -math.inf for k in STREAMS}
        self.last_sp_wall = -math.inf
        self.last_hb_sim = -math.inf
        self.last_hb_wall = -math.inf
        self.last_tx_wall = -math.inf
        self.land_reason = None
        self.flown = False
        self.loss_hold = False
        self.pilot_takeover_at_s = pilot_takeover_at_s
        self.pilot_land_after_s = float(pilot_land_after_s)
        self.takeover_t = None
        self.camera = M.MAVLink(self.conn, srcSystem=self.sysid, srcComponent=M.MAV_COMP_ID_CAMERA) \
            if foreign_heartbeat else None
        self.services = Services(self)
        self.counters = dict(setpoints=0, setpoints_ignored=0, commands=0, commands_other_system=0, offboard_losses=0,
                             params_set=0, mode_commands_after_takeover=0)
        self._wall0 = time.monotonic()
        self._rt_next = None

    @property
    def offboard_loss_s(self) -> float:
        return self.pers.setpoint_loss_s

    @property
    def lockstep_stall_s(self) -> float:
        stall = (10.0 if self.lockstep else 0.0) if self._stall_arg is None else float(self._stall_arg)
        return max(stall, self.offboard_loss_s)

    @property
    def streaming_s(self) -> float:
        # PX4: OFFBOARD needs a setpoint stream of > 2 Hz; lockstep: the companion's stalls do not count
        return self.lockstep_stall_s if self.lockstep else min(0.5, self.offboard_loss_s)

    def clock_s(self) -> float:
        """The autopilot's clock (time since boot, s): the simulation's."""
        return self.quad.t_s

    # ------------------------------------------------------------------ link
    @property
    def link_up(self) -> bool:
        return self.drop_link_after_s is None or self.quad.t_s < self.drop_link_after_s

    def _due(self, name: str, now: float) -> bool:
        iv = self.intervals.get(name, -1)
        if iv is None or iv <= 0:
            return False
        iv_s = iv * 1e-6
        if self.quad.t_s > self._sent_sim[name]:
            return self.quad.t_s - self._sent_sim[name] >= iv_s - 1e-6
        return now - self._sent_wall[name] >= iv_s          # the clock stands still: repeat at the wall rate

    def _send_telemetry(self) -> None:
        if not self.link_up or self.conn.mav is None:
            return
        q = self.quad
        t_ms = int(round(q.t_s * 1000))
        now = time.monotonic()
        # heartbeat every 0.5 s of sim time; without lockstep also after 0.5 s of wall time without one
        # (lockstep: what the companion receives must not depend on the machine's speed), and while a
        # lockstep autopilot waits for the stream (the clock stands still then)
        waiting = self.lockstep and self.counters["setpoints"] == 0
        hb_wall = (not self.lockstep or waiting) and now - self.last_hb_wall > 0.5
        try:
            if q.t_s - self.last_hb_sim >= 0.5 or hb_wall:
                base = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (M.MAV_MODE_FLAG_SAFETY_ARMED if q.armed else 0)
                self.conn.mav.heartbeat_send(M.MAV_TYPE_QUADROTOR, self.pers.autopilot_id, base, self.custom_mode,
                                             M.MAV_STATE_ACTIVE if q.armed else M.MAV_STATE_STANDBY)
                if self.camera is not None:       # a camera of the same system: disarmed, mode 0, no autopilot
                    self.camera.heartbeat_send(M.MAV_TYPE_CAMERA, M.MAV_AUTOPILOT_INVALID, 0, 0, M.MAV_STATE_ACTIVE)
                self.last_hb_sim = q.t_s
                self.last_hb_wall = now
            if q.t_s > self._imu_sent_t + 1e-9:      # each simulated tick's accelerometer sample, before the attitude
                send_highres_imu(self.conn.mav, self.imu.sample(round(q.t_s * 1000) / 1000.0, q.specific_force_flu,
                                                                 q.dt_s))
                self._imu_sent_t = q.t_s
            # ATTITUDE_QUATERNION goes last: it closes a lockstep reply (the companion takes the state when
            # it arrives, so everything of this step must be there already)
            for name in STREAMS:
                if not self._due(name, now):
                    continue
                if name == "LOCAL_POSITION_NED":
                    p, v = enu_to_ned(q.pos), enu_to_ned(q.vel)
                    self.conn.mav.local_position_ned_send(t_ms, *[float(x) for x in p], *[float(x) for x in v])
                elif name == "EXTENDED_SYS_STATE":
                    ls = (M.MAV_LANDED_STATE_ON_GROUND if q.on_ground else
                          M.MAV_LANDED_STATE_LANDING if self.mode == "land" else M.MAV_LANDED_STATE_IN_AIR)
                    self.conn.mav.extended_sys_state_send(M.MAV_VTOL_STATE_UNDEFINED, ls)
                else:
                    qn = R_to_quat(R_flu_enu_to_frd_ned(q.R_wb))
                    self.conn.mav.attitude_quaternion_send(t_ms, *[float(x) for x in qn], 0.0, 0.0, 0.0)
                self._sent_sim[name], self._sent_wall[name] = q.t_s, now
            self.last_tx_wall = time.monotonic()
        except OSError:          # no peer address yet
            pass

    def _ack(self, cmd: int, ok: bool) -> None:
        self.conn.mav.command_ack_send(cmd, M.MAV_RESULT_ACCEPTED if ok else M.MAV_RESULT_DENIED)

    def _set_mode(self, mode: str, reason: str | None = None) -> None:
        if mode != self.mode:
            log.info("loopback t = %.2f s: mode %s -> %s%s", self.quad.t_s, self.mode, mode,
                     f" ({reason})" if reason else "")
            self.last_hb_sim = -math.inf        # announce the new mode with the next telemetry
        if mode == "land" and self.mode != "land":
            self.land_reason = reason or "commanded"
        if mode != "offboard":
            self.loss_hold = False
        self.mode, self.custom_mode = mode, custom_mode_of(self.autopilot, mode)
        self.write_state()

    # ------------------------------------------------------------------ messages
    def _for_me(self, msg) -> bool:
        tgt = getattr(msg, "target_system", 0)
        return tgt in (0, self.sysid)

    def handle(self, msg) -> bool:
        """Handle one message; returns True when it was a setpoint (one lockstep tick)."""
        t = msg.get_type()
        q = self.quad
        if t == "COMMAND_LONG":
            if not self._for_me(msg):
                self.counters["commands_other_system"] += 1
                return False
            self.counters["commands"] += 1
            c = msg.command
            served = self.services.command(c, msg)
            if served is not None:
                self._ack(c, served)
            elif c == M.MAV_CMD_COMPONENT_ARM_DISARM:
                arm = msg.param1 > 0.5
                if not arm and not q.on_ground:
                    self._ack(c, False)                 # refuse to disarm in the air
                else:
                    q.armed = arm
                    self._ack(c, True)
                self.write_state()
            elif c == M.MAV_CMD_DO_SET_MODE:
                if self.takeover_t is not None:
                    self.counters["mode_commands_after_takeover"] += 1
                mode = decode_mode(self.autopilot, px4_custom_mode(int(msg.param2), int(msg.param3))
                                   if self.autopilot == "px4" else int(msg.param2))
                streaming = time.monotonic() - self.last_sp_wall < self.streaming_s
                if mode == "offboard" and self.autopilot == "px4" and (not streaming or not q.armed):
                    self._ack(c, False)
                else:
                    self._set_mode(mode)
                    self._ack(c, True)
            elif c == M.MAV_CMD_NAV_TAKEOFF:
                ok = q.armed
                if ok:
                    self._set_mode("pilot")
                    self.flown = True
                self._ack(c, ok)
            elif c == M.MAV_CMD_NAV_LAND:
                self._set_mode("land")
                self._ack(c, True)
            elif c == M.MAV_CMD_USER_1:
                self.sim.start_sway(msg.param1, msg.param2)
                self._ack(c, True)
            else:
                self._ack(c, False)
        elif t in ("SET_ATTITUDE_TARGET", "SET_POSITION_TARGET_LOCAL_NED"):
            if not self._for_me(msg):
                self.counters["commands_other_system"] += 1
                return False
            if not self.pers.accepts(t, self.control) or (t == "SET_ATTITUDE_TARGET") != (self.control == "thrust"):
                self.counters["setpoints_ignored"] += 1
            elif t == "SET_ATTITUDE_TARGET":
                R_sp = R_frd_ned_to_flu_enu(quat_to_R(msg.q))
                roll, pitch, _ = R_to_euler_zyx(R_sp)
                R = q.R_wb
                a = accel_from_attitude(roll, pitch, R)
                if self.pers.thrust_meaning() == "climb_rate":
                    self.setpoint = ("climb", self.pers.climb_rate_mps(msg.thrust), a)
                else:
                    self.setpoint = ("thrust", uz_from_thrust_norm(msg.thrust, R, mass_kg=q.cfg.mass_kg,
                                                                   hover_thrust_norm=self.pers.hover_thrust_norm), a)
            else:
                a = ned_to_enu([msg.afx, msg.afy, 0.0])
                self.setpoint = ("velocity", -float(msg.vz), a[:2])
            self.loss_hold = False
            return self._got_setpoint()
        else:
            self.services.handle(msg)
        return False

    def _got_setpoint(self) -> bool:
        self.counters["setpoints"] += 1
        self.last_sp_wall = time.monotonic()
        return True

    def _offboard_command(self) -> tuple:
        """(u_z, a_xy) for SimQuad's offboard step from the current setpoint (or the loss hold)."""
        q = self.quad
        kind, value, a = self.setpoint
        if self.loss_hold:                  # ArduPilot's guided timeout: level attitude, zero climb rate
            kind, value, a = "climb", 0.0, np.zeros(2)
        if kind == "climb":                 # the autopilot's own climb-rate loop (thrust-controlled vehicle)
            return q.cfg.mass_kg * float(np.clip(4.0 * (value - q.vel[2]), -3.0, 3.0)), a
        return value, a

    def _pilot(self) -> None:
        """The injected pilot: takes over at ``pilot_takeover_at_s`` (mode switch), lands a while later."""
        q = self.quad
        if self.pilot_takeover_at_s is None or q.on_ground:
            return
        if self.takeover_t is None and q.t_s >= self.pilot_takeover_at_s and self.mode == "offboard":
            self.takeover_t = q.t_s
            self.sim.hold_here()
            self._set_mode("pilot", reason="pilot_takeover")
        elif self.takeover_t is not None and self.mode == "pilot" and q.t_s - self.takeover_t >= self.pilot_land_after_s:
            self._set_mode("land", reason="pilot")

    def step(self) -> None:
        q = self.quad
        was_ground = q.on_ground
        self._pilot()
        self.sim.step(self.mode, *(self._offboard_command() if self.mode == "offboard" else (0.0, (0.0, 0.0))))
        if q.on_ground != was_ground or (self.mode == "land" and q.landed):
            self.write_state()

    def _setpoint_loss(self) -> None:
        """The firmware's action after its setpoint-loss time in OFFBOARD / GUIDED_NOGPS."""
        if self.mode != "offboard" or self.loss_hold:
            return
        self.counters["offboard_losses"] += 1
        action = self.pers.loss_action()
        if action == "land":
            self._set_mode("land", reason="offboard_loss")
        elif action == "pilot":
            self.sim.hold_here()
            self._set_mode("pilot", reason="offboard_loss")
        else:
            self.loss_hold = True
            self.write_state()

    def write_state(self) -> None:
        if self.state_out is None:
            return
        q = self.quad
        s = dict(t_s=q.t_s, personality=self.pers.name, sysid=self.sysid, mode=self.mode, armed=q.armed,
                 on_ground=q.on_ground, landed=q.landed, flown=self.flown, land_reason=self.land_reason,
                 pos_m=q.pos.tolist(), link_up=self.link_up, loss_hold=self.loss_hold, takeover_t_s=self.takeover_t,
                 touchdown_speed_mps=None if math.isnan(q.touchdown_speed_mps) else q.touchdown_speed_mps,
                 max_tilt_rad=q.max_tilt_seen, params={k: v for k, (v, _) in self.pers.params.items()},
                 intervals_us=dict(self.intervals), **self.counters, **self.services.vision_summary())
        tmp = self.state_out.with_suffix(".tmp")
        tmp.write_text(json.dumps(s, indent=2))
        tmp.replace(self.state_out)

    def serve(self) -> None:
        """Run until ``max_wall_s`` or (after a flight) 2 s after landing and disarming."""
        dt = self.quad.dt_s
        landed_wall = None
        while time.monotonic() - self._wall0 < self.max_wall_s:
            msg = self.conn.recv_match(blocking=True, timeout=0.002)
            if msg is not None and self.link_up and msg.get_type() != "BAD_DATA":
                if self.handle(msg):
                    self.step()
                    self._send_telemetry()
                    self._rt_next = None
                    continue
            now = time.monotonic()
            gap_limit = self.offboard_loss_s if not self.link_up else self.lockstep_stall_s
            if self.lockstep and self.link_up and self.counters["setpoints"] == 0:
                if now - self.last_tx_wall > 0.002:         # waiting for the stream: the clock stands still
                    self._send_telemetry()
            elif now - self.last_sp_wall > gap_limit:
                self._setpoint_loss()
                self._rt_next = self._rt_next or now
                while self._rt_next <= now:              # real time without setpoints
                    self.step()
                    self._send_telemetry()
                    self._rt_next += dt
            if self.flown and self.quad.landed:
                landed_wall = landed_wall or now
                if now - landed_wall > 2.0:
                    break
        self.write_state()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m deploy.vehicles.loopback_autopilot", description=__doc__.split("\n\n")[0])
    ap.add_argument("--port", type=int, default=14560)
    ap.add_argument("--personality", "--autopilot", dest="personality", choices=("px4", "ardupilot"), default="px4",
                    help="the firmware whose conventions it follows (deploy/vehicles/personality.py)")
    ap.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                    help="set a firmware parameter at boot (repeatable), e.g. GUID_OPTIONS=8")
    ap.add_argument("--sysid", type=int, default=1, help="MAVLink system id of the autopilot")
    ap.add_argument("--vehicle", default="ardrone")
    ap.add_argument("--control", choices=("thrust", "velocity"), default="thrust")
    ap.add_argument("--rate-hz", type=float, default=100.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--hover-thrust-norm", type=float, default=None, help="sets MPC_THR_HOVER / MOT_THST_HOVER")
    ap.add_argument("--offboard-loss-s", type=float, default=None, help="sets COM_OF_LOSS_T / GUID_TIMEOUT")
    ap.add_argument("--drop-link-after-s", type=float, default=None)
    ap.add_argument("--pilot-takeover-at-s", type=float, default=None,
                    help="the pilot switches out of OFFBOARD/GUIDED_NOGPS at this sim time")
    ap.add_argument("--pilot-land-after-s", type=float, default=3.0, help="and lands this long after the take-over")
    ap.add_argument("--foreign-heartbeat", action="store_true",
                    help="a camera component of the same system sends heartbeats (disarmed, mode 0)")
    ap.add_argument("--state-out", default=None)
    ap.add_argument("--max-wall-s", type=float, default=600.0)
    ap.add_argument("--lockstep", action="store_true",
                    help="the companion is lockstep (fly.py --lockstep): the simulation advances only on setpoints, "
                         "from t = 0 at the first one")
    ap.add_argument("--lockstep-stall-s", type=float, default=None,
                    help="gaps in the setpoint stream shorter than this pause the simulation instead of running it in "
                         "real time (default 10 s with --lockstep, else the setpoint-loss time)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        params = parse_param_flags(args.param)
        ap_ = LoopbackAutopilot(args.port, personality_name=args.personality, params=params, sysid=args.sysid,
                                vehicle=args.vehicle, control=args.control, rate_hz=args.rate_hz, seed=args.seed,
                                hover_thrust_norm=args.hover_thrust_norm, offboard_loss_s=args.offboard_loss_s,
                                drop_link_after_s=args.drop_link_after_s, state_out=args.state_out,
                                max_wall_s=args.max_wall_s, lockstep_stall_s=args.lockstep_stall_s,
                                lockstep=args.lockstep, pilot_takeover_at_s=args.pilot_takeover_at_s,
                                pilot_land_after_s=args.pilot_land_after_s, foreign_heartbeat=args.foreign_heartbeat)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    ap_.write_state()
    ap_.serve()
    return 0


if __name__ == "__main__":
    sys.exit(main())
