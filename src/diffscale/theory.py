"""Critical-gain analysis of the vertical loop closed on unscaled VO (paper §III, App. A–B).

A monocular VO reports ``V_vision = V_world / λ``.  Closing the vertical loop with a
proportional gain ``K`` on those unscaled numbers gives a closed loop that goes unstable
at a *critical gain* ``K_cr`` that is exactly linear in the scale ``λ`` (eq. 22:
``K_cr = α λ``).  This module computes ``K_cr``, ``α``, closed-loop poles and the root
locus (paper Fig. 3) with numpy/scipy only — no JAX, and matplotlib only inside
:func:`root_locus_plot` — so it imports fast and runs on the drone.

Two loops are modelled (σ is the Z-transform variable, N the VO delay in samples):

* ``mode="thrust"`` — thrust command on unscaled velocity feedback, ``u = K (v* − v/λ)``,
  double integrator with linear drag ``p`` (eqs. 12–16), ZOH at ``T_s``:
  ``G(σ) = (1 − a) / (λ m p σ^N (σ − a))``, ``a = e^{−p T_s}``
  (``p → 0``: ``T_s / (λ m σ^N (σ − 1))``, eq. 4).
* ``mode="velocity"`` — velocity command on unscaled position feedback,
  ``u_vz = K (Z* − Z/λ)`` (App. B, eqs. 33–39).  Ideal inner loop (``tau_s = 0``):
  ``G(σ) = T_s / (λ σ^N (σ − 1))``; with ``tau_s > 0`` the autopilot's velocity loop is a
  first-order lag (see :func:`discretize_velocity_lag`).  Mass and drag do not enter.
"""
from __future__ import annotations

import math
import numbers
from typing import NamedTuple

import numpy as np

__all__ = [
    "critical_gain", "alpha_prediction", "critical_gain_from_plant", "closed_loop_poles",
    "root_locus_map", "root_locus_plot", "discretize_velocity_lag", "plant_polynomials",
    "RootLocus",
]

_MODES = ("thrust", "velocity")


def _brentq(f, lo, hi):
    """scipy's brentq, imported lazily (scipy.optimize costs ~0.3 s to import)."""
    from scipy.optimize import brentq

    return brentq(f, lo, hi, xtol=1e-15, maxiter=200)


# ----------------------------------------------------------------------------- validation
def _is_real(x) -> bool:
    return isinstance(x, numbers.Real) and not isinstance(x, (bool, np.bool_))


def _check_delay(delay_steps) -> int:
    """Integer >= 0; integral floats (3.0) are accepted, 3.5 / True / "3" are not."""
    if not _is_real(delay_steps):
        raise ValueError(f"delay_steps must be an integer >= 0, got {delay_steps!r}")
    n = float(delay_steps)
    if not math.isfinite(n) or n < 0 or n != int(n):
        raise ValueError(f"delay_steps must be an integer >= 0, got {delay_steps!r}")
    return int(n)


def _check(scale, mass_kg, ts_s, delay_steps, drag_per_s, mode, tau_s) -> int:
    for name, val, strict in (("scale", scale, True), ("mass_kg", mass_kg, True),
                              ("ts_s", ts_s, True), ("drag_per_s", drag_per_s, False),
                              ("tau_s", tau_s, False)):
        if not _is_real(val):
            raise ValueError(f"{name} must be a real number, got {val!r}")
        v = float(val)
        if not math.isfinite(v) or (v <= 0 if strict else v < 0):
            raise ValueError(f"{name} must be {'> 0' if strict else '>= 0'} and finite, got {val!r}")
    if mode not in _MODES:
        raise ValueError(f"mode must be one of {_MODES}, got {mode!r}")
    if mode == "thrust" and float(tau_s) > 0:
        raise ValueError(f"tau_s is only modelled in mode='velocity', got tau_s={tau_s!r} "
                         "with mode='thrust'")
    return _check_delay(delay_steps)


# ----------------------------------------------------------------------------- plants
def _one_minus_exp_over(p: float, ts: float) -> float:
    """(1 − e^{−p T_s}) / p, with its p → 0 limit T_s."""
    return ts if p == 0.0 else -math.expm1(-p * ts) / p


