"""The flight: preflight → arm → take-off → VO init → adaptive estimate → RTF hover/waypoints → land.

:class:`Flight` is a context manager that owns the vehicle: entering runs the preflight checks
(refusing to arm with :class:`PreflightError` naming the problem), arms and takes off; leaving lands
— also on any exception and on Ctrl-C (``KeyboardInterrupt`` is swallowed after landing, other
exceptions propagate after landing) — and writes ``summary.json``.

One control tick (:meth:`Flight._tick`): pilot take-over check → vehicle state → camera frame (if a new
one arrived) → VO → estimator (numpy law) → safety monitor → clamps → vehicle command → one
:class:`~deploy.recorder.TickRecord` (CSV row, MCAP message, metrics trace); then the plan's pure mode
sequence (:func:`deploy.mode_machine.plan_step`) says what to do next (sway, take over, land). The loop runs at the
artifact's ``rate_hz``; the VO runs at the camera's rate on frames stamped with their capture time,
and between frames the estimator runs on the held last sample (``deploy.frame_feed``).
"""
from __future__ import annotations

import contextlib
import logging
import math
import signal
import threading
import time
from dataclasses import dataclass

import numpy as np

from deploy.artifact import Artifact, ArtifactError, check_matches
from deploy.autopilot_preflight import check_autopilot, stream_problems
from deploy.frame_feed import FrameFeed
from deploy.log import FlightLog
from deploy.mode_machine import LAW_MODES, Inputs, Plan, PlanState, plan_step
from deploy.recorder import Recorder, TickRecord
from deploy.runtime import PHASE_NAMES, Estimator
from deploy.safety import LAND, LEVEL_HOLD, NOMINAL, SafetyEvent, SafetyMonitor, clamp_command

log = logging.getLogger(__name__)
G = 9.81
VISION_REL_SIGMA = 0.10      # the λ̂ error the acceptance allows: the scaled position's 1-σ, per metre from the VO origin


class PreflightError(RuntimeError):
    """A preflight check failed: the flight refuses to arm (or, after take-off, lands)."""


class FlightInterrupt(KeyboardInterrupt):
    """A signal ended the flight: ``name`` is what the log records (``ctrl_c``, ``sigterm``)."""

    def __init__(self, name: str = "ctrl_c", detail: str = "Ctrl-C"):
        super().__init__(detail)
        self.name, self.detail = name, detail


# the signals that end a flight (and land it), with the names the log gives them
INTERRUPTS = {signal.SIGINT: ("ctrl_c", "Ctrl-C"), signal.SIGTERM: ("sigterm", "SIGTERM")}


def install_interrupt_handlers() -> None:
    """SIGINT and SIGTERM raise :class:`FlightInterrupt` naming the signal (``fly.py``; main thread only).
    SIGINT is installed even where the parent ignored it (a background job of a non-interactive shell)."""
    def handler(signum, _frame):
        raise FlightInterrupt(*INTERRUPTS[signum])
    for sig in INTERRUPTS:
        signal.signal(sig, handler)


@dataclass
class FlightConfig:
    """Flight plan and timeouts (seconds, metres).

    ``duration_s`` bounds adaptation + RTF (from the companion's take-over); ``rtf_hover_s`` is the
    RTF hover after the estimate, then each waypoint (metres from the RTF hold point) is held for
    ``waypoint_hold_s``, then the vehicle lands.
    """
    duration_s: float = 60.0
    rtf_hover_s: float = 8.0
    waypoints: tuple = ()
    waypoint_hold_s: float = 4.0
    takeoff_s: float = 4.0
    vo_init_timeout_s: float = 12.0
    vo_stable_s: float = 0.5
    sway_amplitude_m: float = 0.3
    sway_period_s: float = 3.0
    land_timeout_s: float = 20.0
    send_vision: bool = False
    set_params: bool = False           # preflight sets the autopilot parameters it needs (fly.py --set-params)
    pilot_timeout_s: float = 300.0     # after a pilot take-over: log until the pilot has landed, at most this long
    frame_timeout_s: float = 0.25      # no new camera frame this long (or 2.5 frame periods): the sample is invalid


