"""The estimator law: oscillation detector, two-step adaptive gain, pseudo-scale and RTF control.

This is the exact (hard) law that flies. It is written once, array-generic: every function takes
the array module ``xp`` (``numpy`` on the drone, ``jax.numpy`` in the study) and uses only
element-wise operations and ``xp.where`` for branching, so the same code runs under ``jit``/``vmap``
and in plain numpy. This module must never import JAX (``deploy.runtime`` imports it).

One control tick (:func:`estimator_step`):

1. Command from the current state: adaptive mode closes the vertical loop on *unscaled* VO with the
   gain ``K`` (thrust mode, eq. 5: ``u = K (0 - V_z^v)``; velocity mode, eq. 37:
   ``u = K (Z* - Z^v)``); horizontal PID on unscaled X, Y scaled by the pseudo-scale ``λ' = K/α``
   (eq. 30). RTF mode flies on ``λ̂``-scaled VO with metric gains.
2. Detector (eq. 25 / 28): ``|u|`` enters a sub-window of ``W`` samples; once the current main window
   holds ``W`` samples, ``D = max(D, Σ|u| / (m W))`` (``m`` = 1 in velocity mode).
3. Adaptive law: step 1 (rising): at the end of a main window of ``n W`` samples without detection,
   ``K ← K + P K (D_thr − D) / D`` (eq. 29; the step is limited to ``K (1 + max_step_ratio)``);
   ``D > D_thr`` is a detection: ``k_up = K`` and step 2 starts. Step 2 (falling): ``K`` decays at
   ``decrease_rate_per_s``; a window of ``n_windows_stable · W`` samples with ``D < D_thr`` means
   stable again: ``k_down = K``, ``K_cr ≈ w k_up + (1 − w) k_down`` (:func:`critical_gain`; the paper's
   midpoint ``w = 1/2``), ``λ̂ = K_cr / α``, RTF mode. ``stable_check = "sliding"`` (:attr:`LawConfig.stable_check`)
   tests the same window every tick (:func:`quiet_update`), so ``k_down`` is not quantized by the window's length;
   ``stable_fraction`` < 1 makes "stable" read ``D < stable_fraction · D_thr`` (with the fall back: the settling
   ends on a quiet loop, not with a residual oscillation up to ``D_thr`` that the slow rise then starts from).
   No estimate after ``timeout_s`` → failed (RTF on the last pseudo-scale).
   ``step2 = "fallback"`` (:attr:`LawConfig.step2`, velocity mode's profile): on detection ``K`` returns to
   ``k_last``, the gain of the last main window without detection; step 2's decrease runs from there until a stable
   window, then ``K`` rises at ``decrease_rate_per_s`` until ``D > D_thr`` again: ``k_down`` = that gain. The
   oscillation is left while it is small (in velocity mode a saturated one outlives ``K_cr``) and ``K_cr`` is
   approached from below. With ``stable_check = "sliding"`` as well, the slow rise is one window, tested every tick,
   and step 1's ring is kept across the end of a rising window (:func:`rolling_rise`): no blind ``W`` samples after a
   restart in either.

Sums inside the detector only use samples of the current window, so a gain change is never judged on
the response to the previous gain.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .config import LawConfig

RISING, FALLING, DONE, FAILED = 0, 1, 2, 3
THRUST, VELOCITY = 0, 1
MEAN_ABS, RMS, COVARIANCE = 0, 1, 2     # LawStatic.detector (LawConfig.detector "mean_abs" / "rms" / "covariance")
DETECTOR_CODES = {"mean_abs": MEAN_ABS, "rms": RMS, "covariance": COVARIANCE}
HIST_TICKS = 64                         # the covariance detector's command history: its longest lag, ticks
DECREASE, FALLBACK = 0, 1               # LawStatic.step2 (LawConfig.step2 "decrease" / "fallback")
WINDOW, SLIDING = 0, 1                  # LawStatic.stable_check (LawConfig.stable_check "window" / "sliding")
RMS_PER_MEAN_ABS = float(np.sqrt(np.pi / 2))   # RMS / mean |n| of Gaussian noise


class LawParams(NamedTuple):
    """The continuous (tunable) law parameters as arrays/floats (a pytree under JAX)."""
    d_thr: object
    p_gain: object
    alpha: object
    k0: object
    decrease_rate_per_s: object
    noise_floor_gain: object = 0.0   # κ of the noise-floor detector (0 = the paper's detector)
    noise_bias_gain: object = 0.0    # β: λ̂ = K_cr / α · exp(β ρ) (calibrated with α; 0 = the paper's estimate)
    noise_bias_alpha_gain: object = 0.0   # β_α: the noise slope's change with ln α (α(N): with the delay)
    noise_bias_quad: object = 0.0    # β₂: the correction's ρ² term
    noise_bias_quad_alpha_gain: object = 0.0   # β₂α: the ρ² term's change with ln α
    noise_ratio_max: object = 0.0    # ρ clamp of the correction (the calibration's largest ρ; 0 = none)


class LawStatic(NamedTuple):
    """Everything fixed for a run: shapes, mode, rates and the non-tuned gains (hashable)."""
    control: int                  # THRUST or VELOCITY
    dt_s: float                   # control period T_s
    mass_kg: float                # m in eq. 25 (thrust mode) and for the RTF thrust command
    window_samples: int
    n_windows: int
    n_windows_stable: int
    max_step_ratio: float
    k_up_weight: float            # K_cr = w k_up + (1 - w) k_down
    fall_boost: float             # step 2 decreases faster while D > D_thr (fall_speedup); 0 = the paper
    detector: int                 # MEAN_ABS (the paper), RMS or COVARIANCE (detector_value)
    step2: int                    # DECREASE (the paper) or FALLBACK (detector_update)
    k_max: float
    timeout_s: float
    u_max: float                  # clamp of the vertical command (N of thrust offset, or m/s)
    a_xy_max: float               # clamp of the horizontal acceleration command, m/s²
    xy_kp: float
    xy_kd: float
    rtf_z_kp: float
    rtf_z_kd: float
    rtf_z_kp_vel: float
    stable_check: int = WINDOW    # step 2's stability test: WINDOW (the paper) or SLIDING (quiet_update)
    stable_fraction: float = 1.0  # step 2's stable test: D below this fraction of D_thr (1 = the paper)


class LawState(NamedTuple):
    k: object            # current gain
    phase: object        # RISING / FALLING / DONE / FAILED (int)
    count: object        # samples in the current main window
    ring: object         # [W] |u| of the current sub-window (ring buffer)
    d: object            # D of the current main window (eq. 25)
    k_up: object         # gain at the first detection
    k_down: object       # gain at which stability returned
    scale_est: object    # λ' while adapting (eq. 30), λ̂ afterwards
    t_s: object          # time since start
    t_est_s: object      # time the estimate was made (inf until then)
    n_adapt: object      # number of eq.-29 adaptations
    z_ref: object        # adaptive vertical reference in VO units (velocity mode: Z*)
    z_hold: object       # RTF metric height hold (λ̂-scaled VO units)
    xy_ref: object       # [2] horizontal reference, VO units
    # noise floor (:func:`floor_update`): mean |Δe| over the new frames of the first W valid ticks
    e_prev: object       # detector input e of the previous valid tick (VO units)
    fl_sum: object       # Σ |Δe| over frames that changed e
    fl_n: object         # number of such frames
    fl_ticks: object     # valid ticks seen (the floor is measured over the first W)
    # step2 "fallback"
    k_last: object       # gain of the last main window that ended without detection (K0 / (1 + max_step_ratio) at first)
    creep: object        # 0: settling at the fall-back gain; 1: rising slowly to the next detection (int)
    # detector "covariance"
    hist: object         # [HIST_TICKS] the command u of the last valid ticks, newest first
    # stable_check "sliding"
    quiet: object        # consecutive falling ticks whose sub-window D (the last W samples) is below D_thr (int)


class Measurement(NamedTuple):
    """What the companion computer sees each tick: VO in VO units (``world / λ``)."""
    pos: object          # [3] VO position
    vel: object          # [3] VO velocity
    valid: object        # VO tracking (bool); when False the last valid values are expected here


class Command(NamedTuple):
    u_z: object          # thrust mode: thrust minus hover thrust, N; velocity mode: vertical velocity, m/s
    a_xy: object         # [2] horizontal acceleration command, m/s² (world frame)
    d: object            # detector value this tick (for logs/plots)
    k: object            # gain used this tick
    phase: object


def params_from_config(cfg: LawConfig) -> LawParams:
    return LawParams(float(cfg.d_thr), float(cfg.p_gain), float(cfg.alpha), float(cfg.k0),
                     float(cfg.decrease_rate_per_s), float(cfg.noise_floor_gain), float(cfg.noise_bias_gain),
                     float(cfg.noise_bias_alpha_gain), float(cfg.noise_bias_quad),
                     float(cfg.noise_bias_quad_alpha_gain), float(cfg.noise_ratio_max))


def static_from_config(cfg: LawConfig, *, control: str, dt_s: float, mass_kg: float,
                       max_thrust_n: float, max_tilt_rad: float) -> LawStatic:
    if control not in ("thrust", "velocity"):
        raise ValueError(f"control = {control!r}: expected 'thrust' or 'velocity'")
    hover = mass_kg * 9.81
    u_max = min(max_thrust_n - hover, hover) * 0.95 if control == "thrust" else 2.0
    return LawStatic(
        control=THRUST if control == "thrust" else VELOCITY, dt_s=float(dt_s), mass_kg=float(mass_kg),
        window_samples=int(cfg.window_samples), n_windows=int(cfg.n_windows),
        n_windows_stable=int(cfg.n_windows_stable), max_step_ratio=float(cfg.max_step_ratio),
        k_up_weight=float(cfg.k_up_weight), fall_boost=float(cfg.fall_boost),
        detector=DETECTOR_CODES[cfg.detector],
        step2=FALLBACK if cfg.step2 == "fallback" else DECREASE,
        k_max=float(cfg.k_max), timeout_s=float(cfg.timeout_s), u_max=float(u_max),
        a_xy_max=float(9.81 * np.tan(max_tilt_rad)), xy_kp=float(cfg.xy_kp_per_s2),
        xy_kd=float(cfg.xy_kd_per_s), rtf_z_kp=float(cfg.rtf_z_kp_per_s2), rtf_z_kd=float(cfg.rtf_z_kd_per_s),
        rtf_z_kp_vel=float(cfg.rtf_z_kp_vel_per_s),
        stable_check=SLIDING if cfg.stable_check == "sliding" else WINDOW,
        stable_fraction=float(cfg.stable_fraction))


def critical_gain(static: LawStatic, k_up, k_down):
    """The law's ``K_cr`` from the two end gains: ``w k_up + (1 − w) k_down``, ``w = static.k_up_weight``.

    ``k_up`` sits on the capped rise's ladder (a missed detection puts it a whole step higher), ``k_down`` is
    where the slow decrease found the loop stable again; the paper takes the midpoint (``w = 1/2``)."""
    w = static.k_up_weight
    return w * k_up + (1.0 - w) * k_down


def noise_ratio(params: LawParams, static: LawStatic, state, k, xp=np):
    """``ρ = min(K ν̂, u_max) / (m D_thr)``: the measured VO noise floor of ``D`` at gain ``K`` relative to the
    threshold (dimensionless; 0 without noise)."""
    nu = state.fl_sum / xp.maximum(state.fl_n, 1.0) / np.sqrt(2.0)
    m = static.mass_kg if static.control == THRUST else 1.0
    return xp.minimum(k * nu, static.u_max) / (m * params.d_thr)


def scale_estimate(params: LawParams, static: LawStatic, state, k_cr, xp=np):
    """``λ̂ = K_cr / α · exp((β + β_α ln α) ρ + (β₂ + β₂α ln α) ρ²)``, ``ρ = ρ(K_cr)``: eq. 22 with a correction for
    the measured noise level (noise seeds the near-critical response, so the detection comes at another K/K_cr the
    noisier the VO: lower at short delays, higher at long ones, hence a slope that changes with α(N), the
    delay's fixed-gain ratio, and a ρ² term for the noisiest). ``β = noise_bias_gain``, ``β_α =
    noise_bias_alpha_gain``, ``β₂ = noise_bias_quad``, ``β₂α = noise_bias_quad_alpha_gain`` are calibrated together
    with α (:func:`diffscale.tune.calibrate_stage`); all 0 is the paper's ``K_cr / α``. ``β₂α``: at 2 ticks and
    0.05 m/s the noise-triggered detection reads K_cr 20–27 % low once ρ > 0.6 while longer delays read high, a bend
    that one ρ² coefficient for every delay cannot follow (docs/detector/README.md). ``noise_ratio_max`` > 0 holds ρ
    at the largest ρ of the calibration episodes: beyond it the fitted polynomial is an extrapolation (ρ can reach
    u_max / (m D_thr), ~1.5 on the envelope, where the 2-tick correction of a ρ² fit would triple λ̂)."""
    rho = noise_ratio(params, static, state, k_cr, xp)
    rho = xp.where(params.noise_ratio_max > 0, xp.minimum(rho, params.noise_ratio_max), rho)
    ln_a = xp.log(params.alpha)
    slope = params.noise_bias_gain + params.noise_bias_alpha_gain * ln_a
    quad = params.noise_bias_quad + params.noise_bias_quad_alpha_gain * ln_a
    return k_cr / params.alpha * xp.exp(slope * rho + quad * rho * rho)


def fall_speedup(static: LawStatic, d_now, d_thr, xp=np):
    """Step 2's decrease runs ``1 + fall_boost · max(D_now/D_thr − 1, 0)`` times faster while the current
    sub-window's ``D`` is above the threshold: a large oscillation (K far above K_cr) is left quickly, and the
    last approach to stability, which sets ``k_down``, runs at the tuned rate. ``fall_boost`` = 0: the paper."""
    return 1.0 + static.fall_boost * xp.maximum(d_now / d_thr - 1.0, 0.0)


def init(params: LawParams, static: LawStatic, xp=np, *, pos0=None) -> LawState:
    """Initial law state; ``pos0`` is the VO position at the start (the references)."""
    zero = xp.zeros(())                     # float64 in numpy, JAX's default float under JAX
    pos0 = xp.zeros(3) if pos0 is None else pos0
    return LawState(
        k=params.k0 + zero, phase=xp.asarray(RISING), count=xp.asarray(0),
        ring=xp.zeros(static.window_samples), d=zero, k_up=zero, k_down=zero,
        scale_est=params.k0 / params.alpha + zero, t_s=zero, t_est_s=zero + np.inf, n_adapt=xp.asarray(0),
        z_ref=pos0[2] + zero, z_hold=zero, xy_ref=pos0[:2] + zero,
        e_prev=zero, fl_sum=zero, fl_n=zero, fl_ticks=xp.asarray(0),
        k_last=params.k0 / (1.0 + static.max_step_ratio) + zero, creep=xp.asarray(0),
        hist=xp.zeros(HIST_TICKS) + zero, quiet=xp.asarray(0))


def detector_input(static: LawStatic, state, meas: Measurement):
    """``e`` with ``u_adapt = K e``: ``−V_z^v`` (thrust mode) or ``Z* − Z^v`` (velocity mode), VO units."""
    return 0.0 - meas.vel[2] if static.control == THRUST else state.z_ref - meas.pos[2]


def floor_update(static: LawStatic, state, e, xp=np):
    """Measure the VO noise floor of the detector input over the first ``W`` valid ticks (at ``K0``).

    The VO sample is held between camera frames, so a change of ``e`` marks a new frame; frame-to-frame
    differences ``|Δe|`` are dominated by the measurement noise (``E|Δn| = √2 E|n|`` for white noise) and
    hardly by the slow true motion at the initial gain. After ``W`` ticks the sums stay as they are."""
    W = static.window_samples
    calibrating = state.fl_ticks < W
    add = calibrating & (state.fl_ticks > 0) & (e != state.e_prev)
    return state._replace(
        e_prev=e, fl_sum=state.fl_sum + xp.where(add, xp.abs(e - state.e_prev), 0.0),
        fl_n=state.fl_n + xp.where(add, 1.0, 0.0), fl_ticks=state.fl_ticks + xp.where(calibrating, 1, 0))


def covariance_lag(params: LawParams, static: LawStatic, xp=np):
    """The covariance detector's lag, ticks: half the period of the loop's critical oscillation, ``π m / (α T_s)``
    (``m`` = 1 in velocity mode), clipped to 1 … :data:`HIST_TICKS`. At the boundary the loop gain is 1 at the
    critical frequency: ``K_cr / (λ m) · |H(jω_c)| = ω_c`` (thrust mode: ``u = K e`` on ``m v̇ = u``; ``H`` the
    delays and lags, ``|H| ≤ 1``), so ``ω_c ≈ α / m`` (exact for a pure delay of N ticks: ``2N + 1`` ticks, the
    theory's pole angle). Within ±25 % of the true half period the oscillation's covariance keeps ≥ 70 % of its
    magnitude."""
    m = static.mass_kg if static.control == THRUST else 1.0
    lag = xp.round(np.pi * m / (xp.maximum(params.alpha, 1e-6) * static.dt_s))
    return xp.clip(lag, 1, HIST_TICKS).astype(int)


def detector_sample(params: LawParams, static: LawStatic, state, u, xp=np, abs_fn=None):
    """What one tick adds to the detector's window: ``|u|`` (the paper), ``u²`` (``rms``) or ``−u(t) u(t − L)``
    (``covariance``, L = :func:`covariance_lag`; 0 while ``u(t − L)`` is not in the current main window, so a gain
    change is never judged on the previous gain's response); ``abs_fn`` replaces ``|u|`` (the surrogate's smooth
    absolute value; the others are smooth already)."""
    if static.detector == RMS:
        return u * u
    if static.detector == COVARIANCE:
        lag = covariance_lag(params, static, xp)
        return xp.where(state.count >= lag, -u * state.hist[lag - 1], 0.0 * u)
    return xp.abs(u) if abs_fn is None else abs_fn(u)


def push_history(state, u, xp=np):
    """``hist`` with this tick's command in front (the covariance detector's delay line)."""
    return xp.concatenate([xp.reshape(u, (1,)) + 0.0 * state.hist[:1], state.hist[:-1]])


def detector_value(params: LawParams, static: LawStatic, state, window_sum, xp=np):
    """``D`` of the current sub-window from the sum of its samples (:func:`detector_sample`); ``state`` is the
    state before this tick's sample.

    ``mean_abs`` (eq. 25, with the floor of :func:`noise_floor` subtracted): ``Σ|u| / (m W) − floor``.
    ``rms``: ``√(Σu² / W − (m floor √(π/2))²) / m``. Noise and oscillation add in power, not in mean
    |u|: with noise of RMS σ on the command, ``E|s + n|`` grows only as ``s² / 2σ`` for a small oscillation
    ``s`` (the detection comes late and noise decides when), while ``E(s + n)² = s² + σ²``, so removing the
    measured noise power leaves the oscillation's RMS (``√(π/2)`` turns the floor's mean |n| into the RMS
    of Gaussian noise).
    ``covariance``: ``√(max(−Σ u(t) u(t − L) / n, 0)) / m`` over the ``n`` products of the sub-window (de Croon
    2016's delayed covariance, Paparazzi's ``cov_method`` 1, at the critical half period L): an oscillation
    ``A sin ωt`` at ``ω L = π`` gives ``A / √2`` (its RMS, as ``rms``), while VO noise that is uncorrelated over
    L ticks gives 0 on average, so broadband noise moves D only by its sampling spread, not by its power."""
    W = static.window_samples
    m = static.mass_kg if static.control == THRUST else 1.0
    if static.detector == COVARIANCE:
        n = xp.clip(state.count + 1 - covariance_lag(params, static, xp), 1, W)
        return xp.sqrt(xp.maximum(window_sum / n, 1e-12)) / m
    floor = noise_floor(params, static, state, xp)
    if static.detector == RMS:
        sigma_u = m * floor * RMS_PER_MEAN_ABS
        return xp.sqrt(xp.maximum(window_sum / W - sigma_u * sigma_u, 1e-12)) / m
    return window_sum / (m * W) - floor


def noise_floor(params: LawParams, static: LawStatic, state, xp=np):
    """``κ min(K ν̂, u_max) / m``: what VO noise alone adds to ``D`` at the current gain (``ν̂ = mean|Δe| / √2``;
    the command is clamped at ``u_max``; ``m`` = 1 in velocity mode). The detector compares ``D − floor`` with
    ``D_thr``."""
    return params.noise_floor_gain * params.d_thr * noise_ratio(params, static, state, state.k, xp)


def command(params: LawParams, static: LawStatic, state: LawState, meas: Measurement, xp=np) -> tuple:
    """Vertical and horizontal commands for this tick from the state (no state change).

    Returns ``(u_z, a_xy)``, both clamped; both 0 while the VO is not tracking (``meas.valid`` False).
    """
    rtf = state.phase >= DONE
    lam = state.scale_est
    # adaptive vertical loop on unscaled VO (eq. 5 / eq. 37)
    if static.control == THRUST:
        u_adapt = state.k * (0.0 - meas.vel[2])
        u_rtf = static.mass_kg * (static.rtf_z_kp * (state.z_hold - lam * meas.pos[2])
                                  - static.rtf_z_kd * lam * meas.vel[2])
    else:
        u_adapt = state.k * (state.z_ref - meas.pos[2])
        u_rtf = static.rtf_z_kp_vel * (state.z_hold - lam * meas.pos[2])
    u_z = xp.clip(xp.where(rtf, u_rtf, u_adapt), -static.u_max, static.u_max)
    # horizontal PID on unscaled X, Y; output scaled by λ' (eq. 30) or λ̂ (RTF) -> metric acceleration
    e = state.xy_ref - meas.pos[:2]
    a_xy = lam * (static.xy_kp * e - static.xy_kd * meas.vel[:2])
    a_xy = xp.clip(a_xy, -static.a_xy_max, static.a_xy_max)
    # VO not tracking: no feedback on the held sample (hover thrust / zero velocity, level). Holding the last
    # command instead holds one peak of the oscillation the law provokes: at u_max for a 0.3 s loss the vehicle
    # falls ~1.4 m (the envelope's crashes: every one was a dropout at a saturated command)
    u_z = xp.where(meas.valid, u_z, 0.0 * u_z)
    a_xy = xp.where(meas.valid, a_xy, 0.0 * a_xy)
    return u_z, a_xy


class WindowEvents(NamedTuple):
    """What this tick ends or decides in the two-step law's window timing (shared by the hard law and the
    surrogate, which differ only in how D and the gain's branches are weighted)."""
    detect: object      # rising and D > D_thr: step 1 ends, step 2 starts (k_up)
    end_rise: object    # rising, n_windows sub-windows without a detection: adapt K (eq. 29)
    end_fall: object    # falling, n_windows_stable sub-windows done
    stable: object      # K_cr found (k_down): "decrease": a falling window with D < D_thr; "fallback": D > D_thr
                        # again while rising slowly after the settling
    timeout: object     # active, not stable, out of time
    restart: object     # a window ends: the detector's ring and D restart
    settled: object     # a falling window with D < D_thr ("decrease": = stable; "fallback": the slow rise starts)
    creeping: object    # "fallback": falling, past the settling (rising slowly); "decrease": never