def discretize_velocity_lag(tau_s: float, ts_s: float) -> tuple[np.ndarray, np.ndarray]:
    r"""Exact ZOH discretization of ``1 / (s (τ s + 1))`` (velocity-command height loop).

    States ``x = [Z, v]``, ``Ż = v``, ``v̇ = (u − v)/τ``.  The state-space ZOH
    ``A_d = e^{A T_s}``, ``B_d = ∫_0^{T_s} e^{A t} dt B`` has the closed form

    .. math::

        G(\sigma) = \frac{c_1 \sigma + c_0}{(\sigma - 1)(\sigma - b)},\quad
        b = e^{-T_s/\tau},\ c_1 = \tau\,(x - 1 + e^{-x}),\ c_0 = \tau\,(1 - (1+x) e^{-x}),
        \ x = T_s/\tau,

    (a Taylor series is used for ``x < 1e-3`` to avoid cancellation).  ``τ = 0`` returns
    the ideal integrator of eq. 36, ``T_s / (σ − 1)``.  The ``1/λ`` output scaling is not
    included.

    Args:
        tau_s: inner velocity-loop time constant τ [s], ≥ 0.
        ts_s: sample time T_s [s], > 0.

    Returns:
        ``(num, den)`` polynomial coefficients in σ, highest power first.

    Example:
        >>> num, den = discretize_velocity_lag(0.0, 0.01)
        >>> num.tolist(), den.tolist()
        ([0.01], [1.0, -1.0])
    """
    if tau_s == 0.0:
        return np.array([ts_s]), np.array([1.0, -1.0])
    x = ts_s / tau_s
    b = math.exp(-x)
    if x < 1e-3:  # series: x-1+e^-x = x²/2 − x³/6 + x⁴/24 …, 1-(1+x)e^-x = x²/2 − x³/3 + x⁴/8 …
        c1 = tau_s * (x**2 / 2 - x**3 / 6 + x**4 / 24 - x**5 / 120)
        c0 = tau_s * (x**2 / 2 - x**3 / 3 + x**4 / 8 - x**5 / 30)
    else:
        c1 = tau_s * (x + math.expm1(-x))
        c0 = tau_s * (-math.expm1(-x) - x * b)
    return np.array([c1, c0]), np.array([1.0, -(1.0 + b), b])


