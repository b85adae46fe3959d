"""The numpy estimator runtime: :func:`diffscale.law.estimator_step` under ``xp = numpy``.

This is the study's law itself (the same array-generic code, not a re-write); the runtime only
builds ``LawParams``/``LawStatic`` from a frozen :class:`~deploy.artifact.Artifact`, keeps the state,
applies the artifact's output clamps (gain, λ', |u_z|, tilt) and exposes RTF setpoint offsets for
waypoints. Imports numpy and ``diffscale.law``/``diffscale.config`` only — no JAX, no MuJoCo
(``tests/deploy/test_deploy_runtime.py`` checks ``sys.modules`` in a subprocess).

Example::

    est = Estimator(load_artifact("deploy/estimator_default.json"))
    est.reset(pos0_vo)
    cmd = est.step(pos_vo, vel_vo, valid=True)   # cmd.u_z [N or m/s], cmd.a_xy [m/s²]
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from diffscale import law as L

from deploy.artifact import Artifact, boundary_alpha

log = logging.getLogger(__name__)
G = 9.81
PHASE_NAMES = {L.RISING: "rising", L.FALLING: "falling", L.DONE: "done", L.FAILED: "failed"}


@dataclass(frozen=True)
class RuntimeCommand:
    """One tick's output of :meth:`Estimator.step` (all clamped).

    Attributes:
        u_z: thrust mode: thrust offset from hover, N (total vertical force m g + u_z);
            velocity mode: vertical velocity command, m/s.
        a_xy: horizontal acceleration command, m/s², world frame (2,).
        d: detector value D of this tick (eq. 25/28: m/s² or m/s).
        k: gain used this tick.
        phase: law phase (0 rising, 1 falling, 2 done/RTF, 3 failed/RTF on λ').
        scale: λ' while adapting, λ̂ after the estimate (m per VO unit).
        clamped: names of the clamps that acted this tick.
    """
    u_z: float
    a_xy: np.ndarray
    d: float
    k: float
    phase: int
    scale: float
    clamped: tuple = ()


def law_static(art: Artifact) -> L.LawStatic:
    """The law's static configuration for this artifact (rate, mass, output clamps)."""
    v = art.vehicle
    st = L.static_from_config(art.law, control=art.control, dt_s=art.dt_s, mass_kg=v["mass_kg"],
                              max_thrust_n=v["max_thrust_n"], max_tilt_rad=art.limits["max_tilt_rad"])
    u_max = art.limits.get("u_z_max")
    if u_max is not None:
        st = st._replace(u_max=float(min(st.u_max, u_max)))
    return st._replace(k_max=float(min(st.k_max, art.limits["k_max"])))


def vo_sample(pos, vel, valid: bool) -> tuple:
    """``(pos, vel, valid)`` of one VO sample as 3-vectors; a non-finite sample is not valid."""
    pos = np.asarray(pos, float).reshape(3)
    vel = np.asarray(vel, float).reshape(3)
    return pos, vel, bool(valid) and bool(np.all(np.isfinite(pos)) and np.all(np.isfinite(vel)))


class Estimator:
    """Stateful wrapper around the pure law. ``reset()`` then ``step()`` once per control tick."""

    def __init__(self, art: Artifact):
        self.art = art
        self.params = L.params_from_config(art.law)
        self.static = law_static(art)
        self.scale_min = float(art.limits["scale_min"])
        self.scale_max = float(art.limits["scale_max"])
        # λ' = K/α overstates λ by K/k_down while adapting (α is calibrated on where the law ends, k_down);
        # the oscillation limit reads the amplitude with K/α_0 instead (see monitor_scale)
        self._monitor_per_scale = float(art.law.alpha) / boundary_alpha(art)
        self.state: L.LawState | None = None
        self._last_pos = np.zeros(3)
        self._last_vel = np.zeros(3)
        self._rtf_offset_m = np.zeros(3)
        self._rtf_base: tuple | None = None

    # ------------------------------------------------------------------ lifecycle
    def reset(self, pos0=None) -> None:
        """Start a new estimation; ``pos0`` is the VO position (VO units) to hold, default the origin."""
        pos0 = np.zeros(3) if pos0 is None else np.asarray(pos0, float).reshape(3)
        self.state = L.init(self.params, self.static, np, pos0=pos0)
        self._last_pos = pos0.copy()
        self._last_vel = np.zeros(3)
        self._rtf_offset_m = np.zeros(3)
        self._rtf_base = None

    @property
    def phase(self) -> int:
        return int(self.state.phase)

    @property
    def in_rtf(self) -> bool:
        return self.phase >= L.DONE

    @property
    def estimated(self) -> bool:
        return self.phase == L.DONE

    @property
    def scale(self) -> float:
        """λ' while adapting, λ̂ after the estimate, m per VO unit."""
        return float(self.state.scale_est)

    @property
    def monitor_scale(self) -> float:
        """The scale (m per VO unit) the flight's oscillation limit applies to the VO amplitude.

        While adapting: ``K / α_0(N)`` (:func:`deploy.artifact.boundary_alpha`), i.e. λ' × ``alpha_factor``. The law
        detects and turns back well above the boundary (``k_up`` ≈ 1.3–2.5 ``K_cr``), where λ' = ``K / α`` reads
        λ 2–3× too high and aborted flights whose true oscillation was 0.22 m against the 0.5 m limit. The law's own
        oscillation grows only while ``K > α_0 λ``, so ``K / α_0`` ≥ λ while it grows and ≈ λ at its peak (K back at
        the boundary; SITL flights: 0.97–1.5× the true peak, within the twin's few-% agreement). After the estimate:
        λ̂."""
        if self.in_rtf:
            return self.scale
        return self.scale * self._monitor_per_scale

    @property
    def t_est_s(self) -> float:
        return float(self.state.t_est_s)

    @property
    def k_cr(self) -> float:
        """The law's K_cr from its end gains, weighted as the law weighs them (``law.critical_gain``)."""
        return float(L.critical_gain(self.static, self.state.k_up, self.state.k_down))

    # ------------------------------------------------------------------ one tick
    def step(self, pos, vel, valid: bool = True) -> RuntimeCommand:
        """One control tick. ``pos``/``vel`` VO units (and per s); invalid samples hold the last valid ones."""
        if self.state is None:
            raise RuntimeError("Estimator.step() before reset()")
        pos, vel, valid = vo_sample(pos, vel, valid)
        if valid:
            self._last_pos, self._last_vel = pos, vel
        meas = L.Measurement(pos=self._last_pos, vel=self._last_vel, valid=np.asarray(valid))
        was_rtf = self.in_rtf
        new, cmd = L.estimator_step(self.params, self.static, self.state, meas, np)
        clamped = []
        # safety clamps on the state (inactive in nominal flight; logged when they act)
        lam = float(new.scale_est)
        if not (self.scale_min <= lam <= self.scale_max) or not math.isfinite(lam):
            lam_c = float(np.clip(np.nan_to_num(lam, nan=self.scale_min), self.scale_min, self.scale_max))
            log.warning("scale %.4g outside [%.4g, %.4g]: clamped to %.4g", lam, self.scale_min, self.scale_max, lam_c)
            new = new._replace(scale_est=np.asarray(lam_c))
            clamped.append("scale")
        k = float(new.k)
        if not (0.0 < k <= self.static.k_max) or not math.isfinite(k):
            new = new._replace(k=np.asarray(float(np.clip(np.nan_to_num(k, nan=1e-6), 1e-6, self.static.k_max))))
            clamped.append("gain")
        if not was_rtf and new.phase >= L.DONE:
            self._rtf_base = (np.asarray(new.xy_ref, float).copy(), float(new.z_hold))
            log.info("RTF: phase %s, scale %.4g m/VO (k_cr %.4g), %.2f s after the take-over", PHASE_NAMES[int(new.phase)],
                     float(new.scale_est), 0.5 * float(new.k_up + new.k_down), float(new.t_s))
        self.state = new
        u_z = float(cmd.u_z)
        a_xy = np.asarray(cmd.a_xy, float)
        if not math.isfinite(u_z):
            u_z, clamped = 0.0, clamped + ["u_z_nan"]
        if not np.all(np.isfinite(a_xy)):
            a_xy, clamped = np.zeros(2), clamped + ["a_xy_nan"]
        return RuntimeCommand(u_z=u_z, a_xy=a_xy, d=float(cmd.d), k=float(cmd.k), phase=int(cmd.phase),
                              scale=float(self.state.scale_est), clamped=tuple(clamped))

    # ------------------------------------------------------------------ RTF setpoints
    def set_rtf_offset(self, offset_m) -> None:
        """Move the RTF hold point by ``offset_m`` (3,) metres from where RTF began (waypoints).

        Horizontal references are stored in VO units (divided by λ̂), the height in λ̂-scaled units.
        """
        if not self.in_rtf or self._rtf_base is None:
            raise RuntimeError("set_rtf_offset: only in RTF mode (after the estimate)")
        off = np.asarray(offset_m, float).reshape(3)
        xy0, z0 = self._rtf_base
        lam = self.scale
        self._rtf_offset_m = off
        self.state = self.state._replace(xy_ref=xy0 + off[:2] / lam, z_hold=np.asarray(z0 + off[2]))

    def rtf_hold_vo(self) -> np.ndarray:
        """The RTF hold point in VO units (3,)."""
        return np.array([float(self.state.xy_ref[0]), float(self.state.xy_ref[1]),
                         float(self.state.z_hold) / self.scale])