def window_push(params: LawParams, static: LawStatic, state, sample, xp=np):
    """This tick's sample into the sub-window ring: ``(ring, count, D_now)`` (D of the ring as it is now)."""
    W = static.window_samples
    idx = state.count % W
    ring = xp.where(xp.arange(W) == idx, sample, state.ring)
    count = state.count + 1
    return ring, count, detector_value(params, static, state, xp.sum(ring), xp)


def quiet_update(params: LawParams, static: LawStatic, state, count, d_now, xp=np):
    """``stable_check = "sliding"``: the number of consecutive falling ticks (this one included) at which the last
    ``W`` samples' D is below ``D_thr`` (0 while the sub-window since the fall's start is not yet full, and outside
    step 2's decrease). :func:`window_events` calls the loop stable once it reaches ``(n_windows_stable − 1) W + 1``,
    i.e. once every ``W``-sample window in the last ``n_windows_stable · W`` samples is quiet: the paper's test,
    evaluated every tick instead of once per window, so ``k_down`` is found to one tick's decrease
    (``e^(r T_s)``) instead of one window's (``e^(r n_windows_stable W T_s)``: ×1.37 at 0.317 /s and 1 s)."""
    if static.stable_check != SLIDING:     # the window test never reads the count: it stays 0
        return state.quiet
    falling = (state.phase == FALLING) & (state.creep == 0)
    quiet = xp.where(d_now < static.stable_fraction * params.d_thr, state.quiet + 1, 0)
    return xp.where(falling & (count >= static.window_samples), quiet, 0)


