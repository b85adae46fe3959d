"""Sensor-based scale estimators, array-generic (``xp`` = ``numpy`` on the drone, ``jax.numpy`` in the study).

Both estimators are online ``init(...) -> state`` / ``update(state, ...) -> state`` pairs of pure functions
(optax's shape) on the vertical axis, fed one control tick at a time; branching is ``xp.where`` only, so
the same code runs under ``jit``/``vmap`` and in plain numpy. This module must never import JAX.
Convention (the thesis'): ``λ`` = world units per VO unit, ``P_world = λ P_vision``.

**Altimeter ML** (Engel, Sturm, Cremers 2012, "Camera-based navigation of a low-cost quadrocopter",
tum_ardrone; section "Scale estimation"). Pairs of displacements over intervals of ``M`` ticks:
``x_i`` from the VO (VO units), ``y_i`` from the altimeter (metres). With unknown true metric
displacements ``μ_i``: ``x_i ~ N(μ_i / λ, σ_x²)``, ``y_i ~ N(μ_i, σ_y²)``. Engel et al. write the visual
displacement as ``λ_E μ_i`` (``λ_E = 1/λ``) and give the closed-form maximiser of the likelihood
(their eq. for ``λ*``):

.. math::
    λ_E^* = \\frac{\\hat s_{xx} - \\hat s_{yy} + \\operatorname{sign}(\\hat s_{xy})
            \\sqrt{(\\hat s_{xx} - \\hat s_{yy})^2 + 4 \\hat s_{xy}^2}}{2 σ_x^{-1} σ_y \\hat s_{xy}},
    \\quad \\hat s_{xx} = σ_y^2 Σ x_i^2,\\ \\hat s_{yy} = σ_x^2 Σ y_i^2,\\ \\hat s_{xy} = σ_x σ_y Σ x_i y_i

(``λ̂ = 1 / λ_E^*``). Only the three sums are kept, so the estimator is O(1) per tick. ``σ_x`` is the
VO's own displacement noise in VO units (a VO knows its covariance in its own units), ``σ_y`` the
altimeter's in metres. Its Cramér-Rao bound with the ``μ_i`` as nuisance parameters (Schur complement
of the Fisher information) is ``var λ̂ ≥ (σ_y² + λ² σ_x²) λ² / Σ μ_i²`` (:func:`ml_crb`, derived for
``λ = μ/x``: per pair ``I = (μ_i/λ²)² / (σ_x² + σ_y²/λ²)``).

**Inertial KF** (the VIO idea reduced to scale). Windows of ``2M`` ticks ``T = M T_s`` apart. In a
window the twice-integrated accelerometer gives the metric second difference
``y = z(2T) − 2 z(T) + z(0) = w(2T) − 2 w(T)`` (``w`` = displacement due to acceleration since the
window start, trapezoidal), the VO the same second difference ``x`` in VO units, so
``y = λ x + b T² + n`` with ``b`` the accelerometer bias. A linear Kalman filter on ``θ = [λ, b]``
(random walks ``q_scale_per_s``, ``q_bias``) with ``H = [x, T²]`` and
``R = N² · 2 T³/3 + 6 λ̂² σ_v²`` (white accelerometer noise of density ``N`` through the triangle kernel of
the double integral; the VO's own height noise ``σ_v`` (VO units) through the second difference, made
metric with ``λ̂ + 2 sd``: conservative while uncertain). ``x`` is itself noisy (errors in variables), which attenuates the
least-squares slope by ``Σx̄²/(Σx̄² + 6 n σ_v²)``; the reported estimate is corrected for it
(:func:`kf_scale`, "corrected least squares"; the filter's own ``θ`` keeps the attenuation).
**Excitation**: the scale is only observable through ``x``: the posterior ``var λ ≈ R / Σ x_i²``, so a
relative standard deviation ``tol`` needs ``Σ x_i² ≥ R / (tol λ)²`` (VO units²): at pure hover ``x`` is
noise (the slope attenuates to ~0), and the filter reports "not converged": convergence needs both
``sqrt(P_λλ) < tol λ̂`` and ``Σx² − 6 n σ_v² ≥ R / (tol λ̂)²`` (:func:`kf_converged`).
Windows containing an invalid VO or accelerometer sample are skipped; consecutive windows are
``2M + 1`` ticks apart, so that no VO sample enters two of them (their noise is independent).
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np


# --------------------------------------------------------------------------- altimeter ML (Engel et al.)

class MLState(NamedTuple):
    sxx: object          # Σ x_i² (VO units²)
    syy: object          # Σ y_i² (m²)
    sxy: object          # Σ x_i y_i
    n: object            # intervals used
    x0: object           # VO height at the interval start (VO units)
    y0: object           # altimeter height at the interval start (m)
    ok: object           # both samples valid since the interval start (bool)
    age: object          # ticks since the interval start (int)
    scale: object        # current λ̂ (nan before any interval)
    t_est_s: object      # first time the relative CRB-style std fell below tol (nan before)
    est_at_t: object     # λ̂ at that time


MIN_INTERVALS = 10        # the ML estimator claims nothing from fewer intervals (the bound is asymptotic)


def ml_scale(sxx, syy, sxy, sigma_x, sigma_y, xp=np):
    """Engel et al. 2012's closed-form ML scale, returned in the thesis' convention (``λ = 1/λ_E``)."""
    a = sigma_y ** 2 * sxx
    b = sigma_x ** 2 * syy
    c = sigma_x * sigma_y * sxy
    root = xp.sqrt((a - b) ** 2 + 4 * c * c)
    num = a - b + xp.sign(c) * root
    den = 2.0 * sigma_y / sigma_x * c
    return xp.where(xp.abs(num) > 0, den / xp.where(xp.abs(num) > 0, num, 1.0), xp.nan)


def ml_crb(scale, mu_sq_sum, sigma_x, sigma_y):
    """Cramér-Rao bound on ``var λ̂`` for pairs with true metric displacements (``Σ μ_i²`` m²)."""
    return (sigma_y ** 2 + scale ** 2 * sigma_x ** 2) * scale ** 2 / mu_sq_sum


def ml_init(z_vo, z_alt, xp=np) -> MLState:
    f0 = xp.asarray(0.0, dtype=xp.float32)
    nan = f0 + np.nan
    return MLState(sxx=f0, syy=f0, sxy=f0, n=f0, x0=z_vo + f0, y0=z_alt + f0, ok=xp.asarray(True),
                   age=xp.asarray(0), scale=nan, t_est_s=nan, est_at_t=nan)


def ml_update(state: MLState, z_vo, vo_valid, z_alt, alt_valid, t_s, *, interval_ticks: int, sigma_x, sigma_y,
              tol: float = 0.05, xp=np) -> MLState:
    """One tick: VO height ``z_vo`` (VO units), altimeter height ``z_alt`` (m), validity flags, time ``t_s``.

    An interval closes every ``interval_ticks`` ticks; it enters the sums when both sensors were valid at
    both ends and throughout (dropouts void the interval). ``sigma_x`` is the VO height noise (VO units,
    per sample) and ``sigma_y`` the altimeter's (m, per sample); a displacement has √2 of each.
    ``t_est_s`` is the first time (after ``MIN_INTERVALS`` intervals) the CRB-style relative standard deviation
    of λ̂ (the bound at λ̂, with ``Σ μ²`` the smaller of ``λ̂² (Σx² − n σ_x²)`` and ``Σy² − n σ_y²``) is below
    ``tol``."""
    age = state.age + 1
    ok = state.ok & vo_valid & alt_valid
    close = age >= interval_ticks
    use = close & ok
    x = z_vo - state.x0
    y = z_alt - state.y0
    sxx = state.sxx + xp.where(use, x * x, 0.0)
    syy = state.syy + xp.where(use, y * y, 0.0)
    sxy = state.sxy + xp.where(use, x * y, 0.0)
    n = state.n + xp.where(use, 1.0, 0.0)
    sx, sy = np.sqrt(2.0) * sigma_x, np.sqrt(2.0) * sigma_y
    lam = xp.where(n > 0, ml_scale(sxx, syy, sxy, sx, sy, xp), state.scale)
    lam_pos = xp.where(lam > 0, lam, 1.0)
    # Σ μ² (the motion) from both sensors beyond their noise, the smaller: an altimeter that saw no motion (or
    # a VO that saw none) never lets a wild λ̂ pass for a confident one
    mu2 = xp.minimum(lam_pos ** 2 * (sxx - n * sx ** 2), syy - n * sy ** 2)
    rel_sd = xp.sqrt(ml_crb(lam_pos, xp.maximum(mu2, 1e-30), sx, sy)) / lam_pos
    conv = (n >= MIN_INTERVALS) & (lam > 0) & (mu2 > 0) & (rel_sd < tol) & xp.isnan(state.t_est_s)
    return MLState(sxx=sxx, syy=syy, sxy=sxy, n=n,
                   x0=xp.where(close, z_vo, state.x0), y0=xp.where(close, z_alt, state.y0),
                   ok=xp.where(close, vo_valid & alt_valid, ok), age=xp.where(close, 0, age), scale=lam,
                   t_est_s=xp.where(conv, t_s, state.t_est_s), est_at_t=xp.where(conv, lam, state.est_at_t))


# --------------------------------------------------------------------------- inertial KF on [λ, b]

class KFState(NamedTuple):
    theta: object        # [2] (λ, accelerometer bias m/s²)
    P: object            # [3] covariance (P_λλ, P_λb, P_bb)
    z_start: object      # VO height at the window start (VO units)
    z_mid: object        # at the window's midpoint
    u: object            # velocity change since the window start (m/s), from the accelerometer
    w: object            # displacement due to acceleration since the window start (m)
    w_mid: object        # w at the midpoint
    ok: object           # all samples valid in this window (bool)
    age: object          # ticks since the window start (int)
    n: object            # windows used
    sxx: object          # Σ x² of the windows used (VO units²): the excitation so far
    t_est_s: object      # first time sqrt(P_λλ)/λ̂ < tol (nan before)
    est_at_t: object


class KFStatic(NamedTuple):
    half_ticks: int              # M: half window in ticks
    dt_s: float
    accel_density: float         # N, m/s²/√Hz (white accelerometer noise the filter assumes)
    vo_sigma: float              # σ_v, the VO's height noise per sample in VO units (its own covariance)
    q_scale_per_s: float = 1e-6  # λ random walk (relative² per s: slow scale drift)
    q_bias: float = 1e-6         # bias random walk, (m/s²)² per s
    scale0: float = 1.0          # prior λ
    scale0_sigma: float = 10.0   # prior std of λ (large: uninformative)
    bias0_sigma: float = 0.5     # prior std of the bias, m/s²
    tol: float = 0.05            # converged when sqrt(P_λλ) / λ̂ < tol


def kf_meas_var(st: KFStatic, scale):
    """``R`` of one window (m²) at scale ``λ``: accelerometer noise through the double integral plus VO noise."""
    T = st.half_ticks * st.dt_s
    return st.accel_density ** 2 * 2.0 * T ** 3 / 3.0 + 6.0 * (scale * st.vo_sigma) ** 2


def kf_required_excitation(st: KFStatic, scale):
    """``Σ x²`` (VO units²) of second differences the filter needs for relative std ``tol`` at scale ``λ``
    (``var λ̂ ≈ R / Σ x²``); times ``λ²`` it is the metric excitation ``Σ (Δ²z)²`` (m²)."""
    return kf_meas_var(st, scale) / (st.tol * scale) ** 2


def kf_scale(st: KFStatic, s, xp=np):
    """The filter's λ̂ corrected for the errors-in-variables attenuation (see the module docstring)."""
    noise = 6.0 * st.vo_sigma ** 2 * s.n
    return s.theta[0] * s.sxx / xp.maximum(s.sxx - noise, 0.5 * s.sxx + 1e-30)


