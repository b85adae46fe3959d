"""One recorder per flight: every control tick becomes one typed :class:`TickRecord`, which feeds the CSV
row and the MCAP message (:class:`deploy.log.FlightLog`) and the ground-truth metrics trace
(:func:`deploy.metrics.flight_metrics`), so the three can never disagree about a tick.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

NAN3 = np.full(3, np.nan)


@dataclass
class Trace:
    """What the metrics need of every tick (``deploy.metrics.flight_metrics``)."""
    t: list = field(default_factory=list)
    mode: list = field(default_factory=list)
    vo_ok: list = field(default_factory=list)
    map_id: list = field(default_factory=list)
    vo_pos: list = field(default_factory=list)
    true_pos: list = field(default_factory=list)
    hold_vo: list = field(default_factory=list)


@dataclass(frozen=True)
class TickRecord:
    """One control tick. ``st``: the vehicle state the tick used; ``sample``: the VO sample (None outside the
    VO phases); ``cmd``: the law's command (None when the law did not run); ``u_z``, ``a_xy``: what was sent
    after the clamps; ``clamped``: the clamps that acted; ``true_at_capture``: the true camera centre at the
    sample's capture (SITL; else the state's truth or None); ``hold_vo``: the RTF hold point (VO units) or None."""
    st: object
    flight_mode: str
    safety: str
    sample: object = None
    cmd: object = None
    phase: int | None = None
    frame_new: bool | None = None
    u_z: float = 0.0
    a_xy: tuple = (0.0, 0.0)
    events: tuple = ()
    clamped: tuple = ()
    true_at_capture: np.ndarray | None = None
    hold_vo: np.ndarray | None = None
    wall_s: float = 0.0
    utc_s: float = field(default_factory=time.time)

    def columns(self) -> dict:
        """The log row (deploy.log.COLUMNS)."""
        st, s, cmd = self.st, self.sample, self.cmd
        tp = st.true_pos_m
        return dict(
            t_s=st.t_s, wall_s=self.wall_s, utc_s=self.utc_s, ap_time_boot_ms=st.ap_time_boot_ms,
            ap_mode=st.ap_mode or st.mode, flight_mode=self.flight_mode, phase=self.phase,
            vo_state=s.state if s else "", vo_ok=s.ok if s else None, vo_map_id=s.map_id if s else None,
            vo_n_tracked=s.n_tracked if s else None, frame_t_s=s.t_s if s else None,
            frame_new=self.frame_new if s else None,
            vo_x=s.pos[0] if s else None, vo_y=s.pos[1] if s else None, vo_z=s.pos[2] if s else None,
            vo_vx=s.vel[0] if s else None, vo_vy=s.vel[1] if s else None, vo_vz=s.vel[2] if s else None,
            d=cmd.d if cmd else None, k=cmd.k if cmd else None, scale=cmd.scale if cmd else None,
            law_u_z=cmd.u_z if cmd else None, law_a_x=cmd.a_xy[0] if cmd else None,
            law_a_y=cmd.a_xy[1] if cmd else None, cmd_u_z=self.u_z, cmd_a_x=self.a_xy[0], cmd_a_y=self.a_xy[1],
            safety=self.safety,
            events="|".join([ev.name for ev in self.events] + [f"clamp:{c}" for c in
                                                               tuple(self.clamped) + (cmd.clamped if cmd else ())]),
            true_x_m=tp[0] if tp is not None else None, true_y_m=tp[1] if tp is not None else None,
            true_z_m=tp[2] if tp is not None else None,
            true_vz_mps=st.true_vel_mps[2] if st.true_vel_mps is not None else None)


class Recorder:
    """Writes each :class:`TickRecord` to the flight log (CSV + MCAP) and the metrics :class:`Trace`."""

    def __init__(self, flog):
        self.log = flog
        self.trace = Trace()
        self.n_ticks = 0

    def record(self, rec: TickRecord) -> None:
        self.log.row(**rec.columns())
        s, tr = rec.sample, self.trace
        tr.t.append(rec.st.t_s)
        tr.mode.append(rec.flight_mode)
        tr.vo_ok.append(bool(s.ok) if s else False)
        tr.map_id.append(s.map_id if s else -1)
        tr.vo_pos.append(s.pos.copy() if s else NAN3.copy())
        tr.true_pos.append(rec.true_at_capture.copy() if rec.true_at_capture is not None else NAN3.copy())
        tr.hold_vo.append(rec.hold_vo.copy() if rec.hold_vo is not None else NAN3.copy())
        self.n_ticks += 1