def plant_polynomials(scale: float = 1.0, *, mass_kg: float = 1.0, ts_s: float = 0.01,
                      drag_per_s: float = 0.0, mode: str = "thrust",
                      tau_s: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Delay-free discrete plant ``G(σ) = num(σ)/den(σ)`` (the loop is ``num / (σ^N den)``).

    Args: as :func:`critical_gain` (without ``delay_steps``).
    Returns: ``(num, den)`` coefficient arrays, highest power first; ``λ`` sits in ``den``.
    Example:
        >>> plant_polynomials(2.0, mass_kg=1.0, ts_s=0.01)[1].tolist()
        [2.0, -2.0]
    """
    if mode == "thrust":  # eq. 14 multiplied through by p: (1−a)/p / (λ m (σ − a))
        a = math.exp(-drag_per_s * ts_s)
        return (np.array([_one_minus_exp_over(drag_per_s, ts_s)]),
                scale * mass_kg * np.array([1.0, -a]))
    num, den = discretize_velocity_lag(tau_s, ts_s)  # eq. 36 (τ = 0) or the lag model
    return num, scale * den


def _char_poly(K, num, den, n):
    """Coefficients of σ^N den(σ) + K num(σ)."""
    lhs = np.concatenate([np.asarray(den, float), np.zeros(n)])
    rhs = K * np.asarray(num, float)
    lhs[len(lhs) - len(rhs):] += rhs
    return lhs


# ----------------------------------------------------------------------------- critical gains
def critical_gain_from_plant(num, den, delay_steps: int = 0, *, n_grid: int | None = None) -> float:
    r"""Smallest ``K > 0`` at which ``σ^N den(σ) + K num(σ)`` has a root on the unit circle.

    On ``σ = e^{jθ}`` the characteristic equation gives
    ``K = F(θ) = −e^{jNθ} den(e^{jθ}) / num(e^{jθ})``, so crossings are where ``Im F = 0``
    and ``Re F > 0``.  ``Im F`` is sampled on a dense grid of ``θ ∈ (0, π]``, every sign
    change is refined with :func:`scipy.optimize.brentq`, and ``θ = π`` and ``θ → 0``
    (``σ = 1``, real root) are checked exactly.  This is the general form of eqs. 17–18.
    Assumes the loop is stable for small ``K > 0`` (true for the plants here); with real
    coefficients the θ ∈ (−π, 0) crossings are the conjugates.

    .. math:: \sigma^N \mathrm{den}(\sigma) + K\,\mathrm{num}(\sigma) = 0,\quad \sigma = e^{j\theta}

    Args:
        num: numerator coefficients in σ, highest power first.
        den: denominator coefficients in σ (delay excluded), highest power first.
        delay_steps: pure delay N [samples], integer ≥ 0.
        n_grid: number of θ samples (default scales with N and the polynomial degree).

    Returns:
        ``K_cr`` (same units as ``1/G``); ``inf`` if no crossing exists.

    Example:
        >>> round(critical_gain_from_plant([0.01], [1.0, -1.0], 0), 9)   # eq. 7/39: 2/Ts
        200.0
    """
    n = _check_delay(delay_steps)
    num = np.atleast_1d(np.asarray(num, float))
    den = np.atleast_1d(np.asarray(den, float))

    def F(th):
        s = np.exp(1j * np.asarray(th, float))
        with np.errstate(divide="ignore", invalid="ignore"):
            return -(s**n) * np.polyval(den, s) / np.polyval(num, s)

    cands = []
    d1, n1 = np.polyval(den, 1.0), np.polyval(num, 1.0)
    # σ = 1 (θ = 0): a real crossing at K = −den(1)/num(1), unless den has a pole at σ = 1
    # (an integrator: K = 0 puts it on the circle, and K > 0 moves it inwards).
    k0 = -d1 / n1 if abs(d1) > 1e-9 * np.abs(den).sum() and n1 != 0 else np.nan
    for k in (F(math.pi), k0):
        k = complex(k)
        if np.isfinite(k) and k.real > 0 and abs(k.imag) <= 1e-9 * abs(k):
            cands.append(k.real)
    m = n_grid or 2048 + 64 * (n + len(den) + len(num))
    # uniform grid plus a log-spaced one near θ = 0 (slow plants cross at tiny θ)
    th = np.union1d(np.linspace(0.0, math.pi, m + 1)[1:], np.geomspace(1e-9, 0.1, 600))
    im = F(th).imag
    im_f = lambda t: float(F(t).imag)
    idx = np.nonzero(np.sign(im[:-1]) * np.sign(im[1:]) < 0)[0]
    roots = [th[i] for i in np.nonzero(im == 0)[0]]
    for i in idx:
        try:
            roots.append(_brentq(im_f, th[i], th[i + 1]))
        except ValueError:
            continue
    for t in roots:
        k = complex(F(t))
        # reject poles of F (zeros of num on the circle): Im flips sign through infinity there
        if np.isfinite(k) and k.real > 0 and abs(k.imag) <= 1e-6 * abs(k):
            cands.append(k.real)
    return min(cands) if cands else math.inf


def _alpha(mass_kg, ts_s, n, drag_per_s, mode, tau_s) -> float:
    """K_cr/λ for validated scalar inputs."""
    if mode == "velocity" and tau_s > 0:
        num, den = plant_polynomials(1.0, ts_s=ts_s, mode=mode, tau_s=tau_s)
        return critical_gain_from_plant(num, den, n)
    if mode == "velocity":  # eq. 36 = thrust plant with m = 1, p = 0
        mass_kg, drag_per_s = 1.0, 0.0
    a = math.exp(-drag_per_s * ts_s)
    gain = mass_kg / _one_minus_exp_over(drag_per_s, ts_s)  # m p / (1 − a), → m/Ts
    if n == 0:  # σ = −1: λ m p (1 + a) / (1 − a)  (eq. 7 / 39 at p = 0)
        return gain * (1.0 + a)
    f = lambda t: math.sin((n + 1) * t) - a * math.sin(n * t)  # eq. 19
    hi = math.pi / (n + 1)  # f(0+) > 0 > f(π/(N+1)); f/sin(Nθ) is monotone there → unique root
    theta = _brentq(f, hi * 1e-9, hi)
    return gain * math.sin(theta) / math.sin(n * theta)  # eq. 20


def critical_gain(scale: float, *, mass_kg: float = 1.0, ts_s: float = 0.01,
                  delay_steps: int = 0, drag_per_s: float = 0.0, mode: str = "thrust",
                  tau_s: float = 0.0) -> float:
    r"""Critical proportional gain ``K_cr`` of the vertical loop closed on unscaled VO.

    ``mode="thrust"`` (eqs. 7, 13–20): closed-loop polynomial
    ``λ m p σ^N (σ − a) + K (1 − a)``, ``a = e^{−p T_s}``.  ``N = 0``: the pole leaves through
    ``σ = −1``; ``N ≥ 1``: the smallest-θ root of eq. 19 (unique in ``(0, π/(N+1))``) into
    eq. 20.  ``p → 0`` uses ``m p / (1 − a) → m / T_s``.

    ``mode="velocity"`` (App. B, eqs. 36–39): ``G = T_s / (λ σ^N (σ − 1))`` — mass and drag are
    ignored.  ``tau_s > 0`` replaces the ideal inner loop by the first-order lag
    ``v̇ = (u − v)/τ``: ``1/(λ s (τ s + 1))`` discretized exactly by ZOH
    (:func:`discretize_velocity_lag`) with the same N-sample delay, and ``K_cr`` from
    :func:`critical_gain_from_plant`.

    .. math::

        K_{cr} = \frac{2 m}{T_s}\lambda\ (7),\qquad
        e^{-pT_s} = \frac{\sin((N+1)\theta)}{\sin N\theta}\ (19),\qquad
        K_{cr} = \frac{\lambda m p \sin\theta}{(1-e^{-pT_s})\sin N\theta}\ (20),\qquad
        K_{cr} = \frac{2}{T_s}\lambda\ (39)

    Args:
        scale: VO scale λ (world / vision), > 0.
        mass_kg: vehicle mass m [kg] (thrust mode), > 0.
        ts_s: sample time T_s [s], > 0.
        delay_steps: delay N [samples], integer ≥ 0.
        drag_per_s: linearized drag rate p [1/s] (eq. 11), ≥ 0 (thrust mode).
        mode: ``"thrust"`` or ``"velocity"``.
        tau_s: inner velocity-loop time constant τ [s], ≥ 0 (velocity mode only).

    Returns:
        ``K_cr`` [N·s/m in thrust mode, 1/s in velocity mode, per unit of vision-frame error];
        exactly ``α λ`` with ``α = alpha_prediction(...)``.

    Raises:
        ValueError: an argument is out of range (the message names it).

    Example:
        >>> critical_gain(2.0, mass_kg=1.0, ts_s=0.01)    # eq. 7: 2 m λ / Ts
        400.0
        >>> round(critical_gain(1.0, delay_steps=3, drag_per_s=0.5), 2)
        44.81
    """
    n = _check(scale, mass_kg, ts_s, delay_steps, drag_per_s, mode, tau_s)
    return float(scale) * _alpha(float(mass_kg), float(ts_s), n, float(drag_per_s), mode,
                                 float(tau_s))


def alpha_prediction(*, mass_kg: float = 1.0, ts_s: float = 0.01, delay_steps=0,
                     drag_per_s: float = 0.0, mode: str = "thrust", tau_s: float = 0.0):
    r"""Predicted slope ``α = K_cr / λ`` of eq. 22 (``K_cr ≈ α λ``).

    .. math:: K_{cr} \approx \alpha\lambda \quad (22)

    Args: as :func:`critical_gain` without ``scale``; ``delay_steps`` may be an array of
        integers (a delay-aware calibration table α(N)).
    Returns: ``float``, or an array of the shape of ``delay_steps``.
    Example:
        >>> alpha_prediction(ts_s=0.02)
        100.0
        >>> alpha_prediction(delay_steps=[0, 3], drag_per_s=0.5).round(1).tolist()
        [200.0, 44.8]
    """
    kw = dict(mass_kg=mass_kg, ts_s=ts_s, drag_per_s=drag_per_s, mode=mode, tau_s=tau_s)
    if np.ndim(delay_steps) == 0:
        return critical_gain(1.0, delay_steps=delay_steps, **kw)
    arr = np.asarray(delay_steps)
    return np.array([critical_gain(1.0, delay_steps=d, **kw) for d in arr.ravel().tolist()]
                    ).reshape(arr.shape)


# ----------------------------------------------------------------------------- poles / locus
def closed_loop_poles(K: float, scale: float, *, mass_kg: float = 1.0, ts_s: float = 0.01,
                      delay_steps: int = 0, drag_per_s: float = 0.0, mode: str = "thrust",
                      tau_s: float = 0.0) -> np.ndarray:
    """Closed-loop poles: roots of ``σ^N den(σ) + K num(σ)`` (eq. 16's denominator).

    Args: ``K`` the proportional gain (≥ 0); the rest as :func:`critical_gain`.
    Returns: complex array of ``N + deg(den)`` poles (``N + 1``; ``N + 2`` with ``tau_s > 0``).
    Example:
        >>> float(abs(closed_loop_poles(200.0, 1.0)).max())   # at eq. 7's K_cr the pole sits at −1
        1.0
    """
    n = _check(scale, mass_kg, ts_s, delay_steps, drag_per_s, mode, tau_s)
    num, den = plant_polynomials(scale, mass_kg=mass_kg, ts_s=ts_s, drag_per_s=drag_per_s,
                                 mode=mode, tau_s=tau_s)
    return np.roots(_char_poly(float(K), num, den, n)).astype(complex)


class RootLocus(NamedTuple):
    """Root locus samples: ``gains [G]``, ``poles [G, order]`` (complex), ``k_cr``,
    ``open_loop_poles [order]``, ``critical_poles [order]`` (poles at ``k_cr``) and the
    parameters used (``params`` dict, including ``scale``)."""
    gains: np.ndarray
    poles: np.ndarray
    k_cr: float
    open_loop_poles: np.ndarray
    critical_poles: np.ndarray
    params: dict


def root_locus_map(scale: float, *, gains=None, mass_kg: float = 1.0, ts_s: float = 0.01,
                   delay_steps: int = 0, drag_per_s: float = 0.0, mode: str = "thrust",
                   tau_s: float = 0.0) -> RootLocus:
    """Closed-loop poles over a gain sweep (the data of paper Fig. 3); no plotting.

    Args:
        scale, mass_kg, ts_s, delay_steps, drag_per_s, mode, tau_s: as :func:`critical_gain`.
        gains: gains to evaluate; default 401 points on ``[0, 1.5 K_cr]`` plus ``K_cr``.
    Returns: :class:`RootLocus`.
    Example:
        >>> loc = root_locus_map(1.0, delay_steps=5, drag_per_s=0.5)
        >>> loc.poles.shape[1], round(float(abs(loc.critical_poles).max()), 6)
        (6, 1.0)
    """
    params = dict(mass_kg=mass_kg, ts_s=ts_s, delay_steps=delay_steps, drag_per_s=drag_per_s,
                  mode=mode, tau_s=tau_s)
    k_cr = critical_gain(scale, **params)
    if gains is None:
        gains = np.union1d(np.linspace(0.0, 1.5 * k_cr, 401), [k_cr])
    gains = np.atleast_1d(np.asarray(gains, float))
    poles = np.stack([closed_loop_poles(k, scale, **params) for k in gains])
    return RootLocus(gains, poles, k_cr, closed_loop_poles(0.0, scale, **params),
                     closed_loop_poles(k_cr, scale, **params), dict(scale=scale, **params))


def root_locus_plot(locus: RootLocus | None = None, *, ax=None, scale: float = 1.0, **kwargs):
    """Plot a root locus like paper Fig. 3: unit circle, branches coloured by gain,
    open-loop poles (×), critical poles (●) and ``K_cr`` in the title.

    Args:
        locus: a :class:`RootLocus`; if ``None`` one is computed from ``scale`` and
            ``kwargs`` (the keyword arguments of :func:`root_locus_map`).
        ax: matplotlib Axes to draw into (a new figure if ``None``).
    Returns: ``(fig, ax)``.
    Example:
        >>> import matplotlib; matplotlib.use("Agg")
        >>> fig, ax = root_locus_plot(scale=1.0, delay_steps=5, drag_per_s=0.5)
    """
    import matplotlib.pyplot as plt  # lazy: never at module import

    if locus is None:
        locus = root_locus_map(scale, **kwargs)
    if ax is None:
        fig, ax = plt.subplots(figsize=(5.5, 5))
    else:
        fig = ax.figure
    t = np.linspace(0, 2 * np.pi, 400)
    ax.plot(np.cos(t), np.sin(t), "k--", lw=0.8, label="unit circle")
    g = np.repeat(locus.gains[:, None], locus.poles.shape[1], axis=1)
    sc = ax.scatter(locus.poles.real.ravel(), locus.poles.imag.ravel(), c=g.ravel(), s=4,
                    cmap="viridis")
    fig.colorbar(sc, ax=ax, label="gain K")
    ax.plot(locus.open_loop_poles.real, locus.open_loop_poles.imag, "kx", ms=8,
            label="open-loop poles")
    cp = locus.critical_poles[np.abs(np.abs(locus.critical_poles) - 1) < 1e-6]
    ax.plot(cp.real, cp.imag, "ro", mfc="none", ms=9, label="poles at $K_{cr}$")
    p = locus.params
    ax.set_title(f"{p['mode']} mode, N={p['delay_steps']}, λ={p['scale']:g}: "
                 f"$K_{{cr}}$={locus.k_cr:.4g}")
    ax.set_xlabel("Re σ")
    ax.set_ylabel("Im σ")
    ax.set_aspect("equal")
    ax.legend(loc="lower left", fontsize=8)
    return fig, ax