def kf_init(st: KFStatic, z_vo, xp=np) -> KFState:
    f0 = 0.0 * xp.asarray(z_vo, dtype=xp.float32)        # the batch shape of z_vo (numpy: vectorized trials)
    return KFState(theta=xp.stack([f0 + st.scale0, f0]),
                   P=xp.stack([f0 + st.scale0_sigma ** 2, f0, f0 + st.bias0_sigma ** 2]),
                   z_start=z_vo + f0, z_mid=z_vo + f0, u=f0, w=f0, w_mid=f0, ok=xp.asarray(True),
                   age=xp.asarray(0), n=f0, sxx=f0, t_est_s=f0 + np.nan, est_at_t=f0 + np.nan)


def kf_update(st: KFStatic, s: KFState, z_vo, vo_valid, accel_z, accel_valid, t_s, xp=np) -> KFState:
    """One tick. ``accel_z`` is the gravity-compensated vertical accelerometer sample over this tick (m/s²)
    and ``z_vo`` the VO height at the tick's end (VO units), both on the same time base (the VO's latency
    already removed by the caller)."""
    dt, M = st.dt_s, st.half_ticks
    T = M * dt
    u1 = s.u + accel_z * dt
    w = s.w + 0.5 * (s.u + u1) * dt
    age = s.age + 1
    ok = s.ok & vo_valid & accel_valid
    at_mid = age == M
    w_mid = xp.where(at_mid, w, s.w_mid)
    z_mid = xp.where(at_mid, z_vo, s.z_mid)
    close = age >= 2 * M
    use = close & ok
    x = z_vo - 2.0 * z_mid + s.z_start             # VO second difference (VO units)
    y = w - 2.0 * w_mid                            # metric second difference from the accelerometer
    # predict (random walks over one window of 2T)
    ppp = s.P[0] + st.q_scale_per_s * theta_sq(s.theta[0]) * 2 * T
    ppb = s.P[1]
    pbb = s.P[2] + st.q_bias * 2 * T
    # update with H = [x, T²]
    h0, h1 = x, T * T
    # R grows with λ (the VO noise is in VO units): taken at λ̂ + 2 sd, conservative while λ̂ is uncertain (an R
    # too small early makes the filter overconfident for good), → λ̂ once converged
    R = kf_meas_var(st, xp.clip(s.theta[0] + 2.0 * xp.sqrt(xp.maximum(ppp, 0.0)), 0.0, 1e3))
    ph0 = ppp * h0 + ppb * h1                      # (P Hᵀ)_λ
    ph1 = ppb * h0 + pbb * h1                      # (P Hᵀ)_b
    S = h0 * ph0 + h1 * ph1 + R
    innov = y - (h0 * s.theta[0] + h1 * s.theta[1])
    k0, k1 = ph0 / S, ph1 / S
    th = xp.stack([s.theta[0] + k0 * innov, s.theta[1] + k1 * innov])
    Pn = xp.stack([ppp - k0 * ph0, ppb - k0 * ph1, pbb - k1 * ph1])
    theta = xp.where(use, th, s.theta)
    P = xp.where(use, Pn, s.P)
    n = s.n + xp.where(use, 1.0, 0.0)
    sxx = s.sxx + xp.where(use, x * x, 0.0)
    lam = theta[0]
    # the excitation requirement, explicit: Σx² beyond its own noise must reach R / (tol λ̂)² (with VO noise
    # alone the slope is attenuated to ~0 and P alone can look confident about it)
    signal = sxx - 6.0 * st.vo_sigma ** 2 * n
    excited = signal >= kf_required_excitation(st, xp.maximum(lam, 1e-9))
    conv = use & (lam > 0) & excited & (xp.sqrt(xp.maximum(P[0], 0.0)) < st.tol * lam) & xp.isnan(s.t_est_s)
    # the next window starts at the next tick (consecutive windows share no VO sample: independent noise)
    start = age == 0
    new = KFState(theta=theta, P=P, z_start=xp.where(start, z_vo, s.z_start), z_mid=z_mid,
                  u=xp.where(start, 0.0 * u1, u1), w=xp.where(start, 0.0 * w, w), w_mid=w_mid,
                  ok=xp.where(start, vo_valid, ok), age=xp.where(close, -1, age), n=n, sxx=sxx,
                  t_est_s=xp.where(conv, t_s, s.t_est_s), est_at_t=s.est_at_t)
    return new._replace(est_at_t=xp.where(conv, kf_scale(st, new, xp), s.est_at_t))


def theta_sq(lam):
    """λ² for the relative scale random walk (a drift of the scale is relative)."""
    return lam * lam


def kf_converged(st: KFStatic, s: KFState, xp=np):
    """True where the filter's relative scale std is below ``tol`` now and the excitation requirement is met."""
    lam = s.theta[0]
    excited = s.sxx - 6.0 * st.vo_sigma ** 2 * s.n >= kf_required_excitation(st, xp.maximum(lam, 1e-9))
    return (lam > 0) & excited & (xp.sqrt(xp.maximum(s.P[0], 0.0)) < st.tol * lam)
