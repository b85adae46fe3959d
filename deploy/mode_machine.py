"""The flight plan's mode sequence as a pure function (no vehicle, no log, no clock of its own).

:func:`plan_step` ``(plan, state, inputs) -> (state, actions)`` runs once a tick after the tick itself
(:meth:`deploy.flight.Flight._tick`, which owns the law, the safety monitor and the pilot take-over):

* ``takeoff`` → ``vo_init`` after ``takeoff_s``, asking the pilot mode for the VO-initialization sway;
* ``vo_init``: the VO counts as initialized from the first valid sample (an invalid one resets it); once
  the sway is over and the VO has been valid for ``vo_stable_s`` → ``take_over`` (the caller checks the
  map and the streams, switches to OFFBOARD / GUIDED_NOGPS and resets the law); ``vo_init_timeout_s``
  after the sway began without that → ``refuse``; while the VO is not initialized the sway is repeated
  every ``sway_period_s`` after the last one;
* the law's modes (adapt, rtf, waypoint, level_hold) → ``land`` after ``duration_s`` from the take-over
  (a failsafe), at the end of the RTF hover and the waypoints (``plan_complete``), or when the controller's
  manoeuvre is finished.

Actions are tuples: ``("mode", name)``, ``("sway",)``, ``("vo_initialized",)``, ``("take_over",)``,
``("refuse", why)``, ``("land", ended_by, event_name or None, event_detail, failsafe)``.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

LAW_MODES = ("adapt", "rtf", "waypoint", "level_hold")


@dataclass(frozen=True)
class Plan:
    """Times of the plan, s (``deploy.flight.FlightConfig``); ``dt_s`` the control tick."""
    takeoff_s: float
    sway_period_s: float
    vo_stable_s: float
    vo_init_timeout_s: float
    duration_s: float
    n_waypoints: int
    waypoint_hold_s: float
    dt_s: float


@dataclass(frozen=True)
class PlanState:
    """Flight times the sequence remembers, s: the start, the sway, the VO initialization, the take-over."""
    t_start_s: float
    t_sway_s: float | None = None
    t_last_sway_s: float | None = None
    t_vo_init_s: float | None = None
    t_takeover_s: float | None = None


@dataclass(frozen=True)
class Inputs:
    """This tick: flight time; the VO sample's validity (None: no sample yet); the RTF hover's end (None
    before the estimate); whether the controller's manoeuvre is over."""
    t_s: float
    mode: str
    vo_ok: bool | None = None
    rtf_hover_end_s: float | None = None
    finished: bool = False


def plan_step(plan: Plan, ps: PlanState, x: Inputs) -> tuple:
    t, acts = x.t_s, []
    if x.mode == "takeoff":
        if t - ps.t_start_s >= plan.takeoff_s:
            acts += [("mode", "vo_init"), ("sway",)]
            ps = replace(ps, t_sway_s=t, t_last_sway_s=t)
    elif x.mode == "vo_init":
        if x.vo_ok and ps.t_vo_init_s is None:
            ps = replace(ps, t_vo_init_s=t)
            acts.append(("vo_initialized",))
        if x.vo_ok is False:
            ps = replace(ps, t_vo_init_s=None)
        since = t - ps.t_sway_s
        sway_done = since >= plan.sway_period_s
        if ps.t_vo_init_s is not None and sway_done and t - ps.t_vo_init_s >= plan.vo_stable_s:
            acts.append(("take_over",))
            ps = replace(ps, t_takeover_s=t)
        elif since > plan.vo_init_timeout_s:
            acts.append(("refuse", f"VO not initialized {plan.vo_init_timeout_s} s after the sway began"))
        elif sway_done and ps.t_vo_init_s is None and \
                t - (ps.t_last_sway_s if ps.t_last_sway_s is not None else ps.t_sway_s) >= plan.sway_period_s - 1e-9:
            # once per period (a test of (t - t_sway) % period < dt asked twice, at 3.00 and 3.01 s, in float)
            acts.append(("sway",))
            ps = replace(ps, t_last_sway_s=t)
    elif x.mode in LAW_MODES:
        if ps.t_takeover_s is not None and t - ps.t_takeover_s > plan.duration_s:
            acts.append(("land", "duration", "duration", f"{plan.duration_s} s after take-over -> land", True))
        elif x.rtf_hover_end_s is not None and t >= x.rtf_hover_end_s + plan.n_waypoints * plan.waypoint_hold_s:
            acts.append(("land", "plan_complete", None, "", False))
        elif x.finished:
            acts.append(("land", "plan_complete", "manoeuvre_complete", "the controller's manoeuvre is over -> land",
                         False))
    return ps, tuple(acts)