def window_events(params: LawParams, static: LawStatic, state, count, d, t_s, quiet) -> WindowEvents:
    """The law's timing on the window's D (its running max since the window started) after ``count`` samples;
    ``quiet``: :func:`quiet_update`'s count (``stable_check = "sliding"``: the settling ends on it, not on D)."""
    W = static.window_samples
    rising, falling = state.phase == RISING, state.phase == FALLING
    detect = rising & (d > params.d_thr)
    end_rise = rising & (~detect) & (count >= static.n_windows * W)
    end_fall = falling & (count >= static.n_windows_stable * W)
    creeping = falling & (state.creep > 0) if static.step2 == FALLBACK else falling & False
    if static.stable_check == SLIDING:     # the settling's window has no fixed end: it ends once it is quiet
        settled = falling & ~creeping & (quiet >= (static.n_windows_stable - 1) * W + 1)
        # "fallback"'s slow rise is one window from the settling to the detection, tested every tick on its last W
        # samples: a restart every n_windows_stable W samples would leave the detector blind for W of them (k_down
        # then up to e^(r W T_s) late)
        end_fall = settled
    else:
        settled = end_fall & (d < static.stable_fraction * params.d_thr) & ~creeping
    if static.step2 == FALLBACK:
        stable = creeping & (d > params.d_thr)
    else:
        stable = settled
    timeout = (state.phase < DONE) & (~stable) & (t_s >= static.timeout_s)
    return WindowEvents(detect, end_rise, end_fall, stable, timeout, detect | end_rise | end_fall, settled, creeping)


