"""A MAVLink test autopilot on loopback UDP that flies the SITL vehicle from received setpoints.

    python -m deploy.vehicles.loopback_autopilot --port 14560 [--autopilot px4|ardupilot] [--state-out S.json]

It listens on ``udpin:127.0.0.1:PORT`` and behaves like PX4 (or ArduPilot) as far as ``fly.py`` needs:

* HEARTBEAT (type quadrotor, armed flag, custom mode) every 0.5 s; ``COMMAND_ACK`` for
  ``COMPONENT_ARM_DISARM``, ``DO_SET_MODE`` (PX4 ALTCTL/OFFBOARD/AUTO.LAND, ArduPilot
  ALT_HOLD/GUIDED_NOGPS/LAND), ``NAV_TAKEOFF``, ``NAV_LAND``, and ``USER_1`` (test pilot's VO-init sway).
  OFFBOARD is refused unless setpoints are streaming (PX4's rule).
* ``SET_ATTITUDE_TARGET`` (quaternion NED/FRD + normalized thrust, mapped back to the thrust offset with
  the same hover-thrust mapping as the companion, :mod:`deploy.vehicles.frames`) or
  ``SET_POSITION_TARGET_LOCAL_NED`` (vz + horizontal acceleration, velocity mode) fly the
  :class:`~deploy.vehicles.simquad.SimQuad` in OFFBOARD.
* Each received setpoint advances the simulation one control tick and is answered with
  ``LOCAL_POSITION_NED`` (ground truth, for the SITL camera and metrics only), ``EXTENDED_SYS_STATE``
  and, last, ``ATTITUDE_QUATERNION`` (sim time in ``time_boot_ms``), which closes the reply. Without setpoints for ``--offboard-loss-s``
  (wall clock) it runs in real time, and in OFFBOARD it declares offboard loss and LANDs (PX4
  ``COM_OF_LOSS_T`` / ArduPilot's guided timeout).
* ``--lockstep`` (for ``fly.py --lockstep``): the simulation advances only on setpoints, so a flight is
  the same flight whatever the machine's load. Before the first setpoint the clock stands still at 0
  (telemetry of that state is repeated every 20 ms wall so the companion can connect; arming and
  take-off are commands, the climb starts with the first setpoint, as in ``--vehicle sim``); gaps in
  the stream shorter than ``--lockstep-stall-s`` (default 10 s) pause it; a longer gap, or a dropped
  link, is setpoint loss (real time, LAND).
* Fault injection: ``--drop-link-after-s T`` cuts the link at sim time T (nothing sent or received).

``--state-out`` gets a JSON status (mode, armed, landed, land reason, position, counters) at every
change and at exit.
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
from deploy.vehicles.mavlink import APM_MODES, PX4_AUTO_LAND, PX4_MAIN, decode_mode, px4_custom_mode  # noqa: E402
from deploy.vehicles.simquad import SimQuad  # noqa: E402

log = logging.getLogger(__name__)
M = mavutil.mavlink


class LoopbackAutopilot:
    def __init__(self, port: int, *, autopilot: str = "px4", vehicle: str = "ardrone", control: str = "thrust",
                 rate_hz: float = 100.0, seed: int = 0, hover_thrust_norm: float = 0.5, offboard_loss_s: float = 0.5,
                 drop_link_after_s: float | None = None, state_out: str | None = None, max_wall_s: float = 600.0,
                 lockstep_stall_s: float | None = None, lockstep: bool = False):
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=1, source_component=1)
        self.autopilot, self.control = autopilot, control
        self.quad = SimQuad(vehicle, control=control, rate_hz=rate_hz, seed=seed)
        self.hover = float(hover_thrust_norm)
        self.offboard_loss_s = float(offboard_loss_s)
        # lockstep: a companion that stalls (a busy CPU, a bundle adjustment) for less than this long
        # neither advances the physics in real time nor counts as setpoint loss, so a lockstep flight
        # is the same flight whatever the machine's load; a dropped link still fails over at once
        self.lockstep = bool(lockstep)
        stall = (10.0 if lockstep else 0.0) if lockstep_stall_s is None else float(lockstep_stall_s)
        self.lockstep_stall_s = max(stall, self.offboard_loss_s)
        self.streaming_s = self.lockstep_stall_s if lockstep else self.offboard_loss_s
        self.drop_link_after_s = drop_link_after_s
        self.state_out = Path(state_out) if state_out else None
        self.max_wall_s = float(max_wall_s)
        self.mode = "pilot"
        self.custom_mode = px4_custom_mode(PX4_MAIN["ALTCTL"]) if autopilot == "px4" else APM_MODES["ALT_HOLD"]
        self.setpoint = (0.0, np.zeros(2))
        self.last_sp_wall = -math.inf
        self.last_hb_sim = -math.inf
        self.last_hb_wall = -math.inf
        self.last_tx_wall = -math.inf
        self.sway = None
        self.land_reason = None
        self.flown = False
        self.counters = dict(setpoints=0, vision=0, commands=0, offboard_losses=0)
        self._wall0 = time.monotonic()
        self._rt_next = None

    # ------------------------------------------------------------------ link
    @property
    def link_up(self) -> bool:
        return self.drop_link_after_s is None or self.quad.t_s < self.drop_link_after_s

    def _send_telemetry(self) -> None:
        if not self.link_up or self.conn.mav is None:
            return
        q = self.quad
        t_ms = int(round(q.t_s * 1000))
        qn = R_to_quat(R_flu_enu_to_frd_ned(q.R_wb))
        now = time.monotonic()
        # heartbeat every 0.5 s of sim time; without lockstep also after 0.5 s of wall time without one
        # (lockstep: what the companion receives must not depend on the machine's speed), and while a
        # lockstep autopilot waits for the stream (the clock stands still then)
        waiting = self.lockstep and self.counters["setpoints"] == 0
        hb_wall = (not self.lockstep or waiting) and now - self.last_hb_wall > 0.5
        try:
            if q.t_s - self.last_hb_sim >= 0.5 or hb_wall:
                base = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (M.MAV_MODE_FLAG_SAFETY_ARMED if q.armed else 0)
                ap = M.MAV_AUTOPILOT_PX4 if self.autopilot == "px4" else M.MAV_AUTOPILOT_ARDUPILOTMEGA
                self.conn.mav.heartbeat_send(M.MAV_TYPE_QUADROTOR, ap, base, self.custom_mode,
                                             M.MAV_STATE_ACTIVE if q.armed else M.MAV_STATE_STANDBY)
                self.last_hb_sim = q.t_s
                self.last_hb_wall = now
            # ATTITUDE_QUATERNION goes last: it closes a lockstep reply (the companion takes the state when
            # it arrives, so everything of this step must be there already)
            p, v = enu_to_ned(q.pos), enu_to_ned(q.vel)
            self.conn.mav.local_position_ned_send(t_ms, *[float(x) for x in p], *[float(x) for x in v])
            ls = (M.MAV_LANDED_STATE_ON_GROUND if q.on_ground else
                  M.MAV_LANDED_STATE_LANDING if self.mode == "land" else M.MAV_LANDED_STATE_IN_AIR)
            self.conn.mav.extended_sys_state_send(M.MAV_VTOL_STATE_UNDEFINED, ls)
            self.conn.mav.attitude_quaternion_send(t_ms, *[float(x) for x in qn], 0.0, 0.0, 0.0)
            self.last_tx_wall = time.monotonic()
        except OSError:          # no peer address yet
            pass

    def _ack(self, cmd: int, ok: bool) -> None:
        self.conn.mav.command_ack_send(cmd, M.MAV_RESULT_ACCEPTED if ok else M.MAV_RESULT_DENIED)

    def _set_mode(self, mode: str, custom: int | None = None, reason: str | None = None) -> None:
        if custom is None:
            if self.autopilot == "px4":
                custom = {"offboard": px4_custom_mode(PX4_MAIN["OFFBOARD"]),
                          "land": px4_custom_mode(PX4_MAIN["AUTO"], PX4_AUTO_LAND),
                          "pilot": px4_custom_mode(PX4_MAIN["ALTCTL"])}[mode]
            else:
                custom = {"offboard": APM_MODES["GUIDED_NOGPS"], "land": APM_MODES["LAND"],
                          "pilot": APM_MODES["ALT_HOLD"]}[mode]
        if mode != self.mode:
            log.info("loopback t = %.2f s: mode %s -> %s%s", self.quad.t_s, self.mode, mode,
                     f" ({reason})" if reason else "")
        if mode == "land" and self.mode != "land":
            self.land_reason = reason or "commanded"
        self.mode, self.custom_mode = mode, custom
        self.write_state()

    # ------------------------------------------------------------------ messages
    def handle(self, msg) -> bool:
        """Handle one message; returns True when it was a setpoint (one lockstep tick)."""
        t = msg.get_type()
        q = self.quad
        if t == "COMMAND_LONG":
            self.counters["commands"] += 1
            c = msg.command
            if c == M.MAV_CMD_COMPONENT_ARM_DISARM:
                arm = msg.param1 > 0.5
                if not arm and not q.on_ground:
                    self._ack(c, False)                 # refuse to disarm in the air
                else:
                    q.armed = arm
                    self._ack(c, True)
                self.write_state()
            elif c == M.MAV_CMD_DO_SET_MODE:
                mode = decode_mode(self.autopilot, px4_custom_mode(int(msg.param2), int(msg.param3))
                                   if self.autopilot == "px4" else int(msg.param2))
                streaming = time.monotonic() - self.last_sp_wall < self.streaming_s
                if mode == "offboard" and (not streaming or not q.armed):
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
                self.sway = (q.t_s, float(msg.param1), float(msg.param2))
                self._ack(c, True)
            else:
                self._ack(c, False)
        elif t == "SET_ATTITUDE_TARGET" and self.control == "thrust":
            R_sp = R_frd_ned_to_flu_enu(quat_to_R(msg.q))
            roll, pitch, _ = R_to_euler_zyx(R_sp)
            R = q.R_wb
            u_z = uz_from_thrust_norm(msg.thrust, R, mass_kg=q.cfg.mass_kg, hover_thrust_norm=self.hover)
            self.setpoint = (u_z, accel_from_attitude(roll, pitch, R))
            return self._got_setpoint()
        elif t == "SET_POSITION_TARGET_LOCAL_NED" and self.control == "velocity":
            a = ned_to_enu([msg.afx, msg.afy, 0.0])
            self.setpoint = (-float(msg.vz), a[:2])
            return self._got_setpoint()
        elif t == "VISION_POSITION_ESTIMATE":
            self.counters["vision"] += 1
        return False

    def _got_setpoint(self) -> bool:
        self.counters["setpoints"] += 1
        self.last_sp_wall = time.monotonic()
        return True

    # ------------------------------------------------------------------ simulation
    def _pilot_target(self):
        tgt = self.quad.home.copy()
        if self.sway is not None:
            t0, a, T = self.sway
            s = (self.quad.t_s - t0) / T
            if 0 <= s < 1:
                tgt[1] += a * 0.5 * (1 - math.cos(2 * math.pi * s))
            else:
                self.sway = None
        return tgt

    def step(self) -> None:
        q = self.quad
        was_ground = q.on_ground
        if self.mode == "offboard":
            q.step(*self.setpoint, mode="offboard")
        elif self.mode == "land":
            q.step(0.0, (0.0, 0.0), mode="land")
        else:
            q.step(0.0, (0.0, 0.0), mode="pilot", pilot_target=self._pilot_target())
        if q.on_ground != was_ground or (self.mode == "land" and q.landed):
            self.write_state()

    def write_state(self) -> None:
        if self.state_out is None:
            return
        q = self.quad
        s = dict(t_s=q.t_s, mode=self.mode, armed=q.armed, on_ground=q.on_ground, landed=q.landed, flown=self.flown,
                 land_reason=self.land_reason, pos_m=q.pos.tolist(), link_up=self.link_up,
                 touchdown_speed_mps=None if math.isnan(q.touchdown_speed_mps) else q.touchdown_speed_mps,
                 max_tilt_rad=q.max_tilt_seen, **self.counters)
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
                if now - self.last_tx_wall > 0.02:          # waiting for the stream: the clock stands still
                    self._send_telemetry()
            elif now - self.last_sp_wall > gap_limit:
                if self.mode == "offboard":
                    self.counters["offboard_losses"] += 1
                    self._set_mode("land", reason="offboard_loss")
                self._rt_next = self._rt_next or now
                while self._rt_next <= now:              # real time without setpoints
                    self.step()
                    self._rt_next += dt
                if now - self.last_tx_wall > 0.02:
                    self._send_telemetry()
            if self.flown and self.quad.landed:
                landed_wall = landed_wall or now
                if now - landed_wall > 2.0:
                    break
        self.write_state()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m deploy.vehicles.loopback_autopilot", description=__doc__.split("\n\n")[0])
    ap.add_argument("--port", type=int, default=14560)
    ap.add_argument("--autopilot", choices=("px4", "ardupilot"), default="px4")
    ap.add_argument("--vehicle", default="ardrone")
    ap.add_argument("--control", choices=("thrust", "velocity"), default="thrust")
    ap.add_argument("--rate-hz", type=float, default=100.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--hover-thrust-norm", type=float, default=0.5)
    ap.add_argument("--offboard-loss-s", type=float, default=0.5)
    ap.add_argument("--drop-link-after-s", type=float, default=None)
    ap.add_argument("--state-out", default=None)
    ap.add_argument("--max-wall-s", type=float, default=600.0)
    ap.add_argument("--lockstep", action="store_true",
                    help="the companion is lockstep (fly.py --lockstep): the simulation advances only on setpoints, "
                         "from t = 0 at the first one")
    ap.add_argument("--lockstep-stall-s", type=float, default=None,
                    help="gaps in the setpoint stream shorter than this pause the simulation instead of running it in "
                         "real time (default 10 s with --lockstep, else --offboard-loss-s)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    ap_ = LoopbackAutopilot(args.port, autopilot=args.autopilot, vehicle=args.vehicle, control=args.control,
                            rate_hz=args.rate_hz, seed=args.seed, hover_thrust_norm=args.hover_thrust_norm,
                            offboard_loss_s=args.offboard_loss_s, drop_link_after_s=args.drop_link_after_s,
                            state_out=args.state_out, max_wall_s=args.max_wall_s,
                            lockstep_stall_s=args.lockstep_stall_s, lockstep=args.lockstep)
    ap_.write_state()
    ap_.serve()
    return 0


if __name__ == "__main__":
    sys.exit(main())
