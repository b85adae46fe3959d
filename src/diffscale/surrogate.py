"""A differentiable twin of the estimator law (:mod:`diffscale.law`) with an explicit temperature.

The hard law (eqs. 25–30) has three non-smooth parts: ``|u|``, the window maximum of eq. 25 and the
threshold/phase logic (``D > D_thr`` starts step 2, ``D < D_thr`` at the end of a window ends it).
:class:`SurrogateLaw` replaces them, keeping the parameters' meaning (same :class:`~diffscale.law.LawParams`,
:class:`~diffscale.law.LawStatic`, :class:`~diffscale.law.Measurement`):

* ``|u|`` → ``sqrt(u² + ε²) − ε`` with ``ε = τ · ABS_FRAC · m · D_thr`` (``m`` = 1 in velocity mode);
* the running max of eq. 25 → a streaming log-sum-exp ``smax(a, b) = max + τ_m log(1 + e^{−|a−b|/τ_m})``
  with ``τ_m = τ · LSE_FRAC · D_thr`` (over-estimates the max by at most ``τ_m log(#samples)``);
* ``D > D_thr`` → ``σ((D − D_thr) / (τ D_thr))`` — the temperature ``τ`` is *relative* to the threshold;
* the rise → decrease switch and the "stable again" stop → **soft latches**: float phase weights
  ``w_rise + w_fall + w_done = 1``. Within a main window ``D`` only grows, so
  ``w_rise = w_rise(window start) · (1 − σ_det(D))`` moves mass monotonically into ``w_fall``; at the end
  of every window the falling mass moves to ``w_done`` with weight ``σ((D_thr − D)/(τ D_thr))``;
* the two end gains → soft-weighted averages: ``k_up = Σ Δw_fall · K / Σ Δw_fall``,
  ``k_down = Σ Δw_done · K / Σ Δw_done``; the estimate time likewise;
* the gain follows a mean-field update: the eq. 29 step is scaled by the rising fraction
  ``w_rise / (w_rise + w_fall)``, the slow decrease by the falling fraction.

Window timing (when a window restarts, how long it is, when the law stops) is discrete and stays
*hard*: a skeleton phase ``phase`` is driven by the hard comparisons of the surrogate's own (smooth)
``D``. Timing carries no gradient in the hard law either; all continuous outputs are soft.

Modes (:attr:`SurrogateLaw.mode`):

* ``"soft"`` — the smooth forward pass above; as ``τ → 0`` it reproduces the hard law (tests check gains,
  phase switches, ``K_cr`` and the rollout metrics).
* ``"st"`` — straight-through: every smoothed quantity is ``soft + stop_gradient(hard − soft)``, so the
  forward pass *is* the hard law and the backward pass uses the soft derivatives.

The temperature lives in the state (``SurrogateState.temp``) so that annealing it does not recompile;
``SurrogateLaw.temperature`` is only the initial value.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from . import law as L
from .law import DONE, THRUST, Command, LawParams, LawStatic, Measurement

ABS_FRAC = 0.05     # ε of the smooth |u|, per (m · D_thr · τ)
LSE_FRAC = 0.05     # log-sum-exp temperature, per (D_thr · τ)
_TINY = 1e-12


class SurrogateState(NamedTuple):
    """The surrogate's state. Fields shared with :class:`~diffscale.law.LawState` have its meaning
    (``phase`` is the hard timing skeleton); ``k_up``/``k_down``/``t_est_s`` are soft-weighted averages."""
    k: object
    phase: object        # hard skeleton phase: RISING / FALLING / DONE / FAILED (int)
    count: object
    ring: object         # [W] smooth |u| of the current sub-window
    d: object            # smooth D of the current main window
    scale_est: object
    t_s: object
    n_adapt: object
    z_ref: object
    z_hold: object
    xy_ref: object
    w_rise: object       # soft phase weights (sum to 1 together with w_done)
    w_fall: object
    w_done: object
    w_rise0: object      # w_rise at the start of the current main window
    kup_num: object      # Σ Δw_fall · K
    kup_den: object      # Σ Δw_fall
    kdn_num: object      # Σ Δw_done · K
    kdn_den: object
    t_num: object        # Σ Δw_done · t
    temp: object         # temperature τ (relative to D_thr); carried so annealing does not recompile
    e_prev: object       # noise floor (law.floor_update), as in LawState
    fl_sum: object
    fl_n: object
    fl_ticks: object
    k_last: object       # step2 "fallback" (law.LawState): the fall-back gain, hard skeleton like phase
    creep: object        # skeleton: 0 settling, 1 rising slowly to the next detection
    w_creep: object      # soft weight of the slow rise (step2 "fallback"; 0 otherwise)
    w_creep0: object     # w_creep at the start of the current window
    hist: object         # detector "covariance" (law.LawState): the command's delay line
    quiet: object        # stable_check "sliding" (law.quiet_update): hard skeleton like phase

    @property
    def k_up(self):
        return self.kup_num / (self.kup_den + _TINY)

    @property
    def k_down(self):
        return self.kdn_num / (self.kdn_den + _TINY)

    @property
    def t_est_s(self):
        import jax.numpy as jnp
        return jnp.where(self.kdn_den > 0, self.t_num / (self.kdn_den + _TINY), jnp.inf)


def _sg(x):
    import jax
    return jax.lax.stop_gradient(x)


@dataclass(frozen=True)
class SurrogateLaw:
    """Plug-in law implementation for :func:`diffscale.rollout.make_env` (``law_impl=``).

    Args:
      mode: ``"soft"`` (smooth forward) or ``"st"`` (straight-through: hard forward, soft backward).
      temperature: initial relative temperature ``τ`` (see module docstring); override per call with
        ``state._replace(temp=...)``.

    Example:
        >>> env = rollout.make_env(scenario, law_cfg, law_impl=SurrogateLaw("soft", 0.1))  # doctest: +SKIP
    """
    mode: str = "soft"
    temperature: float = 0.1

    def __post_init__(self):
        if self.mode not in ("soft", "st"):
            raise ValueError(f"SurrogateLaw.mode = {self.mode!r}: expected 'soft' or 'st'")
        if not (self.temperature >= 0):
            raise ValueError(f"SurrogateLaw.temperature = {self.temperature!r}: expected >= 0")

    # ------------------------------------------------------------------ smooth primitives
    def _mix(self, soft, hard):
        if self.mode == "st":
            return soft + _sg(hard - soft)
        return soft

    def soft_abs(self, u, eps, xp):
        return self._mix(xp.sqrt(u * u + eps * eps) - eps, xp.abs(u))

    def soft_max(self, a, b, tau_m, xp):
        hi = xp.maximum(a, b)
        t = xp.maximum(tau_m, _TINY)
        soft = hi + t * xp.log1p(xp.exp(-xp.abs(a - b) / t))
        return self._mix(soft, hi)

    def soft_gt(self, x, thr, tau, xp):
        """σ((x − thr)/(τ thr)); a step at τ = 0."""
        import jax
        z = (x - thr) / (xp.maximum(tau, _TINY) * thr)
        return self._mix(jax.nn.sigmoid(z), (x > thr).astype(z.dtype))

    # ------------------------------------------------------------------ law interface
    def init(self, params: LawParams, static: LawStatic, xp=np, *, pos0=None) -> SurrogateState:
        h = L.init(params, static, xp, pos0=pos0)
        zero = xp.zeros(()) + 0.0 * h.k
        one = zero + 1.0
        return SurrogateState(
            k=h.k, phase=h.phase, count=h.count, ring=h.ring, d=h.d, scale_est=h.scale_est, t_s=h.t_s,
            n_adapt=h.n_adapt, z_ref=h.z_ref, z_hold=h.z_hold, xy_ref=h.xy_ref,
            w_rise=one, w_fall=zero, w_done=zero, w_rise0=one, kup_num=zero, kup_den=zero,
            kdn_num=zero, kdn_den=zero, t_num=zero, temp=zero + self.temperature,
            e_prev=h.e_prev, fl_sum=h.fl_sum, fl_n=h.fl_n, fl_ticks=h.fl_ticks,
            k_last=h.k_last, creep=h.creep, w_creep=zero, w_creep0=zero, hist=h.hist, quiet=h.quiet)

    def detector_update(self, params: LawParams, static: LawStatic, s: SurrogateState, u_abs,
                        xp) -> SurrogateState:
        """Soft version of :func:`diffscale.law.detector_update` (same skeleton, soft weights)."""
        dt, thr, tau = static.dt_s, params.d_thr, s.temp
        active = s.phase < DONE
        ring, count, d_now = L.window_push(params, static, s, u_abs, xp)
        rolling = L.rolling_rise(static) & (s.phase == L.RISING)
        d = xp.where((count >= static.window_samples) | rolling, self.soft_max(s.d, d_now, tau * LSE_FRAC * thr, xp), s.d)

        # hard skeleton (timing): law.window_events, the hard law's own, on the smooth D
        fallback = static.step2 == L.FALLBACK
        t_s = s.t_s + dt
        quiet = L.quiet_update(params, static, s, count, d_now, xp)
        ev = L.window_events(params, static, s, count, d, t_s, quiet)
        end_rise, end_fall, stable_h, timeout, restart = ev.end_rise, ev.end_fall, ev.stable, ev.timeout, ev.restart
        settled_h = ev.settled

        # soft latches: rising -> falling inside the window (D only grows within a window)
        s_det = self.soft_gt(d, thr, tau, xp)
        w_rise = xp.where(active, s.w_rise0 * (1.0 - s_det), s.w_rise)
        dw_fall = s.w_rise - w_rise
        w_fall = s.w_fall + dw_fall
        # falling -> done at the end of a window that is stable; the skeleton's stop takes the rest
        s_stab = 1.0 - self.soft_gt(d, static.stable_fraction * thr, tau, xp)   # the stable test: D < f · D_thr
        end_win = end_rise | end_fall
        if fallback:
            # slow rise -> done on a detection inside the window (a latch like rising -> falling); settling ->
            # slow rise at the end of a stable window; the skeleton's stop takes the rest
            w_creep = xp.where(active, s.w_creep0 * (1.0 - s_det), s.w_creep)
            dw_done = s.w_creep - w_creep
            dw_creep = xp.where(settled_h, w_fall, xp.where(end_win & active, w_fall * s_stab, 0.0))
            w_fall = w_fall - dw_creep
            w_creep = w_creep + dw_creep
            dw_done = dw_done + xp.where(stable_h, w_fall + w_creep, 0.0)
            w_fall = xp.where(stable_h, 0.0 * w_fall, w_fall)
            w_creep = xp.where(stable_h, 0.0 * w_creep, w_creep)
        else:
            w_creep = s.w_creep
            dw_done = xp.where(stable_h, w_fall, xp.where(end_win & active, w_fall * s_stab, 0.0))
            w_fall = w_fall - dw_done
        w_done = s.w_done + dw_done

        kup_num = s.kup_num + dw_fall * s.k
        kup_den = s.kup_den + dw_fall
        kdn_num = s.kdn_num + dw_done * s.k
        kdn_den = s.kdn_den + dw_done
        t_num = s.t_num + dw_done * t_s
        k_cr = L.critical_gain(static, kup_num / (kup_den + _TINY), kdn_num / (kdn_den + _TINY))

        # mean-field gain: eq. 29 step scaled by the rising fraction, decrease by the falling fraction
        act_old = s.w_rise + s.w_fall + s.w_creep + _TINY
        f_rise = s.w_rise / act_old
        f_fall = s.w_fall / act_old
        k_adapted = xp.clip(s.k + f_rise * L.gain_step(params, static, s.k, d, xp), 1e-6, static.k_max)
        k = xp.where(end_rise, k_adapted, s.k)
        speed = L.fall_speedup(static, d_now, thr, xp)
        if fallback:
            # the detected share of the mass falls back to k_last; settling decreases, the slow rise increases
            k = k + xp.where(active, dw_fall / act_old, 0.0) * (s.k_last - k)
            f_creep = s.w_creep / act_old
            settle_go = active & ~settled_h & ~stable_h
            rate = -f_fall * speed * xp.where(settle_go, 1.0, 0.0) + f_creep * xp.where(active & ~stable_h, 1.0, 0.0)
            k = k * xp.exp(rate * params.decrease_rate_per_s * dt)
        else:
            k = xp.where(active & ~stable_h, k * xp.exp(-f_fall * params.decrease_rate_per_s * speed * dt), k)

        phase = L.next_phase(s.phase, ev, xp)
        scale_est = xp.where(stable_h, L.scale_estimate(params, static, s, k_cr, xp),
                             xp.where(active & ~timeout, k / params.alpha, s.scale_est))
        inactive_next = phase >= DONE
        reset = restart | inactive_next
        keep = lambda new, old: xp.where(active, new, old)
        return s._replace(
            k=keep(xp.where(stable_h, k_cr, k), s.k), phase=phase,
            count=xp.where(reset, 0, count), ring=xp.where(reset & ~(rolling & end_rise), 0.0 * ring, ring),
            d=xp.where(reset, 0.0 * d, d), scale_est=keep(scale_est, s.scale_est), t_s=t_s,
            n_adapt=s.n_adapt + xp.where(end_rise, 1, 0),
            w_rise=keep(w_rise, s.w_rise), w_fall=keep(w_fall, s.w_fall), w_done=keep(w_done, s.w_done),
            w_rise0=xp.where(active & restart, w_rise, s.w_rise0),
            kup_num=keep(kup_num, s.kup_num), kup_den=keep(kup_den, s.kup_den),
            kdn_num=keep(kdn_num, s.kdn_num), kdn_den=keep(kdn_den, s.kdn_den), t_num=keep(t_num, s.t_num),
            k_last=xp.where(end_rise, s.k, s.k_last), creep=xp.where(settled_h & fallback, 1, s.creep),
            w_creep=keep(w_creep, s.w_creep), w_creep0=xp.where(active & restart, w_creep, s.w_creep0),
            quiet=xp.where(reset, 0, quiet))

    def estimator_step(self, params: LawParams, static: LawStatic, state: SurrogateState, meas: Measurement,
                       xp=np) -> tuple[SurrogateState, Command]:
        """One control tick: :func:`diffscale.law.estimator_step` with the smooth detector/law update."""
        def update(params, static, state, u_z, xp):
            m = static.mass_kg if static.control == THRUST else 1.0
            eps = state.temp * ABS_FRAC * m * params.d_thr
            sample = L.detector_sample(params, static, state, u_z, xp, abs_fn=lambda u: self.soft_abs(u, eps, xp))
            return self.detector_update(params, static, state, sample, xp)
        return L.estimator_step(params, static, state, meas, xp, update=update)


def run_law_sequence(law_impl, params: LawParams, static: LawStatic, u_seq, *, temp=None):
    """Drive a law (hard: ``law_impl=None``) open-loop with a sequence of vertical velocities.

    The vertical command is ``u = −K v`` (thrust mode) on ``v = u_seq[t]`` — a test harness for the
    detector/latch logic without physics. Returns per-tick ``(k, phase, d)`` and the final state.
    """
    import jax
    import jax.numpy as jnp
    impl = L if law_impl is None else law_impl
    s0 = impl.init(params, static, jnp, pos0=jnp.zeros(3))
    if temp is not None and law_impl is not None:
        s0 = s0._replace(temp=jnp.asarray(temp, s0.temp.dtype))

    def body(s, v):
        meas = Measurement(pos=jnp.zeros(3), vel=jnp.stack([0.0 * v, 0.0 * v, v]), valid=jnp.asarray(True))
        s, cmd = impl.estimator_step(params, static, s, meas, jnp)
        return s, (cmd.k, cmd.phase, cmd.d)

    s, tr = jax.lax.scan(body, s0, jnp.asarray(u_seq))
    return s, tr