def rolling_rise(static: LawStatic) -> bool:
    """``stable_check = "sliding"`` with ``step2 = "fallback"``: step 1's detector keeps its ring across the end of a
    rising window (D every tick on the last ``W`` samples). Otherwise a window restart leaves it blind for ``W``
    samples, in which an oscillation that stayed just below ``D_thr`` at the window's end grows on at the next,
    higher gain (SITL, velocity mode, λ 4.8: D 0.76 D_thr at the end, the oscillation then at the 2 m/s clamp and the
    flight aborted by the 0.5 m oscillation limit before the new window held ``W`` samples). With the fall back the
    rise only brackets ``K_cr``, so a detection on the previous gain's response is harmless: the law falls back to
    that gain and settles."""
    return static.stable_check == SLIDING and static.step2 == FALLBACK


def gain_step(params: LawParams, static: LawStatic, k, d, xp=np):
    """Eq. 29's increase at the end of a rising window, capped at ``max_step_ratio`` of K."""
    d_safe = xp.maximum(d, 1e-6)
    return xp.minimum(params.p_gain * k * (params.d_thr - d) / d_safe, static.max_step_ratio * k)


def next_phase(phase, ev: WindowEvents, xp=np):
    phase = xp.where(ev.detect, FALLING, phase)
    phase = xp.where(ev.stable, DONE, phase)
    return xp.where(ev.timeout, FAILED, phase)