class Flight:
    """One flight. Args: the artifact, a vehicle (``deploy.vehicles``), a VO adapter, a frame source
    (``callable(VehicleState) -> None | (image, capture_t_s, R_wb or None)``, see ``deploy.frame_feed``),
    a :class:`FlightLog` and a :class:`FlightConfig`; ``meta`` is copied into the summary (seed, scene
    distance, ...); ``camera`` = ``{"rate_hz", "latency_s"}`` of the camera flown (checked against the
    artifact's camera block at preflight; None = unknown); ``truth_at`` (SITL) = ``t_s -> true camera
    centre`` at a frame's capture time, for the ground-truth metrics.

    ``controller`` (default: the artifact's :class:`~deploy.runtime.Estimator`) flies after the take-over
    instead of the law, with the interface Flight uses of the estimator: ``reset(pos)``,
    ``step(pos, vel, ok) -> RuntimeCommand``, ``state`` (None: no law columns in the log), ``static.u_max``,
    ``in_rtf``, ``estimated``, ``scale``, and ``finished`` (True: its manoeuvre is over and Flight lands;
    ``deploy.identify.IdentController``); optionally ``observe(st, sample, new_frame) -> [(event, detail)]``
    (called every tick of the law's modes before ``step``) and ``summary_fields() -> dict`` (merged into the
    summary): ``deploy.runtime_inertial.InertialEstimator``."""

    def __init__(self, art: Artifact, vehicle, vo, frames, flog: FlightLog, cfg: FlightConfig | None = None,
                 meta: dict | None = None, calib_present: bool = True, camera: dict | None = None,
                 truth_at=None, controller=None):
        self.art, self.vehicle, self.vo, self.frames, self.log = art, vehicle, vo, frames, flog
        self.cfg = cfg or FlightConfig()
        self.camera = dict(camera) if camera is not None else None
        self.truth_at = truth_at
        rate = (self.camera or {}).get("rate_hz")
        self.feed = FrameFeed(frames, vo, stale_s=max(self.cfg.frame_timeout_s, 2.5 / rate if rate else 0.0))
        self.meta = dict(meta or {})
        self.calib_present = calib_present
        self.est = Estimator(art) if controller is None else controller
        self.safety = SafetyMonitor(art.limits, art.dt_s)
        self.mode = "preflight"
        self.recorder = Recorder(flog)
        self.events: list = []
        self.st = None
        self.sample = None
        self.refused: str | None = None
        self.ended_by: str | None = None
        self.t_offboard: float | None = None
        self.t_rtf: float | None = None
        self.t_vo_init: float | None = None
        self.u_max = self.est.static.u_max
        self.max_tilt = float(art.limits["max_tilt_rad"])
        self._wall0 = time.monotonic()
        self._rtf_hover_end: float | None = None
        self.pilot_control = False      # the pilot (or the autopilot itself) took over: never command the vehicle again
        self.autopilot: dict | None = None

    # ------------------------------------------------------------------ context manager
    def __enter__(self):
        try:
            self.preflight()
        except (PreflightError, ArtifactError, ConnectionError) as e:
            self.refused = str(e)
            self.ended_by = "refused"
            self.log.event(self.st.t_s if self.st else 0.0, "refused_to_arm", str(e))
            log.error("preflight: refusing to arm: %s", e)
            self._finish()
            raise PreflightError(str(e)) from None
        except BaseException as e:      # e.g. Ctrl-C before arming: nothing to land, but the log says why
            self.__exit__(type(e), e, e.__traceback__)
            raise
        self._set_mode("arming")        # from here on, any end of the flight lands
        try:
            self.vehicle.arm()
            self.vehicle.takeoff()
        except BaseException as e:      # Ctrl-C / SIGTERM / an error while arming or taking off: land
            with contextlib.suppress(Exception):
                self.st = self.vehicle.state()
            self.__exit__(type(e), e, e.__traceback__)
            raise
        self._set_mode("takeoff")
        return self

    def __exit__(self, et, ev, tb):
        with self._interrupts_deferred():
            if et is not None:
                if issubclass(et, KeyboardInterrupt):
                    name, detail = getattr(ev, "name", "ctrl_c"), getattr(ev, "detail", "Ctrl-C")
                else:
                    name, detail = "exception", f"{et.__name__}: {ev}"
                self._event(name, detail + " -> land", failsafe=True)
                self.ended_by = name
            try:
                self._land_and_wait()
            finally:
                self._finish()
        return et is not None and issubclass(et, KeyboardInterrupt)

    @contextlib.contextmanager
    def _interrupts_deferred(self):
        """While landing: a further Ctrl-C / SIGTERM is logged (``interrupt_ignored``) and the landing goes on."""
        if threading.current_thread() is not threading.main_thread():
            yield
            return

        def note(signum, _frame):
            name, detail = INTERRUPTS[signum]
            self._event("interrupt_ignored", f"{detail} while landing: ignored, the landing goes on")
            log.warning("%s while landing: ignored, the landing goes on", detail)
        old = {sig: signal.signal(sig, note) for sig in INTERRUPTS}
        try:
            yield
        finally:
            for sig, h in old.items():
                signal.signal(sig, h)

    # ------------------------------------------------------------------ preflight
    def preflight(self) -> None:
        """Artifact vs vehicle (mode, rate, mass class), camera calibration, heartbeat, attitude."""
        v = self.vehicle
        cam = self.camera or {}
        for w in check_matches(self.art, control=v.control, rate_hz=v.rate_hz, mass_kg=v.mass_kg,
                               camera_rate_hz=cam.get("rate_hz"), camera_latency_s=cam.get("latency_s")):
            log.warning("preflight: %s", w)
            self._event("preflight_warning", w)
        if not self.calib_present:
            raise PreflightError("camera calibration missing: give --calib FILE.json (fx_px, fy_px, cx_px, cy_px, "
                                 "width_px, height_px[, dist])")
        self.st = v.state()
        if not math.isfinite(self.st.heartbeat_age_s) or self.st.heartbeat_age_s > self.art.limits["link_lost_s"]:
            raise PreflightError(f"no autopilot heartbeat (last {self.st.heartbeat_age_s:.2f} s ago)")
        if self.st.R_wb is None:
            raise PreflightError("no attitude from the autopilot (ATTITUDE_QUATERNION not received)")
        if hasattr(v, "read_params"):       # a MAVLink autopilot: its identity, parameters and streams
            self.autopilot, problems = check_autopilot(
                v, control=v.control, send_vision=self.cfg.send_vision,
                hover_thrust_norm=float(self.art.vehicle["hover_thrust_norm"]),
                link_lost_s=float(self.art.limits["link_lost_s"]), camera_latency_s=cam.get("latency_s"),
                dt_s=self.art.dt_s, set_params=self.cfg.set_params,
                need_rate_hz=None if getattr(v, "lockstep", False) else self.art.rate_hz)
            for name, ch in self.autopilot["params_set"].items():
                self._event("param_set", f"{name}: {ch['from']:g} -> {ch['to']}")
            if problems:
                raise PreflightError("autopilot: " + "; ".join(problems))

    # ------------------------------------------------------------------ main loop
    def run(self) -> None:
        """Fly the plan until landed (or an exception, which ``__exit__`` turns into a landing)."""
        c = self.cfg
        plan = Plan(takeoff_s=c.takeoff_s, sway_period_s=c.sway_period_s, vo_stable_s=c.vo_stable_s,
                    vo_init_timeout_s=c.vo_init_timeout_s, duration_s=c.duration_s, n_waypoints=len(c.waypoints),
                    waypoint_hold_s=c.waypoint_hold_s, dt_s=self.art.dt_s)
        self.plan_state = PlanState(t_start_s=self.st.t_s)
        while self.mode not in ("land", "landed", "pilot"):
            self._tick()
            s = self.sample if self.mode == "vo_init" else None
            self.plan_state, actions = plan_step(plan, self.plan_state, Inputs(
                t_s=self.st.t_s, mode=self.mode, vo_ok=None if s is None else bool(s.ok),
                rtf_hover_end_s=self._rtf_hover_end, finished=bool(getattr(self.est, "finished", False))))
            for act in actions:
                self._act(act)
            self.t_vo_init = self.plan_state.t_vo_init_s
        self._land_and_wait()

    def _act(self, act: tuple) -> None:
        """Carry out one action of :func:`deploy.mode_machine.plan_step`."""
        c, kind, s, t = self.cfg, act[0], self.sample, self.st.t_s
        if kind == "mode":
            self._set_mode(act[1])
        elif kind == "sway":
            self.vehicle.pilot_sway(c.sway_amplitude_m, c.sway_period_s)
        elif kind == "vo_initialized":
            self._event("vo_initialized", f"map {s.map_id}, {s.n_map_points} points")
        elif kind == "take_over":
            self._take_over(s, t)
        elif kind == "refuse":
            raise PreflightError(f"{act[1]} (state {s.state if s else None})")
        elif kind == "land":
            _, ended_by, name, detail, failsafe = act
            if name is not None:
                self._event(name, detail, failsafe=failsafe)
            self._begin_land(ended_by)

    def _take_over(self, s, t: float) -> None:
        """The VO is ready: check the map and the streams, switch to OFFBOARD / GUIDED_NOGPS, start the law."""
        need = int(self.art.limits["min_vo_points"])
        if s.n_map_points < need:
            raise PreflightError(f"VO map has {s.n_map_points} points (need {need})")
        if hasattr(self.vehicle, "stream_rates_autopilot_clock"):     # on the autopilot's clock, over the last second
            slow = stream_problems(self.vehicle.stream_rates_autopilot_clock(),
                                   {"ATTITUDE_QUATERNION": self.art.rate_hz}, tolerance=0.95)
            if slow:
                raise PreflightError("take-over refused: " + "; ".join(slow))
        self.vehicle.set_offboard()
        self.st = self.vehicle.state()       # the acknowledged mode (the take-over check reads it next tick)
        self.est.reset(s.pos)
        self.t_offboard = t
        log.info("take-over at t = %.2f s flight time (every t = below is flight time; the law's t_est_s "
                 "counts from here)", t)
        self._set_mode("adapt")

    def _check_takeover(self, st) -> None:
        """The autopilot left OFFBOARD / GUIDED_NOGPS (the pilot's mode switch or stick override, or its own
        failsafe): stop the law on this tick and never command the vehicle again (no mode change, no LAND)."""
        if self.mode not in LAW_MODES or self.t_offboard is None or st.mode == "offboard":
            return
        self.pilot_control = True
        self.ended_by = "pilot_takeover" if st.mode != "land" else "autopilot_land"
        self._event(self.ended_by, f"the autopilot is in {st.ap_mode or st.mode} (not the companion's mode): the "
                                   "law stops, the vehicle is the pilot's", failsafe=True)
        self._set_mode("pilot" if st.mode != "land" else "land")

    def _tick(self) -> None:
        st = self.st
        self._check_takeover(st)
        vo_active = self.mode in ("vo_init", "adapt", "rtf", "waypoint", "level_hold")
        s = None
        self.feed.record_attitude(st)
        if vo_active:
            s = self.sample = self.feed.update(st)
        else:
            self.feed.new = False
        vo_ok = self.feed.ok(st.t_s)
        u_law, a_law, cmd, new_events = 0.0, np.zeros(2), None, []
        if self.mode in LAW_MODES:
            if hasattr(self.est, "observe"):      # an estimator that reads more than the VO (deploy.runtime_inertial)
                for name, detail in self.est.observe(st, s, self.feed.new):
                    self._event(name, detail)
            if self.safety.action == NOMINAL:
                cmd = self.est.step(s.pos, s.vel, vo_ok)
                u_law, a_law = cmd.u_z, cmd.a_xy
                if self.est.in_rtf and self.t_rtf is None:
                    self._enter_rtf(st.t_s)
            new_events = self.safety.update(
                st.t_s, vo_ok=vo_ok, map_id=s.map_id, heartbeat_age_s=st.heartbeat_age_s,
                adapting=not self.est.in_rtf, in_rtf=self.est.in_rtf, scale=self.est.scale,
                vo_pos=s.pos if vo_ok else None, hold_vo=self.est.rtf_hold_vo() if self.est.in_rtf else None,
                osc_scale=getattr(self.est, "monitor_scale", None))
            for ev in new_events:
                self.log.event(ev.t_s, ev.name, ev.detail)
            if self.safety.action == LAND:
                self._begin_land(new_events[-1].name if new_events else "failsafe")
            elif self.safety.action == LEVEL_HOLD:
                if self.mode != "level_hold":
                    self._mode_before_hold = self.mode
                    self._set_mode("level_hold")
                u_law, a_law = 0.0, np.zeros(2)
            elif self.mode == "level_hold":
                self._set_mode(self._mode_before_hold)
            if self._rtf_hover_end is not None and self.mode in ("rtf", "waypoint"):
                self._update_waypoint(st.t_s)
            if (self.cfg.send_vision and self.est.in_rtf and vo_ok and self.feed.new      # once per frame, at capture
                    and getattr(self.est, "vision_ok", True)):     # a plug-in without a metric scale sends none
                hold = self.est.rtf_hold_vo()
                sigma = 0.02 + VISION_REL_SIGMA * self.est.scale * float(np.linalg.norm(s.pos - hold))
                self.vehicle.send_vision(s.t_s, self.est.scale * s.pos, self.est.scale * s.vel, self.feed.att.at(s.t_s),
                                         pos_sigma_m=sigma, vel_sigma_mps=0.05 + VISION_REL_SIGMA *
                                         self.est.scale * float(np.linalg.norm(s.vel)), reset_counter=s.map_id)
        elif (self.st.heartbeat_age_s > self.art.limits["link_lost_s"] and self.mode not in ("land", "landed")
              and not self.pilot_control):
            self.safety.action = LAND
            ev = self.safety.event(st.t_s, "link_lost", f"no heartbeat for {st.heartbeat_age_s:.2f} s")
            self.log.event(ev.t_s, ev.name, ev.detail)
            self._begin_land("link_lost")
        u, a, clamped = clamp_command(u_law, a_law, u_max=self.u_max, max_tilt_rad=self.max_tilt)
        self._record(st, s, cmd, u, a, new_events, clamped)
        self.st = self.vehicle.tick(u, a)

    def _enter_rtf(self, t: float) -> None:
        self.t_rtf = t
        self._rtf_hover_end = t + self.cfg.rtf_hover_s
        ph = PHASE_NAMES[self.est.phase]
        if self.est.estimated:
            self._event("estimate", f"scale {self.est.scale:.5g} m/VO (k_cr {self.est.k_cr:.4g}), "
                                    f"{self.est.t_est_s:.2f} s after the take-over -> RTF")
        else:
            self._event("estimate_failed", f"phase {ph}: no estimate within the law's timeout; RTF on λ' "
                                           f"{self.est.scale:.5g} then land", failsafe=True)
            self._rtf_hover_end = t + min(self.cfg.rtf_hover_s, 2.0)
        self._set_mode("rtf")

    def _update_waypoint(self, t: float) -> None:
        if t < self._rtf_hover_end or not self.cfg.waypoints:
            return
        i = min(int((t - self._rtf_hover_end) // self.cfg.waypoint_hold_s), len(self.cfg.waypoints) - 1)
        if getattr(self, "_wp_index", None) != i:
            self._wp_index = i
            self.est.set_rtf_offset(self.cfg.waypoints[i])
            self._set_mode("waypoint")
            self._event("waypoint", f"{i}: {list(self.cfg.waypoints[i])} m from the hold point")

    # ------------------------------------------------------------------ landing
    def _begin_land(self, why: str) -> None:
        if self.mode in ("land", "landed"):
            return
        self.ended_by = self.ended_by or why
        if self.pilot_control:      # the pilot flies: never command a mode (that would fight the pilot)
            return
        try:
            self.vehicle.land()
        except Exception as e:      # the autopilot lands on setpoint loss anyway; keep trying below
            log.error("land command failed: %s", e)
        self._set_mode("land")

    def _land_and_wait(self) -> None:
        if self.mode == "landed" or self.st is None or self.mode == "preflight":
            return
        with self._interrupts_deferred():
            self._land_and_wait_deferred()

    def _land_and_wait_deferred(self) -> None:
        self._begin_land(self.ended_by or "end")
        t0 = self.st.t_s
        w0 = time.monotonic()
        timeout = self.cfg.pilot_timeout_s if self.pilot_control else self.cfg.land_timeout_s
        while not self.st.landed:
            if self.st.t_s - t0 > timeout or time.monotonic() - w0 > timeout + 5:
                self._event("land_timeout", f"not landed {timeout} s after "
                            f"{'the take-over' if self.pilot_control else 'LAND'}", failsafe=True)
                break
            if self.st.heartbeat_age_s > self.art.limits["link_lost_s"] and (self.ended_by == "link_lost"
                                                                             or self.pilot_control):
                # the companion cannot see the vehicle any more; the autopilot lands on its own
                if time.monotonic() - w0 > 1.0:
                    break
            self._tick()
        if self.st.landed:
            self._set_mode("landed")
            self._record(self.st, None, None, 0.0, np.zeros(2), [], ())      # the final, landed state

    # ------------------------------------------------------------------ bookkeeping
    def _set_mode(self, mode: str) -> None:
        if mode != self.mode:
            t = self.st.t_s if self.st else 0.0
            log.info("t = %.2f s: %s -> %s", t, self.mode, mode)
            self.log.event(t, "mode", f"{self.mode} -> {mode}")
            self.mode = mode

    def _event(self, name: str, detail: str, *, failsafe: bool = False) -> None:
        """Record a flight event; ``failsafe=True`` also lists it in the summary's ``failsafes``."""
        t = self.st.t_s if self.st else 0.0
        ev = SafetyEvent(t, name, detail)
        self.events.append(ev)
        if failsafe:
            self.safety.events.append(ev)
        self.log.event(t, name, detail)

    def _record(self, st, s, cmd, u, a, events, clamped) -> None:
        """This tick as one :class:`~deploy.recorder.TickRecord` (the CSV row, the MCAP message, the metrics)."""
        e = self.est.state
        tp = st.true_pos_m
        if s is not None and self.truth_at is not None and tp is not None:     # truth when the frame was taken
            tp = self.truth_at(s.t_s)
        self.recorder.record(TickRecord(
            st=st, flight_mode=self.mode, safety=self.safety.action, sample=s, cmd=cmd,
            phase=int(e.phase) if e is not None else None, frame_new=self.feed.new, u_z=u, a_xy=(a[0], a[1]),
            events=tuple(events), clamped=tuple(clamped), true_at_capture=tp,
            hold_vo=self.est.rtf_hold_vo() if (e is not None and self.est.in_rtf) else None,
            wall_s=time.monotonic() - self._wall0))

    def _finish(self) -> None:
        summary = self.summary()
        self.log.write_summary(summary)
        self.log.close()
        log.info("summary: %s", {k: summary.get(k) for k in ("scale_est", "scale_true", "scale_error", "t_est_s",
                                                              "rtf_hover_rmse_m", "landed", "ended_by")})

    def summary(self) -> dict:
        """Everything ``summary.json`` holds (ground-truth metrics only where the vehicle reports truth)."""
        from deploy.metrics import flight_metrics
        est = self.est
        s = dict(self.meta)
        s.setdefault("camera", self.camera)
        s.update(artifact=self.art.path, artifact_sha256=self.art.sha256, control=self.art.control,
                 rate_hz=self.art.rate_hz, alpha=self.art.law.alpha, d_thr=self.art.law.d_thr, vehicle_kind=getattr(self.vehicle, "kind", "?"),
                 refused=self.refused, ended_by=self.ended_by,
                 failsafes=[ev.as_dict() for ev in self.safety.events],
                 events=[ev.as_dict() for ev in self.events],
                 landed=bool(self.st.landed) if self.st is not None else False,
                 wall_time_s=time.monotonic() - self._wall0,
                 sim_time_s=(self.st.t_s if self.st is not None else 0.0), t_takeover_s=self.t_offboard,
                 autopilot=self.autopilot, pilot_control=self.pilot_control,
                 peak_oscillation_m=self.safety.peak_amp_m)
        if est.state is not None:
            s.update(phase=PHASE_NAMES[est.phase], estimated=est.estimated,
                     scale_est=est.scale if est.estimated else None,
                     t_est_s=est.t_est_s if est.estimated else None,
                     k_up=float(est.state.k_up), k_down=float(est.state.k_down),
                     k_cr=est.k_cr if est.estimated else None, n_adapt=int(est.state.n_adapt))
        else:
            s.update(phase=None, estimated=False, scale_est=None, t_est_s=None)
        if hasattr(est, "summary_fields"):        # an estimator plug-in's own fields (deploy.runtime_inertial)
            s.update(est.summary_fields())
        s.update(flight_metrics(self.recorder.trace, art=self.art, scale_est=s.get("scale_est"),
                                t_rtf=self.t_rtf, rtf_hover_end=self._rtf_hover_end))
        if s["wall_time_s"] > 0:
            s["realtime_factor"] = s["sim_time_s"] / s["wall_time_s"]
        return s
