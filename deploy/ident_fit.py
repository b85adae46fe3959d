"""Vehicle identification from flight logs: pure numpy estimation functions (used by ``deploy.identify``).

Nothing here reads a file or ground truth; every function takes arrays from one flight's log and returns
numbers (tested on synthetic flights with known latency, lag, scale and noise in
``tests/deploy/test_deploy_identify.py``).

**Response model** (:func:`simulate`): the study's own vertical vehicle step as MuJoCo integrates it
(``integrator="Euler"`` at ``sim_dt_s``: the force uses the activation at the start of the step, the
``filter`` activation ``act += h (u − act)/τ``, then ``v += h a``, ``z += h v``): thrust mode ``m z'' = f``
through the motor lag ``τ``; velocity mode the autopilot's loop ``τ_v z'' = u − z'`` through the motor lag.
The latency found is therefore what the study's vehicle model lacks. ``u[k]`` is the command sent at tick
``k`` (held over the tick).

**Measurement model**: the VO position of the frame held at tick ``k`` is

.. math:: y_k = g(t_k) z(t^{ref}_k - L) + q z_{u^2}(t^{ref}_k - L) + p_3(t^{ref}_k) + n_k

with ``t_ref`` the frame's arrival tick corrected by its capture stamp's jitter (:func:`frame_ref_times`:
the stamps' own offset never enters, so ``L`` stays a response estimate), ``g(t)`` a slowly varying gain
(Legendre series in time; the chirp maps time to frequency, so it absorbs the VO's amplitude response and
leaves the *phase* to ``L`` and ``τ``), ``z_{u²}`` the response to ``u²`` (a thrust curve quadratic in the
command acts before the motor lag: ignoring it biases the phase), ``p_3`` a cubic of slow terms (initial
state, hover-thrust offset, battery drift). :func:`fit_response` band-passes model and VO identically
(zero-phase Butterworth) and minimizes the residual over a coarse then a fine grid of ``(τ, L)`` with the
linear coefficients solved in closed form per grid point, jointly over flights (each its own ``g``, ``q``:
each VO map has its own scale). Estimates and 1-sigma come from the profile likelihood of each parameter,
the residual variance counted over the frames' integrated autocorrelation time. Fitting in *position*
keeps the VO's constant-velocity Kalman filter (``vo/velocity.py``) and its lag out of the latency.

**Scale**: ``g = s/λ`` with ``s`` the thrust slope at hover; for a curve quadratic through zero flown
by a mixer linear through zero and hover (PX4 ``THR_MDL_FAC``-like) the slope follows from the fitted
curvature ``q/g`` (:func:`thrust_slope_from_curvature`), giving the metric scale λ̂ = s/g.

**Noise** (:func:`noise_from_fit`): metric (× λ̂) position residual, its robust σ; the VO velocity against
the VO's own filter run on the model, what that filter makes of white σ_p and any extra; the one-sided
tail of the study's model ``v_meas = v + N(0, σ²) + sign(v)·Exp(μ)``; dropouts.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

G = 9.81


#: high-pass (Hz) of the model response before it is delayed and gain-modulated (below the fit band)
PRE_HP_HZ = 0.1
#: low edge (Hz) of the fit band: below the chirp's 1 Hz, where unmodelled slow forces (gusts, drift) live
BAND_LO_HZ = 0.8


class IdentError(ValueError):
    """The data cannot support an estimate (the message names the value and what was expected)."""


# --------------------------------------------------------------------------- excitation

@dataclass(frozen=True)
class Excitation:
    """The known vertical excitation: a logarithmic chirp from ``f0_hz`` to ``f1_hz`` over ``duration_s``.

    Amplitude ``amp_hi * (f / f1_hz) ** amp_exponent`` (the position response falls as 1/f²; a rising
    amplitude keeps the high frequencies, which separate latency from motor lag, above the noise),
    with ``taper_s`` cosine ramps at both ends. Units: N of thrust offset (thrust mode) or m/s
    (velocity mode). ``settle_s`` of plain damping before, ``hover_s`` of plain hover after.
    """
    f0_hz: float = 1.0
    f1_hz: float = 10.0
    duration_s: float = 16.0
    amp_hi: float = 0.35
    amp_exponent: float = 1.0
    taper_s: float = 0.5
    settle_s: float = 1.0
    hover_s: float = 5.0

    def __post_init__(self):
        if not (0 < self.f0_hz < self.f1_hz):
            raise IdentError(f"excitation f0_hz = {self.f0_hz!r}, f1_hz = {self.f1_hz!r}: expected 0 < f0 < f1")
        for k in ("duration_s", "amp_hi"):
            if not getattr(self, k) > 0:
                raise IdentError(f"excitation {k} = {getattr(self, k)!r}: expected > 0")
        for k in ("taper_s", "settle_s", "hover_s", "amp_exponent"):
            if not getattr(self, k) >= 0:
                raise IdentError(f"excitation {k} = {getattr(self, k)!r}: expected >= 0")

    @property
    def total_s(self) -> float:
        return self.settle_s + self.duration_s + self.hover_s


def excitation_signal(t_s, spec: Excitation) -> np.ndarray:
    """The excitation at times ``t_s`` (s since the start of the manoeuvre; 0 outside the chirp)."""
    t = np.asarray(t_s, float) - spec.settle_s
    T = spec.duration_s
    inside = (t >= 0) & (t <= T)
    tc = np.clip(t, 0.0, T)
    r = math.log(spec.f1_hz / spec.f0_hz) / T
    phase = 2 * math.pi * spec.f0_hz * (np.exp(r * tc) - 1.0) / r
    f = spec.f0_hz * np.exp(r * tc)
    amp = spec.amp_hi * (f / spec.f1_hz) ** spec.amp_exponent
    if spec.taper_s > 0:
        w = np.clip(np.minimum(tc, T - tc) / spec.taper_s, 0.0, 1.0)
        amp = amp * 0.5 * (1 - np.cos(np.pi * w))
    return np.where(inside, amp * np.sin(phase), 0.0)


# --------------------------------------------------------------------------- camera rate

def camera_rate(t_s, new_frame, capture_t_s=None) -> dict:
    """Camera frame rate from the new-frame ticks (and the frames' capture stamps where logged).

    Returns ``rate_hz`` (from the capture stamps when given: median frame interval, robust to
    jitter; else from the arrival ticks: frames / time), ``rate_from_arrivals_hz``,
    ``interval_jitter_s`` (std of the capture intervals) and ``n_frames``.
    """
    t = np.asarray(t_s, float)
    nf = np.asarray(new_frame, bool)
    ta = t[nf]
    if ta.size < 3:
        raise IdentError(f"camera rate: {ta.size} new frames in the window (need at least 3)")
    arr_rate = (ta.size - 1) / (ta[-1] - ta[0])
    out = dict(rate_from_arrivals_hz=float(arr_rate), n_frames=int(ta.size), interval_jitter_s=None)
    rate = arr_rate
    if capture_t_s is not None:
        c = np.asarray(capture_t_s, float)[nf]
        c = c[np.isfinite(c)]
        if c.size >= 3:
            d = np.diff(c)
            med = float(np.median(d))
            if not med > 0:
                raise IdentError(f"camera rate: frame capture stamps not increasing (median interval {med!r} s)")
            k = np.maximum(np.round(d / med), 1.0)          # frames dropped before a poll span k intervals
            rate = float(k.sum() / (c[-1] - c[0]))
            out["interval_jitter_s"] = float(np.std(d / k))
            out["stamp_latency_s"] = None
    out["rate_hz"] = float(rate)
    return out


def frame_ref_times(fl) -> np.ndarray:
    """For each tick, the reference time (s from the window start) of the frame the VO sample holds:
    its arrival tick, corrected by the frame's capture stamp relative to the mean stamp age
    (``t_cap + mean(t_arr − t_cap)``) where stamps are logged. The latency is fitted relative to these
    times, so it stays a response estimate (the stamps' own offset never enters); the stamps only remove
    the frame-to-frame timing jitter (the wait for the next tick, camera jitter)."""
    t = np.asarray(fl.t_s, float)
    nf = np.asarray(fl.new_frame, bool)
    hold = frame_hold_index(nf)
    hold = np.where(hold < 0, int(np.argmax(nf)), hold)
    ref = t.copy()
    cap = np.asarray(fl.frame_t_s, float)
    good = nf & np.isfinite(cap)
    if good.sum() >= 3:
        age = t[good] - cap[good]
        if np.all(age > -1e-6) and np.ptp(age) < 0.5:
            ref = np.where(good, cap + float(np.mean(age)), t)
    return (ref - t[0])[hold]


def tick_wait(fl, dt_s: float) -> float:
    """Mean wait from a frame's capture to the end of the tick interval it was captured in,
    ``mean(ceil(t_cap / T) T − t_cap)`` over the window's frames (capture stamps on the tick clock);
    ``T / 2`` when no stamps are logged."""
    nf = np.asarray(fl.new_frame, bool)
    cap = np.asarray(fl.frame_t_s, float)[nf]
    cap = cap[np.isfinite(cap)]
    if cap.size < 3 or np.allclose(cap, np.asarray(fl.t_s, float)[nf][:cap.size]):
        return 0.5 * dt_s if cap.size < 3 else 0.0
    k = np.ceil(cap / dt_s - 1e-6)
    return float(np.mean(k * dt_s - cap))


def frame_hold_index(new_frame) -> np.ndarray:
    """For each tick, the index of the newest frame's arrival tick at or before it (−1 before the first)."""
    nf = np.asarray(new_frame, bool)
    idx = np.where(nf, np.arange(nf.size), -1)
    return np.maximum.accumulate(idx)


# --------------------------------------------------------------------------- response model

def _substep_matrices(control: str, mass_kg: float, tau_s: float, h: float, motor_tau_s: float | None):
    """One physics step of the study's vehicle as MuJoCo integrates it (``integrator="Euler"``: the
    actuator force uses the activation at the start of the step, ``act += h (ctrl − act)/τ``, then
    ``v += h a``, ``z += h v`` with the new ``v``). State ``[act, v, z]`` (offsets from hover, act in
    m/s² of vertical acceleration); ``(Φ, Γ)`` with ``x+ = Φ x + Γ u``."""
    if control == "thrust":
        if not mass_kg > 0:
            raise IdentError(f"mass_kg = {mass_kg!r}: expected > 0")
        a = min(h / tau_s, 1.0) if tau_s > 0 else None      # a lag shorter than a step: one step (Euler-stable)
        if a is None:            # ideal motors: the force follows the command within the step
            Phi = np.array([[0, 0, 0], [0, 1, 0], [0, h, 1]], float)
            Gam = np.array([1 / mass_kg, h / mass_kg, h * h / mass_kg], float)
            return Phi, Gam
        Phi = np.array([[1 - a, 0, 0], [h, 1, 0], [h * h, h, 1]], float)
        Gam = np.array([a / mass_kg, 0, 0], float)
        return Phi, Gam
    if control == "velocity":
        # autopilot: demanded acceleration (u − v)/τ_v through the motor lag (m cancels)
        tv = tau_s if tau_s > 0 else h
        tm = motor_tau_s or 0.0
        a = min(h / tm, 1.0) if tm > 0 else 1.0
        if tm > 0:
            Phi = np.array([[1 - a, -a / tv, 0], [h, 1, 0], [h * h, h, 1]], float)
            Gam = np.array([a / tv, 0, 0], float)
        else:
            Phi = np.array([[0, -1 / tv, 0], [0, 1 - h / tv, 0], [0, h * (1 - h / tv), 1]], float)
            Gam = np.array([1 / tv, h / tv, h * h / tv], float)
        return Phi, Gam
    raise IdentError(f"control = {control!r}: expected 'thrust' or 'velocity'")


def simulate(u, dt_s: float, *, control: str, mass_kg: float, tau_s: float, sim_dt_s: float = 0.005,
             motor_tau_s: float | None = None) -> np.ndarray:
    """Vertical position (offset, m) at every physics step from rest: ``(n_ticks * n_sub + 1,)``;
    ``u[k]`` is held over tick ``k``; sample ``i`` is at ``t_0 + i * sim_dt_s``."""
    n_sub = int(round(dt_s / sim_dt_s))
    if n_sub < 1 or abs(n_sub * sim_dt_s - dt_s) > 1e-9:
        raise IdentError(f"sim_dt_s = {sim_dt_s!r}: the tick {dt_s} s must be a whole multiple of it")
    Phi, Gam = _substep_matrices(control, mass_kg, tau_s, sim_dt_s, motor_tau_s)
    # per tick: the states after j = 1..n_sub substeps from x_k and u_k
    Pj, Gj = [], []
    P, Gm = np.eye(3), np.zeros(3)
    for _ in range(n_sub):
        P, Gm = Phi @ P, Phi @ Gm + Gam
        Pj.append(P.copy())
        Gj.append(Gm.copy())
    Pj, Gj = np.array(Pj), np.array(Gj)
    u = np.asarray(u, float)
    z = np.empty(u.size * n_sub + 1)
    z[0] = 0.0
    x = np.zeros(3)
    for k in range(u.size):
        xs = Pj @ x + Gj * u[k]
        z[k * n_sub + 1:(k + 1) * n_sub + 1] = xs[:, 2]
        x = xs[-1]
    return z


def delayed(z_sub, dt_s: float, latency_s: float, n_ticks: int, *, sim_dt_s: float = 0.005,
            t_ref_s=None) -> np.ndarray:
    """The position at ``t_k − latency_s`` for ticks ``k = 0..n_ticks−1`` (linear between physics steps;
    before the start: the start); with ``t_ref_s`` (s from the window start, one per tick) at
    ``t_ref_s − latency_s`` instead (see :func:`frame_ref_times`)."""
    if latency_s < 0:
        raise IdentError(f"latency_s = {latency_s!r}: expected >= 0")
    n_sub = int(round(dt_s / sim_dt_s))
    if t_ref_s is not None:
        ts = (np.asarray(t_ref_s, float) - latency_s) / sim_dt_s
        return np.interp(ts, np.arange(z_sub.size, dtype=float), z_sub)
    ts = (np.arange(n_ticks) * n_sub - latency_s / sim_dt_s)
    return np.interp(ts, np.arange(z_sub.size, dtype=float), z_sub)


def velocity_of(z_sub, sim_dt_s: float = 0.005) -> np.ndarray:
    return np.gradient(z_sub, sim_dt_s)


# --------------------------------------------------------------------------- filtering

def _butter_sos(rate_hz: float, lo_hz: float | None, hi_hz: float | None, order: int = 2):
    from scipy.signal import butter
    nyq = 0.5 * rate_hz
    if lo_hz and hi_hz:
        return butter(order, [lo_hz / nyq, hi_hz / nyq], btype="bandpass", output="sos")
    if lo_hz:
        return butter(order, lo_hz / nyq, btype="highpass", output="sos")
    return butter(order, hi_hz / nyq, btype="lowpass", output="sos")


def zero_phase(x, sos, axis: int = -1) -> np.ndarray:
    """Forward-backward filter (applied identically to model and data, so its phase never matters)."""
    from scipy.signal import sosfiltfilt
    return sosfiltfilt(sos, np.asarray(x, float), axis=axis)


def _nuisance(t_s, order: int = 3) -> np.ndarray:
    t = np.asarray(t_s, float)
    s = (t - t.mean()) / max(np.ptp(t), 1e-9) * 2.0
    return np.stack([s ** i for i in range(order + 1)], axis=1)


# --------------------------------------------------------------------------- the fit

@dataclass
class FlightSeries:
    """One flight's identification window (ticks of the same VO map, tracking), VO units.

    ``t_s`` tick times, ``u`` the command sent each tick, ``y`` the VO vertical position logged each
    tick (held between frames), ``vz`` the VO vertical velocity, ``new_frame`` True on ticks where a
    new frame was processed, ``frame_t_s`` the time the VO was given with each frame (capture stamp
    or arrival), ``ok`` VO tracking. ``distance_m`` the scene distance (metadata).
    """
    t_s: np.ndarray
    u: np.ndarray
    y: np.ndarray
    vz: np.ndarray
    new_frame: np.ndarray
    frame_t_s: np.ndarray
    ok: np.ndarray
    distance_m: float = float("nan")
    name: str = ""

    def __post_init__(self):
        n = len(self.t_s)
        for k in ("u", "y", "vz", "new_frame", "frame_t_s", "ok"):
            if len(getattr(self, k)) != n:
                raise IdentError(f"flight {self.name!r}: {k} has {len(getattr(self, k))} samples, t_s has {n}")
        if n < 200:
            raise IdentError(f"flight {self.name!r}: {n} ticks in the identification window (need >= 200)")
        for k in ("t_s", "u"):
            if not np.all(np.isfinite(getattr(self, k))):
                raise IdentError(f"flight {self.name!r}: {k} has non-finite values")


@dataclass
class ResponseFit:
    """Result of :func:`fit_response`: the latency and lag with their 1-sigma, per-flight gains and surfaces."""
    latency_s: float
    latency_sigma_s: float
    tau_s: float
    tau_sigma_s: float
    gain: list                       # per flight: VO units per metre (= 1/λ)
    gain_sigma: list
    rmse: list                       # per flight: band-passed residual RMS, VO units
    sse_grid: np.ndarray             # (n_tau, n_latency) total normalized SSE
    tau_grid: np.ndarray
    latency_grid: np.ndarray
    on_edge: bool
    band_hz: tuple
    n_eff: float
    extra: dict = field(default_factory=dict)


def _fill_hold(y, name="") -> np.ndarray:
    """Non-finite samples (before the first frame, VO lost) hold the previous finite one (the first, at the start)."""
    y = np.asarray(y, float)
    good = np.isfinite(y)
    if not good.any():
        raise IdentError(f"flight {name!r}: no finite VO position in the window")
    idx = np.maximum.accumulate(np.where(good, np.arange(y.size), -1))
    idx = np.where(idx < 0, int(np.argmax(good)), idx)
    return y[idx]


def _gain_basis(t_s, n_terms: int) -> np.ndarray:
    """Legendre polynomials in the window's normalized time, ``(n_ticks, n_terms)`` (column 0 = 1)."""
    t = np.asarray(t_s, float)
    x = (t - t[0]) / max(np.ptp(t), 1e-9) * 2.0 - 1.0
    return np.polynomial.legendre.legvander(x, max(n_terms - 1, 0))


def _prep(fl: FlightSeries, rate_hz: float, band_hz: tuple, trim_s: float):
    sos = _butter_sos(rate_hz, *band_hz)
    hold = frame_hold_index(fl.new_frame)
    y = _fill_hold(fl.y, fl.name)
    hold = np.where(hold < 0, int(np.argmax(np.asarray(fl.new_frame, bool))), hold)
    t = np.asarray(fl.t_s, float)
    sel = np.asarray(fl.new_frame, bool) & np.asarray(fl.ok, bool) & (t >= t[0] + trim_s) & (t <= t[-1] - trim_s)
    if sel.sum() < 50:
        raise IdentError(f"flight {fl.name!r}: {int(sel.sum())} usable frames after trimming (need >= 50)")
    # slow terms (initial state, hover-thrust offset, battery drift) as polynomials of the frames' own times
    Nf = zero_phase(_nuisance(frame_ref_times(fl)), sos, axis=0)[sel]
    Q, _ = np.linalg.qr(Nf)
    yf = zero_phase(y, sos)[sel]
    yp = yf - Q @ (Q.T @ yf)
    return sos, hold, sel, Q, yp


def fit_response(flights: list, *, dt_s: float, control: str, mass_kg: float,
                 tau_grid_s=None, latency_grid_s=None, band_hz: tuple | None = None,
                 camera_rate_hz: float | None = None, trim_s: float = 1.0, sim_dt_s: float = 0.005,
                 motor_tau_s: float | None = None, gain_terms: int = 8, quadratic: bool = True,
                 gain_ref_window_s: tuple | None = None) -> ResponseFit:
    """Joint least-squares fit of latency ``L`` and lag ``τ`` over flights (each with its own gain ``g``).

    Args:
        flights: :class:`FlightSeries` (each its own VO map, so its own λ).
        dt_s: control tick; control: ``"thrust"`` | ``"velocity"``; mass_kg: vehicle mass (thrust mode).
        tau_grid_s, latency_grid_s: coarse search grids (defaults: τ 0–60 ms by 5 ms (thrust) or 0–0.4 s
            by 20 ms (velocity); L 0–250 ms by 5 ms); a grid of a quarter of their steps around the
            coarse minimum is searched next, and a quadratic fit of its 3×3 neighbourhood refines it.
        band_hz: ``(lo, hi)`` of the zero-phase band-pass (default :data:`BAND_LO_HZ` to min(12 Hz, 0.4·camera rate)).
        sim_dt_s, motor_tau_s: the study's physics step (the response model is its MuJoCo Euler step,
            so the latency found is what the study's vehicle model lacks); velocity mode: the motor
            lag inside the autopilot's loop (``τ`` is then the loop's).
        gain_terms: terms of the time-varying gain ``g(t)`` (Legendre series over the window). The
            chirp maps time to frequency, so ``g(t)`` absorbs a VO amplitude response that changes
            with frequency (measured in the SITL: +15–20 % at 5–10 Hz) and leaves the *phase* to the
            latency and the lag; 1 = one constant gain (amplitude and phase both fit the lag).
        quadratic: also fit the response to ``u²`` (a nonlinear thrust curve: its quadratic term acts
            before the motor lag, so the same dynamics carry it; ignoring it biases the phase).
        gain_ref_window_s: ``(t0, t1)`` (s from each window's start) where ``g`` is read as 1/λ (default:
            the whole window): the low-frequency part of the chirp, where the VO's amplitude is right.
    Returns:
        :class:`ResponseFit`; the 1-sigma values come from the curvature of the residual surface with
        the residual variance counted over the effective number of independent samples in the band.
    """
    if not flights:
        raise IdentError("fit_response: no flights")
    rate = 1.0 / dt_s
    model = dict(sim_dt_s=sim_dt_s, motor_tau_s=motor_tau_s)
    if tau_grid_s is None:
        tau_grid_s = np.arange(0.0, 0.0601, 0.005) if control == "thrust" else np.arange(0.0, 0.401, 0.02)
    if latency_grid_s is None:
        latency_grid_s = np.arange(0.0, 0.2501, 0.005)
    tau_grid_s = np.asarray(tau_grid_s, float)
    latency_grid_s = np.asarray(latency_grid_s, float)
    if camera_rate_hz is None:
        camera_rate_hz = min(camera_rate(f.t_s, f.new_frame)["rate_hz"] for f in flights)
    if band_hz is None:
        band_hz = (BAND_LO_HZ, float(min(12.0, 0.4 * camera_rate_hz, 0.45 * rate)))
    if not (0 < band_hz[0] < band_hz[1] < 0.5 * rate):
        raise IdentError(f"band_hz = {band_hz!r}: expected 0 < lo < hi < {0.5 * rate} Hz")
    preps = [_prep(f, rate, band_hz, trim_s) for f in flights]
    n_frames = np.array([p[2].sum() for p in preps], float)
    # coarse grid, then a fine grid (a quarter step) around its minimum
    sse_c, coef_c = _surface(flights, preps, dt_s, control, mass_kg, tau_grid_s, latency_grid_s, model, gain_terms,
                             quadratic)
    # independent samples: the frames over the residual's integrated autocorrelation time (the band-pass
    # and a VO error that is not white both correlate neighbouring frames)
    n_eff = np.array([n / _autocorr_time(_best_residual(fl, pr, sse_c[fi], coef_c[fi], dt_s, control, mass_kg,
                                                        tau_grid_s, latency_grid_s, model, gain_terms, quadratic))
                      for fi, (fl, pr, n) in enumerate(zip(flights, preps, n_frames))])
    s2 = sse_c.reshape(len(flights), -1).min(axis=1) / np.maximum(n_eff - 3, 1.0)
    total_c = (sse_c / s2[:, None, None]).sum(axis=0)
    ic, jc = np.unravel_index(np.argmin(total_c), total_c.shape)
    on_edge = bool(ic in (0, tau_grid_s.size - 1) and tau_grid_s.size > 1 and tau_grid_s[ic] > 0) or \
        bool(jc == latency_grid_s.size - 1)
    dtau = (tau_grid_s[1] - tau_grid_s[0]) if tau_grid_s.size > 1 else 0.0
    dlat = latency_grid_s[1] - latency_grid_s[0]
    ft = tau_grid_s[ic] + np.arange(-1.5, 1.51, 0.25) * dtau if dtau > 0 else tau_grid_s[ic:ic + 1]
    ft = np.unique(np.clip(ft, tau_grid_s[0], tau_grid_s[-1]))
    fl_ = np.unique(np.clip(latency_grid_s[jc] + np.arange(-1.5, 1.51, 0.25) * dlat, latency_grid_s[0],
                            latency_grid_s[-1]))
    sse, gains = _surface(flights, preps, dt_s, control, mass_kg, ft, fl_, model, gain_terms, quadratic)
    total = (sse / s2[:, None, None]).sum(axis=0)
    i, j = np.unravel_index(np.argmin(total), total.shape)
    tau_hat, lat_hat, cov = _refine(total, ft, fl_, i, j)
    # each flight's own estimate from its own surface on the same fine grid (the spread checks the joint sigma)
    per_flight = []
    for fi in range(len(flights)):
        Sf = sse[fi] / s2[fi]
        a, b = np.unravel_index(np.argmin(Sf), Sf.shape)
        tf, lf, cf = _refine(Sf, ft, fl_, a, b)
        per_flight.append(dict(latency_s=lf, latency_sigma_s=float(math.sqrt(cf[1, 1])), tau_s=tf,
                               tau_sigma_s=float(math.sqrt(cf[0, 0])),
                               on_fine_grid_edge=bool(b in (0, fl_.size - 1) or (ft.size > 1 and a in (0, ft.size - 1)))))
    # χ² surface: Δχ² = 1 is one sigma; the flight residuals are correlated over ~1/bw_frac frames,
    # which n_eff accounts for in s2
    g_hat, g_sig, rmse, curves, gts, quad, zmodel, zconst = [], [], [], [], [], [], [], []
    for fi, (fl, (sos, hold, sel, Q, yp)) in enumerate(zip(flights, preps)):
        u = np.asarray(fl.u, float)
        M = _gain_basis(fl.t_s, gain_terms)
        cols = _model_columns(u, frame_ref_times(fl), M[hold], dt_s, control, mass_kg, tau_hat, [lat_hat], model,
                              quadratic)[0]
        Zf = zero_phase(cols, sos, axis=1)[:, sel]
        Zp = (Zf - (Zf @ Q) @ Q.T).T                                    # (n_sel, n_cols)
        c, *_ = np.linalg.lstsq(Zp, yp, rcond=None)
        r = yp - Zp @ c
        g_t = M @ c[:gain_terms]                                         # g(t) at every tick
        t = np.asarray(fl.t_s, float)
        tr = t - t[0]
        ref = ((tr >= gain_ref_window_s[0]) & (tr <= gain_ref_window_s[1]) if gain_ref_window_s
               else np.ones(t.size, bool))
        if not ref.any():
            raise IdentError(f"gain_ref_window_s = {gain_ref_window_s!r}: no tick of flight {fl.name!r} inside")
        g = float(np.mean(g_t[ref]))
        s2_f = float(r @ r) / max(n_eff[fi] - 3 - Zp.shape[1], 1.0)
        cov_c = s2_f * np.linalg.inv(Zp.T @ Zp)
        w = np.zeros(Zp.shape[1])
        w[:gain_terms] = M[ref].mean(axis=0)
        g_hat.append(g)
        g_sig.append(float(math.sqrt(max(w @ cov_c @ w, 0.0))))
        rmse.append(float(np.sqrt(np.mean(r ** 2))))
        curves.append(dict(t_s=t[::10].tolist(), gain=(g_t[::10] / g).tolist()))
        gts.append(g_t)
        # the quadratic thrust term relative to the linear one: thrust = u + c2 u² (1/N or s/m)
        quad.append(dict(c2=float(c[-1] / g) if quadratic else 0.0,
                         c2_sigma=float(math.sqrt(max(cov_c[-1, -1], 0.0)) / abs(g)) if quadratic else 0.0))
        zmodel.append((cols.T @ c))                                      # unfiltered model, VO units, held
        # the same with one constant gain (the reference g): the VO's amplitude response then counts as VO error
        zconst.append(g * cols[0] * (1.0 / M[hold][:, 0]) + (c[-1] * cols[-1] if quadratic else 0.0))
    return ResponseFit(latency_s=float(lat_hat), latency_sigma_s=float(math.sqrt(max(cov[1, 1], 0.0))),
                       tau_s=float(tau_hat), tau_sigma_s=float(math.sqrt(max(cov[0, 0], 0.0))),
                       gain=g_hat, gain_sigma=g_sig, rmse=rmse, sse_grid=total_c, tau_grid=tau_grid_s,
                       latency_grid=latency_grid_s, on_edge=on_edge, band_hz=tuple(band_hz),
                       n_eff=float(n_eff.sum()),
                       extra=dict(per_flight_sse=sse_c, per_flight_s2=s2, grid_min=(int(ic), int(jc)), fine_sse=total,
                                  fine_tau_grid=ft, fine_latency_grid=fl_, model=model, gain_curves=curves, gain_t=gts,
                                  quadratic=quad, model_vo=zmodel, model_vo_const_gain=zconst,
                                  per_flight=per_flight,
                                  gain_terms=gain_terms))


def _model_columns(u, t_ref, M, dt_s, control, mass_kg, tau, lat_grid, model, quadratic):
    """Model columns for every latency: ``(n_L, n_cols, n_ticks)``, held like the VO: the response to
    ``u`` times each gain-basis column, then (``quadratic``) the response to ``u²`` (a thrust curve
    that is not linear in the command: exact for a quadratic curve, which acts before the motor lag)."""
    # the model's own slow drift (the unknown hover offset integrated twice) is not in the data: take it off
    # before the gain modulation (a drift times g(t) would leak through the band-pass)
    sos_pre = _butter_sos(1.0 / model["sim_dt_s"], PRE_HP_HZ, None)
    zs = zero_phase(simulate(u, dt_s, control=control, mass_kg=mass_kg, tau_s=tau, **model), sos_pre)
    Z = np.stack([delayed(zs, dt_s, L, u.size, sim_dt_s=model["sim_dt_s"], t_ref_s=t_ref) for L in lat_grid])
    cols = Z[:, None, :] * M.T[None]
    if quadratic:
        zq = zero_phase(simulate(u * u, dt_s, control=control, mass_kg=mass_kg, tau_s=tau, **model), sos_pre)
        Zq = np.stack([delayed(zq, dt_s, L, u.size, sim_dt_s=model["sim_dt_s"], t_ref_s=t_ref) for L in lat_grid])
        cols = np.concatenate([cols, Zq[:, None, :]], axis=1)
    return cols


def _autocorr_time(r, max_lag: int = 60) -> float:
    """Integrated autocorrelation time ``1 + 2 Σ ρ_k`` (initial positive sequence) of a residual, samples."""
    r = np.asarray(r, float) - np.mean(r)
    v = float(r @ r)
    if v <= 0:
        return 1.0
    tot = 1.0
    for k in range(1, min(max_lag, r.size // 4)):
        rho = float(r[:-k] @ r[k:]) / v
        if rho <= 0:
            break
        tot += 2 * rho
    return tot


def _best_residual(fl, prep, sse, coef, dt_s, control, mass_kg, tau_grid_s, latency_grid_s, model, gain_terms,
                   quadratic):
    """The band-passed residual of one flight at the minimum of its own surface."""
    sos, hold, sel, Q, yp = prep
    i, j = np.unravel_index(np.argmin(sse), sse.shape)
    M = _gain_basis(fl.t_s, gain_terms)[hold]
    cols = _model_columns(np.asarray(fl.u, float), frame_ref_times(fl), M, dt_s, control, mass_kg, tau_grid_s[i],
                          [latency_grid_s[j]], model, quadratic)[0]
    Zf = zero_phase(cols, sos, axis=1)[:, sel]
    Zp = Zf - (Zf @ Q) @ Q.T
    return yp - coef[i, j] @ Zp


def _surface(flights, preps, dt_s, control, mass_kg, tau_grid_s, latency_grid_s, model, gain_terms=1,
             quadratic=False):
    """Per-flight residual sums ``(n_flights, n_tau, n_latency)`` and the coefficients there
    ``(n_flights, n_tau, n_latency, n_cols)``: the model is ``g(t)·z(t − L) [+ q·z_{u²}(t − L)]`` with
    ``g(t)`` a Legendre series in time (one term: a constant gain)."""
    n_cols = gain_terms + int(quadratic)
    sse = np.zeros((len(flights), tau_grid_s.size, latency_grid_s.size))
    coefs = np.zeros(sse.shape + (n_cols,))
    for fi, (fl, (sos, hold, sel, Q, yp)) in enumerate(zip(flights, preps)):
        u = np.asarray(fl.u, float)
        M = _gain_basis(fl.t_s, gain_terms)[hold]                      # (n_ticks, p), held like the VO
        t_ref = frame_ref_times(fl)
        for ti, tau in enumerate(tau_grid_s):
            cols = _model_columns(u, t_ref, M, dt_s, control, mass_kg, tau, latency_grid_s, model, quadratic)
            Zf = zero_phase(cols.reshape(-1, cols.shape[2]), sos, axis=1)[:, sel]
            Zp = Zf - (Zf @ Q) @ Q.T
            Zp = Zp.reshape(cols.shape[0], n_cols, -1)
            Gm = np.einsum("lps,lqs->lpq", Zp, Zp)
            b = np.einsum("lps,s->lp", Zp, yp)
            c = np.linalg.solve(Gm + 1e-300 * np.eye(n_cols), b[..., None])[..., 0]
            coefs[fi, ti] = c
            sse[fi, ti] = yp @ yp - np.einsum("lp,lp->l", b, c)
    return sse, coefs


def _profile_min(xg, prof):
    """Minimum of a 1-D profile χ²(x) by a parabola through the points within Δχ² ≤ 4 (at least 3) and
    its 1-sigma (Δχ² = 1); a flat or one-sided profile gives the grid point and the grid's span."""
    i = int(np.argmin(prof))
    d = prof - prof[i]
    m = d <= 4.0
    if m.sum() < 3:
        m = np.zeros(xg.size, bool)
        m[max(i - 1, 0):i + 2] = True
    if m.sum() < 3:
        return float(xg[i]), float(np.ptp(xg))
    x0 = xg[i]
    c = np.polyfit(xg[m] - x0, d[m], 2)
    if not c[0] > 0:
        return float(xg[i]), float(np.ptp(xg))
    xm = x0 - c[1] / (2 * c[0])
    if not (xg[0] <= xm <= xg[-1]):
        xm = x0
    return float(xm), float(1.0 / math.sqrt(c[0]))


def _refine(S, xg, yg, i, j):
    """Estimate and 1-sigma of each parameter of a χ²-like surface ``S[x, y]`` from its profiles
    (``min_x S`` for ``y`` and ``min_y S`` for ``x``: the other parameter re-optimized, so the long
    valley where latency and lag trade off counts in both uncertainties). Returns ``(x, y, cov)`` with
    the variances on the diagonal."""
    if S.shape[0] == 1:
        y0, sy = _profile_min(yg, S[0])
        return float(xg[0]), y0, np.diag([0.0, sy * sy])
    x0, sx = _profile_min(xg, S.min(axis=1))
    y0, sy = _profile_min(yg, S.min(axis=0))
    return x0, y0, np.diag([sx * sx, sy * sy])


# --------------------------------------------------------------------------- noise

def _kf_velocity(pos, t_s, accel_density: float, meas_sigma: float) -> np.ndarray:
    """The VO's own constant-velocity Kalman filter (``vo/velocity.py``) on one axis of positions."""
    from vo.velocity import ConstantVelocityFilter
    f = ConstantVelocityFilter(accel_density, meas_sigma)
    out = np.empty(len(pos))
    for k, (p, t) in enumerate(zip(pos, t_s)):
        out[k] = f.update(np.array([0.0, 0.0, p]), float(t))[2]
    return out


def kf_white_noise_gain(frame_t_s, accel_density: float, meas_sigma: float, n_rep: int = 4, seed: int = 0) -> float:
    """Std of the filter's velocity for unit white position noise at these frame times (steady state)."""
    rng = np.random.default_rng(seed)
    t = np.asarray(frame_t_s, float)
    vals = []
    for _ in range(n_rep):
        v = _kf_velocity(rng.normal(size=t.size), t, accel_density, meas_sigma)
        vals.append(v[min(30, t.size // 4):])
    return float(np.std(np.concatenate(vals)))


def robust_sigma(x) -> float:
    """1.4826 × median absolute deviation (the Gaussian σ, insensitive to the tail)."""
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    return float(1.4826 * np.median(np.abs(x - np.median(x)))) if x.size else float("nan")


@dataclass
class NoiseEstimate:
    """Metric VO noise of one flight (see :func:`noise_from_fit`)."""
    distance_m: float
    scale: float                       # λ̂ = 1/g, m per VO unit
    position_sigma_m: float            # robust (MAD) σ of the position residual
    position_std_m: float              # plain std (includes the tail)
    position_sigma_hover_m: float      # the plain-hover part only
    velocity_std_mps: float            # residual of the VO velocity against the filtered model
    velocity_from_position_mps: float  # what the VO filter makes of white σ_p
    velocity_extra_sigma_mps: float    # beyond that (0 if none)
    position_sigma_velocity_equiv_m: float   # the white σ_p whose filtered velocity noise is the VO's
    velocity_std_hover_mps: float      # the plain-hover part only
    overestimation_mps: float          # one-sided tail mean μ (0 unless significant)
    overestimation_raw_mps: float
    overestimation_se_mps: float
    dropout_rate_per_s: float
    dropout_duration_s: float
    n_frames: int
    residual_pos_m: np.ndarray = field(repr=False, default=None)
    residual_vel_signed_mps: np.ndarray = field(repr=False, default=None)
    t_frames_s: np.ndarray = field(repr=False, default=None)
    model_pos_vo: np.ndarray = field(repr=False, default=None)
    y_pos_vo: np.ndarray = field(repr=False, default=None)


def thrust_slope_from_curvature(c2_per_n: float, hover_thrust_n: float) -> float:
    """The thrust slope at hover ``s = dT/du`` implied by the fitted curvature ``c2`` (thrust ∝ u + c2 u²)
    for a thrust curve quadratic in the rotor command through zero, flown by a mixer that is linear
    through zero and the hover setting (PX4 ``THR_MDL_FAC`` / ArduPilot ``MOT_THST_EXPO``): with ``β`` the
    quadratic term's share of the hover thrust ``T_h``, ``T = T_h + (1 + β) u + β u² / T_h``, so
    ``c2 = β / (T_h (1 + β))`` and ``s = 1 + β``. ``c2 = 0`` (a linear curve): 1."""
    x = float(c2_per_n) * float(hover_thrust_n)
    if not (0.0 <= x < 0.9):
        raise IdentError(f"thrust curvature c2 = {c2_per_n!r} 1/N (c2·T_h = {x:.3g}): expected 0 <= c2·T_h < 0.9 "
                         "for a thrust curve quadratic through zero")
    beta = x / (1.0 - x)
    return 1.0 + beta


def noise_from_fit(fl: FlightSeries, fit: ResponseFit, index: int, *, dt_s: float, control: str, mass_kg: float,
                   accel_density: float, meas_sigma: float, hover_from_s: float | None = None,
                   hp_hz: float = BAND_LO_HZ, trim_s: float = 1.0, trim_start_s: float = 2.5, thrust_slope: float = 1.0,
                   chirp_window_s: tuple | None = None) -> NoiseEstimate:
    """Metric VO noise of flight ``index`` of ``fit`` from its residuals (× λ̂ = s/g, ``s`` = ``thrust_slope``).

    Inside ``chirp_window_s`` (s from the window start) the model has one constant gain (g at low
    frequency): the VO's amplitude response against frequency (the fitted ``g(t)``) is then part of the VO
    error there, as it is against ground truth; outside it (plain damping, hover) the fitted ``g(t)``.

    Position: residual of the VO position against the fitted model (less the least-squares part explained by slow
    terms and by the model's own first and second derivatives, i.e. a latency / lag error of the fit), high-passed at ``hp_hz`` only
    (default the fit band's low edge: slower VO wander and unmodelled slow forces such as gusts are not
    counted; white noise keeps ~all its power, the same filter on white noise gives the correction),
    its robust σ. Velocity: the VO velocity against the VO's own filter run on the model positions; the
    part a white σ_p would give through that filter is subtracted (in variance) from the symmetric
    part, the rest is ``velocity_extra_sigma_mps``. Tail: ``μ = mean(r_v·sign(v))`` (``v`` the model's
    metric velocity, noise-free; ticks with |v| > 0.1 σ), reported when above 2 standard errors.
    Dropouts: VO-lost events per second of the window and their mean length.
    """
    rate = 1.0 / dt_s
    g = fit.gain[index]
    if not g > 0:
        raise IdentError(f"flight {fl.name!r}: fitted gain {g!r} VO units/m is not positive (the VO moved "
                         "against the commanded thrust: wrong control mode or sign?)")
    lam = thrust_slope / g          # the VO gain g = s/λ: the thrust slope s at hover (1 = nominal curve)
    sos = _butter_sos(rate, hp_hz, None)
    hold = frame_hold_index(fl.new_frame)
    hold = np.where(hold < 0, int(np.argmax(np.asarray(fl.new_frame, bool))), hold)
    t = np.asarray(fl.t_s, float)
    u = np.asarray(fl.u, float)
    ok = np.asarray(fl.ok, bool)
    yh = _fill_hold(fl.y, fl.name)
    model = fit.extra["model"]
    zs = simulate(u, dt_s, control=control, mass_kg=mass_kg, tau_s=fit.tau_s, **model)
    t_ref = frame_ref_times(fl)
    v = delayed(velocity_of(zs, model["sim_dt_s"]), dt_s, fit.latency_s, u.size, sim_dt_s=model["sim_dt_s"],
                t_ref_s=t_ref)                       # metric model velocity of the held frame
    # the first seconds carry the unknown initial state and the filters' edge transients
    sel = np.asarray(fl.new_frame, bool) & ok & (t >= t[0] + trim_start_s) & (t <= t[-1] - trim_s)
    N = _nuisance(frame_ref_times(fl))
    # nuisance coefficients from the high-passed data, applied unfiltered to rebuild the full model
    # the fitted model with one constant gain (g at low frequency) and the u² term, VO units, held: the VO's
    # amplitude response (the fitted g(t)) is part of its error, as it is against ground truth
    zmod = np.asarray(fit.extra["model_vo"][index], float).copy()
    if chirp_window_s is not None:
        # blend into the constant-gain model with 1-s raised-cosine edges: a step between the two models at the
        # window's edges would ring through the filters (the VO filter differentiates it)
        tr_ = np.asarray(fl.t_s, float) - fl.t_s[0]
        a, b = chirp_window_s
        w = np.clip(np.minimum(tr_ - a, b - tr_) / 1.0, 0.0, 1.0)
        w = 0.5 * (1.0 - np.cos(np.pi * w))
        zmod = zmod + w * (np.asarray(fit.extra["model_vo_const_gain"][index], float) - zmod)
    # nuisance regressors besides the slow terms N: the model's own first and second time derivatives (at the
    # frames, held), the first-order effect of a latency or lag off by a fraction of their uncertainty
    # (z(t + δ) ≈ z + δ ż, a lag error ≈ δτ z̈). Without them that timing error of the fit (20-30 µm against the
    # chirp's 0.1-0.2 mm at 3-10 Hz) is read as VO noise and the VO filter differentiates it: the velocity noise
    # read +28 % at 30 fps / 70 ms / 3 m against ground truth (+0.1 % with them)
    nfi = np.flatnonzero(np.asarray(fl.new_frame, bool))
    d1 = np.gradient(zmod[nfi], t_ref[nfi])
    D = np.zeros((t.size, 2))
    D[nfi, 0], D[nfi, 1] = d1, np.gradient(d1, t_ref[nfi])
    D = np.nan_to_num(D, nan=0.0, posinf=0.0, neginf=0.0)
    N = np.column_stack([N, D[hold]])
    yf = zero_phase(yh, sos)
    zf = zero_phase(zmod, sos)
    Nf = zero_phase(N, sos, axis=0)
    c = np.linalg.lstsq(Nf[sel], yf[sel] - zf[sel], rcond=None)[0]
    r_pos = (yf - zf - Nf @ c)[sel]
    # the same processing of unit white noise at these frames: the variance the high-pass keeps
    rng = np.random.default_rng(1)
    w = np.zeros(t.size)
    w_f = []
    for _ in range(4):
        w[:] = 0.0
        nf_idx = np.where(np.asarray(fl.new_frame, bool))[0]
        w[nf_idx] = rng.normal(size=nf_idx.size)
        ww = w[hold]
        wf = zero_phase(ww, sos)
        cw = np.linalg.lstsq(Nf[sel], wf[sel], rcond=None)[0]
        w_f.append((wf - Nf @ cw)[sel])
    keep = float(np.var(np.concatenate(w_f)))
    corr = 1.0 / math.sqrt(max(keep, 1e-6))
    sig_p = robust_sigma(r_pos) * corr * lam
    std_p = float(np.std(r_pos)) * corr * lam
    ts = t[sel]
    hov = ts >= hover_from_s if hover_from_s is not None else np.zeros(ts.size, bool)
    sig_hover = robust_sigma(r_pos[hov]) * corr * lam if hov.sum() >= 30 else float("nan")
    # velocity: the VO's filter on the full model positions, at the frames' times
    fi = np.where(np.asarray(fl.new_frame, bool) & ok)[0]
    model_full = zmod + N @ c                    # drift-free model (pre-high-passed) + the fitted slow terms
    ft = np.asarray(fl.frame_t_s, float)
    ft = np.where(np.isfinite(ft), ft, t)
    v_model = _kf_velocity(model_full[fi], ft[fi], accel_density, meas_sigma)
    vz = np.asarray(fl.vz, float)
    r_v_all = np.full(t.size, np.nan)
    r_v_all[fi] = vz[fi] - v_model
    # high-pass on the frame samples held on the tick grid (slow model mismatch), then at the frames
    rv_h = r_v_all.copy()
    bad = ~np.isfinite(rv_h)
    rv_h[bad] = 0.0
    rv_h = rv_h[hold]
    r_v = zero_phase(rv_h, sos)[sel] * lam
    k_white = kf_white_noise_gain(ft[fi], accel_density, meas_sigma)
    sig_v_pos = k_white * sig_p                       # metric: both scale with λ̂
    v_true = v[sel]                                   # metric model velocity
    std_v = float(np.std(r_v))
    moving = np.abs(v_true) > 0.1 * max(std_v, 1e-6)      # the model's sign of v is noise-free
    s_v = np.sign(v_true)
    if moving.sum() >= 30:
        prod = r_v[moving] * s_v[moving]
        mu_raw = float(np.mean(prod))
        n_eff_v = max(moving.sum() / _autocorr_time(prod), 5.0)       # the VO filter correlates neighbouring frames
        mu_se = float(np.std(prod) / math.sqrt(n_eff_v))
    else:
        mu_raw, mu_se = 0.0, float("inf")
    mu = mu_raw if (mu_raw > 2 * mu_se) else 0.0
    sym2 = std_v ** 2 - 2.0 * mu ** 2          # sign(v)·Exp(μ) adds E[e²] = 2 μ² (signs balanced: mean ~0)
    extra = math.sqrt(max(sym2 - sig_v_pos ** 2, 0.0))
    sig_p_equiv = math.sqrt(max(sym2, 0.0)) / max(k_white, 1e-12)
    std_v_hover = float(np.std(r_v[hov])) if hov.sum() >= 30 else float("nan")
    # dropouts: VO-lost runs inside the window
    first = int(np.argmax(ok)) if ok.any() else ok.size
    lost = ~ok
    lost[:first] = False                                   # before the first sample of the window: not a loss
    starts = np.flatnonzero(lost & ~np.r_[False, lost[:-1]])
    ends = np.flatnonzero(lost & ~np.r_[lost[1:], False])
    dur = (ends - starts + 1) * dt_s
    T = t[-1] - t[first] + dt_s
    return NoiseEstimate(
        distance_m=float(fl.distance_m), scale=float(lam), position_sigma_m=float(sig_p), position_std_m=std_p,
        position_sigma_hover_m=float(sig_hover), velocity_std_mps=std_v, velocity_from_position_mps=float(sig_v_pos),
        velocity_extra_sigma_mps=float(extra), position_sigma_velocity_equiv_m=float(sig_p_equiv),
        velocity_std_hover_mps=std_v_hover, overestimation_mps=float(mu), overestimation_raw_mps=mu_raw,
        overestimation_se_mps=mu_se, dropout_rate_per_s=float(starts.size / T),
        dropout_duration_s=float(dur.mean()) if dur.size else 0.0, n_frames=int(sel.sum()),
        residual_pos_m=r_pos * corr * lam, residual_vel_signed_mps=(r_v * s_v)[moving] if moving.any() else r_v[:0],
        t_frames_s=ts, model_pos_vo=(zf + Nf @ c)[sel], y_pos_vo=yf[sel])


def fit_noise_law(distance_m, sigma) -> dict:
    """``σ(d) = σ_2m (d / 2 m)^β`` by least squares in log-log (a single distance: β undetermined)."""
    d = np.asarray(distance_m, float)
    s = np.asarray(sigma, float)
    ok = np.isfinite(d) & np.isfinite(s) & (s > 0) & (d > 0)
    d, s = d[ok], s[ok]
    if d.size == 0:
        return dict(sigma_2m=float("nan"), exponent=float("nan"), exponent_se=float("nan"))
    if np.unique(d).size < 2:
        return dict(sigma_2m=float("nan"), exponent=float("nan"), exponent_se=float("nan"),
                    sigma_at_d=float(np.mean(s)), d=float(d[0]))
    A = np.stack([np.ones(d.size), np.log(d / 2.0)], axis=1)
    c, res, *_ = np.linalg.lstsq(A, np.log(s), rcond=None)
    r = np.log(s) - A @ c
    dof = max(d.size - 2, 1)
    cov = np.linalg.inv(A.T @ A) * float(r @ r) / dof
    return dict(sigma_2m=float(np.exp(c[0])), exponent=float(c[1]), exponent_se=float(math.sqrt(max(cov[1, 1], 0.0))))


def hover_offset(fl: FlightSeries, scale: float, *, dt_s: float, mass_kg: float, control: str,
                 thrust_slope: float = 1.0) -> dict:
    """Thrust the vehicle needed beyond the nominal hover setting, in command units (N): with the mean
    acceleration ``a = Δv / T`` over the window (VO velocity × λ̂), the thrust slope ``s`` and the u² term,
    ``b = mean(u) + (s − 1) mean(u²) / (s T_h) − m a / s`` (positive: the hover setting gives too little
    thrust, e.g. battery sag). Coarse: the loop's slow transient after the chirp enters through ``Δv``.
    Velocity mode: the mean VO velocity against the mean command. Nonzero: the hover setting (or the
    thrust curve) is not the nominal one."""
    u = np.asarray(fl.u, float)
    t = np.asarray(fl.t_s, float)
    vz = np.asarray(fl.vz, float) * scale
    T = t[-1] - t[0]
    n = max(int(0.5 / dt_s), 1)
    dv = float(np.nanmean(vz[-n:]) - np.nanmean(vz[:n]))
    if control == "thrust":
        th = mass_kg * G
        s = float(thrust_slope)
        b = float(np.mean(u + (s - 1.0) * u * u / (s * th)) - mass_kg * dv / (T * s))
        return dict(thrust_offset_n=b, thrust_offset_fraction_of_hover=b / th, mean_command=float(np.mean(u)),
                    mean_acceleration_mps2=dv / T)
    return dict(velocity_offset_mps=float(np.nanmean(vz) - np.mean(u)), mean_command=float(np.mean(u)))


# --------------------------------------------------------------------------- controller safety

def closed_loop_peak(kv: float, kp: float, scale: float, *, control: str, mass_kg: float, tau_s: float, dt_s: float,
                     latency_s: float, camera_rate_hz: float, accel_density: float = 10.0, meas_sigma: float = 0.002,
                     duration_s: float = 30.0, sim_dt_s: float = 0.005, motor_tau_s: float | None = None) -> float:
    """Linear simulation of the identification loop on VO units: thrust mode ``u = −kv·v̂ − kp·ẑ``,
    velocity mode ``u = −kp·ẑ`` (VO position ``z/λ`` captured at the camera rate, used ``latency_s``
    later, velocity from the VO's own filter), after a 1 cm initial offset. Returns ``max |z|`` over
    the last third relative to the 1 cm (< 1: decaying, i.e. stable; ``inf``: diverged)."""
    from vo.velocity import ConstantVelocityFilter
    Phi, Gam = _substep_matrices(control, mass_kg, tau_s, sim_dt_s, motor_tau_s)
    n_sub = int(round(dt_s / sim_dt_s))
    kf = ConstantVelocityFilter(accel_density, meas_sigma)
    n = int(duration_s / dt_s)
    x = np.array([0.0, 0.0, 0.01])
    zhist = [0.01]
    period = 1.0 / camera_rate_hz
    k_frame = 0
    p_hat = v_hat = 0.0
    zs = np.empty(n)
    for k in range(n):
        t = k * dt_s
        while k_frame * period + latency_s <= t + 1e-9:          # frames that reached the companion by now
            t_cap = k_frame * period
            i = int(round(t_cap / sim_dt_s))
            p_hat = zhist[min(i, len(zhist) - 1)] / scale
            v_hat = kf.update(np.array([0.0, 0.0, p_hat]), t_cap)[2]
            k_frame += 1
        uk = (-kv * v_hat - kp * p_hat) if control == "thrust" else -kp * p_hat
        for _ in range(n_sub):
            x = Phi @ x + Gam * uk
            zhist.append(x[2])
        zs[k] = x[2]
        if not np.isfinite(x).all() or abs(x[2]) > 100:
            return float("inf")
    return float(np.max(np.abs(zs[2 * n // 3:])) / 0.01)