def detector_update(params: LawParams, static: LawStatic, state: LawState, u_abs, xp=np) -> LawState:
    """Feed this tick's sample ``u_abs`` (:func:`detector_sample`: ``|u|``, ``u²`` for ``rms``) into the
    detector and the two-step adaptive law (eqs. 25–30)."""
    dt = static.dt_s
    active = state.phase < DONE
    ring, count, d_now = window_push(params, static, state, u_abs, xp)
    rolling = rolling_rise(static) & (state.phase == RISING)
    d = xp.where((count >= static.window_samples) | rolling, xp.maximum(state.d, d_now), state.d)
    falling = state.phase == FALLING
    t_s = state.t_s + dt
    quiet = quiet_update(params, static, state, count, d_now, xp)
    ev = window_events(params, static, state, count, d, t_s, quiet)
    # step 1: end-of-window adaptation (eq. 29); step 2: slow decrease, which a stable window ends ("fallback": a
    # stable window ends the settling at the fall-back gain, and the slow rise after it ends at the next detection)
    k_adapted = xp.clip(state.k + gain_step(params, static, state.k, d, xp), 1e-6, static.k_max)
    fallback = static.step2 == FALLBACK
    k_fall = state.k * xp.exp(-params.decrease_rate_per_s * fall_speedup(static, d_now, params.d_thr, xp) * dt)
    k_creep = state.k * xp.exp(params.decrease_rate_per_s * dt)

    k = xp.where(ev.end_rise, k_adapted, state.k)
    if fallback:
        k = xp.where(ev.detect, state.k_last, k)
        k = xp.where(falling & ~ev.creeping & ~ev.settled, k_fall, k)
        k = xp.where(ev.creeping & ~ev.stable, k_creep, k)
    else:
        k = xp.where(falling & ~ev.stable, k_fall, k)
    k_up = xp.where(ev.detect, state.k, state.k_up)
    k_down = xp.where(ev.stable, state.k, state.k_down)
    k_cr = critical_gain(static, k_up, k_down)

    phase = next_phase(state.phase, ev, xp)
    scale_est = xp.where(ev.stable, scale_estimate(params, static, state, k_cr, xp),
                         xp.where(active & ~ev.timeout, k / params.alpha, state.scale_est))
    reset = ev.restart | (phase >= DONE)
    return state._replace(
        k=xp.where(ev.stable, k_cr, k), phase=phase,
        count=xp.where(reset, 0, count),
        ring=xp.where(reset & ~(rolling & ev.end_rise), 0.0 * ring, ring),
        d=xp.where(reset, 0.0 * d, d),
        k_up=k_up, k_down=k_down, scale_est=xp.where(active, scale_est, state.scale_est),
        t_s=t_s, t_est_s=xp.where(ev.stable, t_s, state.t_est_s),
        n_adapt=state.n_adapt + xp.where(ev.end_rise, 1, 0),
        k_last=xp.where(ev.end_rise, state.k, state.k_last),
        creep=xp.where(ev.settled & fallback, 1, state.creep), quiet=xp.where(reset, 0, quiet))


