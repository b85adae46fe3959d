"""The flight plan's mode sequence (deploy/mode_machine.py), driven tick by tick without a vehicle."""
import pytest

from deploy.mode_machine import Inputs, Plan, PlanState, plan_step

PLAN = Plan(takeoff_s=4.0, sway_period_s=3.0, vo_stable_s=0.5, vo_init_timeout_s=12.0, duration_s=60.0,
            n_waypoints=2, waypoint_hold_s=4.0, dt_s=0.01)


def _run(mode, t0, t1, ps, vo_ok=lambda t: None, **kw):
    """Step from t0 to t1 (s) in ``mode`` until an action changes it; (state, [(t, action)])."""
    out = []
    for k in range(int(round((t1 - t0) / PLAN.dt_s)) + 1):
        t = round(t0 + k * PLAN.dt_s, 6)
        ps, acts = plan_step(PLAN, ps, Inputs(t_s=t, mode=mode, vo_ok=vo_ok(t), **kw))
        out += [(t, a) for a in acts]
        if any(a[0] in ("mode", "take_over", "refuse", "land") for a in acts):
            break
    return ps, out


def test_takeoff_then_sway():
    ps, acts = _run("takeoff", 0.0, 10.0, PlanState(t_start_s=0.0))
    assert acts == [(4.0, ("mode", "vo_init")), (4.0, ("sway",))] and ps.t_sway_s == 4.0


def test_take_over_after_the_sway_once_the_vo_was_stable():
    ps = PlanState(t_start_s=0.0, t_sway_s=4.0)
    ps, acts = _run("vo_init", 4.0, 20.0, ps, vo_ok=lambda t: t >= 5.0)        # valid from 1 s into the sway
    assert acts[0] == (5.0, ("vo_initialized",))
    assert acts[-1] == (7.0, ("take_over",)) and ps.t_takeover_s == 7.0        # the sway (3 s) ends at 7 s
    # a VO that drops out restarts the stability time
    ps = PlanState(t_start_s=0.0, t_sway_s=4.0)
    ps, acts = _run("vo_init", 4.0, 20.0, ps, vo_ok=lambda t: t >= 5.0 and not 6.9 <= t < 7.2)
    assert acts[-1] == (7.7, ("take_over",))
    assert [a for _, a in acts].count(("vo_initialized",)) == 2


def test_vo_never_initializes_repeats_the_sway_then_refuses():
    ps, acts = _run("vo_init", 4.0, 30.0, PlanState(t_start_s=0.0, t_sway_s=4.0), vo_ok=lambda t: False)
    sways = [t for t, a in acts if a == ("sway",)]
    assert sways == pytest.approx([7.0, 10.0, 13.0, 16.0])
    assert acts[-1][1][0] == "refuse" and acts[-1][0] == pytest.approx(16.01)


@pytest.mark.parametrize("kw,t_land,why,event", [
    (dict(), 68.01, "duration", "duration"),
    (dict(rtf_hover_end_s=30.0), 38.0, "plan_complete", None),                 # + 2 waypoints x 4 s
    (dict(finished=True), 8.0, "plan_complete", "manoeuvre_complete")])
def test_the_law_modes_end(kw, t_land, why, event):
    ps = PlanState(t_start_s=0.0, t_sway_s=4.0, t_vo_init_s=5.0, t_takeover_s=8.0)
    ps, acts = _run("adapt", 8.0, 80.0, ps, **kw)
    t, a = acts[-1]
    assert t == pytest.approx(t_land) and a[:3] == ("land", why, event)
    assert a[4] == (why == "duration")                                        # only the duration is a failsafe