def estimator_step(params: LawParams, static: LawStatic, state: LawState, meas: Measurement,
                   xp=np, *, update=None) -> tuple[LawState, Command]:
    """One control tick: command from the current state, then detector/law update. Pure.

    ``update(params, static, state, u_z, xp) -> state`` replaces the hard detector/law update (the
    differentiable surrogate passes its smooth one); the state may be any NamedTuple with this
    module's fields. Default: :func:`detector_update` on ``|u_z|``. The command history (``hist``, the
    covariance detector's delay line) advances on valid ticks, after the update.
    """
    u_z, a_xy = command(params, static, state, meas, xp)
    was_active = state.phase < DONE
    measured = floor_update(static, state, detector_input(static, state, meas), xp)
    if update is None:
        new = detector_update(params, static, measured, detector_sample(params, static, measured, u_z, xp), xp)
    else:
        new = update(params, static, measured, u_z, xp)
    new = new._replace(hist=push_history(state, u_z, xp))
    # VO not tracking: the detector skips the tick (only the clock runs on)
    skipped = state._replace(t_s=new.t_s, phase=xp.where(new.phase == FAILED, FAILED, state.phase),
                             scale_est=new.scale_est)
    new = type(new)(*[xp.where(meas.valid, a, b) for a, b in zip(new, skipped)])
    # entering RTF: hold the current height, now in metric (λ̂-scaled) units, and the current XY
    entered = was_active & (new.phase >= DONE)
    z_hold = xp.where(entered, new.scale_est * meas.pos[2], state.z_hold)
    xy_ref = xp.where(entered, meas.pos[:2], state.xy_ref)
    new = new._replace(z_hold=z_hold, xy_ref=xy_ref)
    return new, Command(u_z=u_z, a_xy=a_xy, d=state.d, k=state.k, phase=state.phase)
