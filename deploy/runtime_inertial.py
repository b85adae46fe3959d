"""The inertial scale estimator in flight: the study's scale Kalman filter on VO vs accelerometer (issue 18).

``fly.py --estimator inertial`` flies this instead of the stability law; it has the interface
:class:`deploy.flight.Flight` uses of an estimator (``reset``, ``step``, ``state``, ``in_rtf``, ``estimated``,
``scale``, ...) plus :meth:`InertialEstimator.observe` (the vehicle state, the VO sample and the accelerometer
samples of each tick) and :meth:`InertialEstimator.summary_fields`. The filter is
:func:`diffscale.scale_estimators.kf_update` under ``xp = numpy``: the very code the study evaluates
(``sweeps/compare_estimators.py``, row ``inertial_kf``), not a re-write.

**The excitation is explicit.** At hover the scale is unobservable (the study: 0 of 128 episodes converge,
and the stability law's own oscillation is no better than hover), so after the take-over the estimator

1. ``noise`` (``noise_s``, default 3 s): holds and measures the VO's height noise in its own units, which the
   filter's ``R`` needs: the larger of the frame-to-frame value (``1.4826 MAD(Δ²z) / √6``) and the RMS second
   difference at the filter's window ``T`` over the hover (:func:`vo_noise_at_window`; the SITL's VO error
   wanders, so the frame-to-frame value alone made the filter claim 0.5 % after 3 windows and miss by 1.6 %);
2. ``excite``: commands a vertical thrust sinusoid of ``accel_mps2`` (default 1 m/s², at most
   ``accel_max_mps2`` and half the thrust clamp; ramped in over ``ramp_s``) at ``freq_hz`` (0.7 Hz) on top of a
   gentle VO hold (``u = −k_v v_z − k_p (z − z_0) + m A sin 2πft`` in N, the gains of the identification
   manoeuvre, stable over λ 0.3–5). Metric without the scale: thrust / mass is. About ±5 cm at 1 m/s²;
3. ``done``: when the filter reports convergence (:func:`diffscale.scale_estimators.kf_converged`: its relative
   std of λ̂ below ``tol`` **and** the excitation requirement ``Σx² − 6nσ_v² ≥ R/(tol λ̂)²`` met) after at least
   ``min_windows`` windows (10, as the altimeter ML's ``MIN_INTERVALS``: the std is asymptotic), the law's RTF flies on λ̂ (:class:`deploy.runtime.Estimator`
   with its state set to the RTF phase: the same RTF code as the stability method's);
4. ``failed``: no convergence within ``timeout_s`` (**"not enough excitation"**, with the excitation seen and
   required), or the accelerometer silent for ``imu_timeout_s``, or a non-finite filter: the excitation stops,
   the hold goes on, and the flight lands (Flight's ``estimate_failed`` path). It never guesses a scale.

**Time alignment.** Accelerometer samples come once per control tick, stamped at the tick's end (SITL:
HIGHRES_IMU ``time_usec`` = sim time); VO samples at the camera's rate, stamped at capture (the latency
removed). Each accelerometer tick is fed to the filter once two VO frames after its stamp have arrived, with
the VO height interpolated by the cubic through the two frames around it and their neighbours (invalid across
a tracking loss, a frame gap over ``max_frame_gap_s`` or a new map). The filter thus runs one camera latency
plus at most two frames behind; a VO map change (a new scale) restarts it. Missing accelerometer ticks enter as invalid ticks.

Every tick is in the flight log: ``d`` = the filter's relative std of λ̂, ``k`` = the excitation thrust (N),
``scale`` = the filter's λ̂ (errors-in-variables corrected), and the events name each phase change.
"""
from __future__ import annotations

import logging
import math
from collections import deque
from dataclasses import asdict, dataclass

import numpy as np

from diffscale import law as L
from diffscale import scale_estimators as se

from deploy.runtime import Estimator, RuntimeCommand, vo_sample
from deploy.vehicles.imu import world_vertical_accel

log = logging.getLogger(__name__)
ESTIMATORS = ("stability", "inertial")


@dataclass(frozen=True)
class InertialConfig:
    """Excitation, filter and safety settings (SI units). ``accel_density`` / ``bias_walk`` are the IMU's
    datasheet values the filter assumes (default: the SITL's consumer-MEMS accelerometer)."""
    accel_mps2: float = 1.0
    freq_hz: float = 0.7
    accel_max_mps2: float = 2.0
    ramp_s: float = 1.0
    noise_s: float = 3.0
    min_noise_frames: int = 15
    min_windows: int = 10
    timeout_s: float = 45.0
    half_window_s: float = 0.25
    tol: float = 0.05
    accel_density: float = 2e-3
    bias_walk: float = 1e-4
    scale0: float = 1.0
    scale0_sigma: float = 10.0
    kv: float = 0.3
    kp: float = 0.6
    xy_kp: float = 0.2
    xy_kd: float = 0.4
    a_xy_max: float = 1.0
    imu_timeout_s: float = 0.2
    max_frame_gap_s: float = 0.12
    vo_sigma_floor: float = 1e-6

    def __post_init__(self):
        for k, v in asdict(self).items():
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"inertial {k} = {v!r}: expected a finite number >= 0")
        if not 0 < self.accel_mps2 <= self.accel_max_mps2:
            raise ValueError(f"inertial accel_mps2 = {self.accel_mps2!r}: expected 0 < it <= accel_max_mps2 "
                             f"({self.accel_max_mps2})")
        if not 0.1 <= self.freq_hz <= 5.0:
            raise ValueError(f"inertial freq_hz = {self.freq_hz!r}: expected 0.1..5 Hz")


def vo_noise_at_window(t, z, half_window_s: float) -> float:
    """The VO height "noise" at the filter's own time scale: ``sqrt(mean (Δ²_T z)² / 6)`` over second differences
    ``z(t) − 2 z(t+T) + z(t+2T)`` of the hover (heights interpolated between frames). A VO's error is not white
    frame to frame (it is tracked, so it wanders), and the hover's own small motion counts as noise here too:
    both make this larger than the frame-to-frame value, i.e. the filter's ``R`` conservative."""
    t, z = np.asarray(t, float), np.asarray(z, float)
    T = float(half_window_s)
    if len(t) < 3 or t[-1] - t[0] < 2 * T:
        return float("nan")
    t0 = t[t <= t[-1] - 2 * T]
    d2 = np.interp(t0, t, z) - 2.0 * np.interp(t0 + T, t, z) + np.interp(t0 + 2 * T, t, z)
    return float(np.sqrt(np.mean(d2 * d2) / 6.0))


def vo_noise_from_frames(z) -> float:
    """The VO height noise per frame (VO units) from consecutive frames' heights: ``1.4826 MAD(Δ²z) / √6``
    (white noise ``σ`` gives ``var Δ²z = 6σ²``; the median makes the hover's slow motion and outliers harmless)."""
    z = np.asarray(z, float)
    if len(z) < 3:
        return float("nan")
    d2 = z[2:] - 2.0 * z[1:-1] + z[:-2]
    return float(1.4826 * np.median(np.abs(d2 - np.median(d2))) / math.sqrt(6.0))


class InertialEstimator:
    """The inertial estimator as a Flight controller. ``imu``: ``() -> [ImuSample]`` (the vehicle's
    ``imu_samples``), called once a tick from :meth:`observe`."""

    def __init__(self, art, imu, cfg: InertialConfig | None = None):
        self.art, self.imu, self.cfg = art, imu, cfg or InertialConfig()
        self.law = Estimator(art)              # the RTF after the estimate (and its clamps, static, state)
        self.static = self.law.static
        self.control = art.control
        self.dt_s = float(art.dt_s)
        self.mass_kg = float(art.vehicle["mass_kg"])
        self.scale_min = float(art.limits["scale_min"])
        self.scale_max = float(art.limits["scale_max"])
        c = self.cfg
        self.accel_amp = float(min(c.accel_mps2, c.accel_max_mps2, 0.5 * self.static.u_max / self.mass_kg
                                   if self.control == "thrust" else c.accel_max_mps2))
        self.a_max = float(min(c.a_xy_max, 9.81 * math.tan(art.limits["max_tilt_rad"])))
        self.finished = False
        self.k_cr = float("nan")
        self._clear()

    def _clear(self) -> None:
        self.phase_name = "idle"
        self.t0 = None
        self.t_now = 0.0
        self.t_excite = None
        self.t_est_s = float("nan")
        self.scale_est = float("nan")
        self.failure = None
        self.rel_sd_at_estimate = float("nan")
        self.vo_sigma = self.vo_sigma_frames = self.vo_sigma_window = float("nan")
        self.kst = None
        self.kf = None
        self.n_kf_ticks = 0
        self.n_kf_resets = 0
        self.n_imu = 0
        self.n_imu_invalid = 0
        self.n_imu_missing = 0
        self.imu_source = None
        self._imu_q: deque = deque()
        self._frames: deque = deque()
        self._noise_z: list = []
        self._noise_t: list = []
        self._last_imu_t = None
        self._last_imu_arrival = None
        self._map_id = None
        self._pos = np.zeros(3)
        self._vel = np.zeros(3)
        self._pos0 = np.zeros(3)

    # ------------------------------------------------------------------ the Flight interface
    def reset(self, pos0=None) -> None:
        self._clear()
        pos0 = np.zeros(3) if pos0 is None else np.asarray(pos0, float).reshape(3)
        self.law.reset(pos0)
        self._pos0, self._pos = pos0.copy(), pos0.copy()
        self.phase_name = "noise"
        self.imu()                               # samples from before the take-over: not this estimate's

    @property
    def state(self):
        return self.law.state

    @property
    def phase(self) -> int:
        return {"done": L.DONE, "failed": L.FAILED}.get(self.phase_name, L.RISING)

    @property
    def in_rtf(self) -> bool:
        return self.phase_name in ("done", "failed")

    @property
    def estimated(self) -> bool:
        return self.phase_name == "done"

    @property
    def vision_ok(self) -> bool:
        """Scaled VO may go to the autopilot's EKF (``--send-vision``) only with an estimate: never after a failure."""
        return self.phase_name == "done"

    @property
    def scale(self) -> float:
        """λ̂ after the estimate; while estimating, the filter's λ̂ once its relative std is below 30 %, else
        1 (VO units read as metres: the safety monitor's oscillation guard)."""
        if self.phase_name == "done":
            return self.law.scale
        lam, rel = self._kf_now()
        return lam if (math.isfinite(rel) and rel < 0.3 and self.scale_min <= lam <= self.scale_max) else 1.0

    def rtf_hold_vo(self):
        return self.law.rtf_hold_vo() if self.phase_name == "done" else self._pos0.copy()

    def set_rtf_offset(self, offset_m) -> None:
        if self.phase_name == "done":
            self.law.set_rtf_offset(offset_m)
        # failed: no metric scale, so no waypoint: the hold stays where it is until the landing

    # ------------------------------------------------------------------ sensors
    def observe(self, st, sample, new_frame: bool) -> list:
        """This tick's vehicle state, VO sample and accelerometer samples; runs the filter on what is
        aligned. Returns ``[(event_name, detail)]`` for the flight log."""
        events = []
        if self.t0 is None:
            self.t0 = float(st.t_s)
        self.t_now = float(st.t_s) - self.t0
        for s in self.imu():
            self.n_imu += 1
            self.imu_source = s.source
            self._last_imu_arrival = float(st.t_s)
            R = s.R_wb if s.R_wb is not None else st.R_wb
            ok = bool(s.valid and R is not None)
            a = world_vertical_accel(s, R) if ok else 0.0
            ok = ok and math.isfinite(a)
            self.n_imu_invalid += 0 if ok else 1
            self._imu_q.append((float(s.t_s), a, ok))
        if new_frame and sample is not None:
            if self._map_id is not None and sample.map_id != self._map_id and self.kf is not None \
                    and self.phase_name == "excite":
                self.kf = se.kf_init(self.kst, float(sample.pos[2]))
                self.n_kf_resets += 1
                events.append(("inertial_restart", f"VO map {self._map_id} -> {sample.map_id}: a new scale, the "
                                                   "filter starts again"))
            self._map_id = sample.map_id
            self._frames.append((float(sample.t_s), float(sample.pos[2]), bool(sample.ok), sample.map_id))
            if self.phase_name == "noise" and sample.ok:
                self._noise_z.append(float(sample.pos[2]))
                self._noise_t.append(float(sample.t_s))
        while self._frames and self._frames[0][0] < st.t_s - 3.0 and len(self._frames) > 2:
            self._frames.popleft()
        if self.phase_name == "noise":
            events += self._noise_phase()
        if self.phase_name in ("excite",):
            self._run_filter()
            events += self._check_excite()
        else:
            self._drop_aligned()
        return events

    def _noise_phase(self) -> list:
        c = self.cfg
        if self.t_now >= c.timeout_s:
            return self._fail(f"not enough VO frames to measure the VO noise ({len(self._noise_z)} in "
                              f"{self.t_now:.1f} s)")
        if self.t_now < c.noise_s or len(self._noise_z) < c.min_noise_frames:
            return []
        sig_f = vo_noise_from_frames(self._noise_z)
        sig_w = vo_noise_at_window(self._noise_t, self._noise_z, c.half_window_s)
        self.vo_sigma_frames, self.vo_sigma_window = sig_f, sig_w
        self.vo_sigma = float(max([c.vo_sigma_floor] + [x for x in (sig_f, sig_w) if math.isfinite(x)]))
        self.kst = se.KFStatic(half_ticks=max(1, int(round(c.half_window_s / self.dt_s))), dt_s=self.dt_s,
                               accel_density=c.accel_density, vo_sigma=self.vo_sigma, scale0=c.scale0,
                               scale0_sigma=c.scale0_sigma, q_bias=c.bias_walk ** 2 + 1e-12, tol=c.tol)
        z0 = self._frames[-1][1] if self._frames else float(self._pos[2])
        self.kf = se.kf_init(self.kst, z0)
        self._imu_q = deque(x for x in self._imu_q if self._frames and x[0] >= self._frames[-1][0])
        self._last_imu_t = None
        self.t_excite = self.t_now
        self.phase_name = "excite"
        return [("inertial_excite", f"VO height noise {self.vo_sigma:.3g} VO units from {len(self._noise_z)} "
                                    f"frames (frame-to-frame {sig_f:.3g}, at T {sig_w:.3g}); vertical excitation {self.accel_amp:g} m/s² at {self.cfg.freq_hz:g} Hz "
                                    f"starts (the scale is unobservable at hover)")]

    def _vo_at(self, t: float):
        """VO height at ``t``: the cubic through the two frames around ``t`` and one on either side (O(h⁴):
        linear interpolation's chords cut the excitation's peaks, which biased λ̂ by +0.2..0.5 %, 1.5 σ), and
        whether that is valid (all four frames tracking, one map, no gap over ``max_frame_gap_s``)."""
        fr = self._frames
        for i in range(len(fr) - 3, 0, -1):        # pairs (i, i+1) with a neighbour on either side
            t0, t1 = fr[i][0], fr[i + 1][0]
            if t0 <= t + 1e-9 <= t1 + 1e-9:
                pts = [fr[j] for j in (i - 1, i, i + 1, i + 2) if 0 <= j < len(fr)]
                if len(pts) < 4:
                    return fr[i][1], False
                ts = [p[0] for p in pts]
                if not all(p[2] for p in pts) or len({p[3] for p in pts}) > 1 or \
                        max(b - a for a, b in zip(ts, ts[1:])) > self.cfg.max_frame_gap_s or min(
                        b - a for a, b in zip(ts, ts[1:])) <= 0:
                    return fr[i][1], False
                z = 0.0
                for j, (tj, zj, _, _) in enumerate(pts):            # Lagrange cubic through the four frames
                    w = 1.0
                    for k, (tk, _, _, _) in enumerate(pts):
                        if k != j:
                            w *= (t - tk) / (tj - tk)
                    z += w * zj
                return z, True
        return (fr[-1][1] if fr else 0.0), False

    def _drop_aligned(self) -> None:
        while self._imu_q and self._frames and self._imu_q[0][0] <= self._frames[-1][0]:
            self._imu_q.popleft()

    def _run_filter(self) -> None:
        if not self._frames:
            return
        if len(self._frames) < 2:
            return
        t_vo = self._frames[-2][0]                 # the cubic needs a frame beyond the pair around t
        while self._imu_q and self._imu_q[0][0] <= t_vo + 1e-9:
            t, a, ok = self._imu_q.popleft()
            if self._last_imu_t is not None:
                gap = int(round((t - self._last_imu_t) / self.dt_s)) - 1
                if gap < 0:                        # a repeated / out-of-order sample: not a new tick
                    continue
                for _ in range(min(gap, 1000)):    # missing accelerometer ticks: invalid ticks (windows skipped)
                    self.n_imu_missing += 1
                    self.kf = se.kf_update(self.kst, self.kf, self.kf.z_start, False, 0.0, False, self.t_now)
            self._last_imu_t = t
            z, vo_ok = self._vo_at(t)
            self.kf = se.kf_update(self.kst, self.kf, z, vo_ok, a, ok, self.t_now)
            self.n_kf_ticks += 1

    def _kf_now(self) -> tuple:
        if self.kf is None:
            return float("nan"), float("nan")
        lam = float(se.kf_scale(self.kst, self.kf))
        th = float(self.kf.theta[0])
        rel = math.sqrt(max(float(self.kf.P[0]), 0.0)) / abs(th) if th != 0 else float("inf")
        return lam, rel

    def excitation_vo2(self) -> tuple:
        """(Σx² beyond the VO noise, Σx² the filter requires at the current λ̂), VO units²."""
        if self.kf is None:
            return float("nan"), float("nan")
        got = float(self.kf.sxx - 6.0 * self.kst.vo_sigma ** 2 * self.kf.n)
        need = float(se.kf_required_excitation(self.kst, max(float(self.kf.theta[0]), 1e-9)))
        return got, need

    def _check_excite(self) -> list:
        kf = self.kf
        if not all(np.all(np.isfinite(np.asarray(x, float))) for x in (kf.theta, kf.P)):
            return self._fail("the filter's state is not finite")
        if int(kf.n) >= self.cfg.min_windows and bool(se.kf_converged(self.kst, kf)):
            lam = float(se.kf_scale(self.kst, kf))
            if not (math.isfinite(lam) and self.scale_min <= lam <= self.scale_max):
                return self._fail(f"the filter converged on λ̂ = {lam:.4g}, outside the artifact's "
                                  f"[{self.scale_min:g}, {self.scale_max:g}]")
            return self._done(lam)
        if self._last_imu_arrival is None or self.t0 + self.t_now - self._last_imu_arrival > self.cfg.imu_timeout_s:
            since = self.t_excite if self._last_imu_arrival is None else self._last_imu_arrival - self.t0
            if self.t_now - since > self.cfg.imu_timeout_s:
                return self._fail(f"no accelerometer sample for {self.t_now - since:.2f} s (IMU lost)", "imu_lost")
        if self.t_now >= self.cfg.timeout_s:
            got, need = self.excitation_vo2()
            lam, rel = self._kf_now()
            return self._fail(f"not enough excitation after {self.t_now:.1f} s: Σx² beyond the VO noise "
                              f"{got:.3g} VO units² of the {need:.3g} required, relative std {rel:.3g} "
                              f"(tol {self.cfg.tol:g}), λ̂ {lam:.4g}", "not_enough_excitation")
        return []

    def _done(self, lam: float) -> list:
        self.scale_est = lam
        self.t_est_s = self.t_now
        self.phase_name = "done"
        st = self.law.state
        z_hold = lam * float(self._pos[2])
        xy = np.asarray(self._pos[:2], float).copy()
        self.law.state = st._replace(phase=np.asarray(L.DONE), scale_est=np.asarray(lam), t_est_s=np.asarray(self.t_now),
                                     z_hold=np.asarray(z_hold), xy_ref=xy)
        self.law._rtf_base = (xy.copy(), z_hold)
        _, rel = self._kf_now()
        self.rel_sd_at_estimate = rel
        got, need = self.excitation_vo2()
        log.info("inertial estimate: λ̂ %.4g m/VO, relative std %.3g, %.2f s after the take-over", lam, rel, self.t_now)
        return [("inertial_estimate", f"λ̂ {lam:.5g} m/VO, relative std {rel:.3g} (tol {self.cfg.tol:g}), "
                                      f"{int(self.kf.n)} windows, Σx² {got:.3g} of {need:.3g} VO units² required, "
                                      f"{self.t_now:.2f} s after the take-over; excitation stops, RTF on λ̂")]

    def _fail(self, why: str, name: str = "inertial_failed") -> list:
        self.failure = why
        self.phase_name = "failed"
        log.warning("inertial estimator: %s -> hold and land", why)
        return [(name, why + ": the excitation stops, hold, land")]

    # ------------------------------------------------------------------ one tick
    def step(self, pos, vel, valid: bool = True) -> RuntimeCommand:
        if self.law.state is None:
            raise RuntimeError("InertialEstimator.step() before reset()")
        pos, vel, ok = vo_sample(pos, vel, valid)
        if ok:
            self._pos, self._vel = pos, vel
        lam, rel = self._kf_now()
        if self.phase_name == "done":
            cmd = self.law.step(pos, vel, valid)
            return RuntimeCommand(u_z=cmd.u_z, a_xy=cmd.a_xy, d=rel, k=0.0, phase=L.DONE, scale=cmd.scale,
                                  clamped=cmd.clamped)
        exc = 0.0
        if self.phase_name == "excite" and ok:
            te = self.t_now - self.t_excite
            w = 2.0 * math.pi * self.cfg.freq_hz
            ramp = min(1.0, te / self.cfg.ramp_s) if self.cfg.ramp_s > 0 else 1.0
            exc = ramp * self.accel_amp * math.sin(w * te)
            exc = exc * self.mass_kg if self.control == "thrust" else exc / w
        ez = self._pos[2] - self._pos0[2]
        if self.control == "thrust":
            u = -self.cfg.kv * self._vel[2] - self.cfg.kp * ez + exc
        else:
            u = -self.cfg.kp * ez + exc
        clamped = ()
        if not math.isfinite(u):
            u, clamped = 0.0, ("u_z_nan",)
        if abs(u) > self.static.u_max:
            u, clamped = math.copysign(self.static.u_max, u), clamped + ("u_z",)
        a = self.cfg.xy_kp * (self._pos0[:2] - self._pos[:2]) - self.cfg.xy_kd * self._vel[:2]
        a = np.clip(np.nan_to_num(a), -self.a_max, self.a_max)
        self.law.state = self.law.state._replace(t_s=np.asarray(self.t_now))
        return RuntimeCommand(u_z=float(u), a_xy=a, d=rel, k=float(exc), phase=self.phase, scale=lam,
                              clamped=clamped)

    # ------------------------------------------------------------------ summary
    def summary_fields(self) -> dict:
        lam, rel = self._kf_now()
        got, need = self.excitation_vo2()
        kf = self.kf
        return dict(estimator="inertial", k_up=None, k_down=None, k_cr=None, n_adapt=None,
                    phase=self.phase_name, estimated=self.estimated,
                    scale_est=self.scale_est if self.estimated else None,
                    t_est_s=self.t_est_s if self.estimated else None,
                    inertial=dict(config=asdict(self.cfg), accel_amp_mps2=self.accel_amp, vo_sigma=self.vo_sigma,
                                  vo_sigma_frames=self.vo_sigma_frames, vo_sigma_window=self.vo_sigma_window,
                                  failure=self.failure, kf_scale_final=lam, kf_rel_sd_final=rel,
                                  kf_rel_sd_at_estimate=self.rel_sd_at_estimate if self.estimated else None, bias_mps2=None if kf is None else float(kf.theta[1]),
                                  windows=None if kf is None else int(kf.n), kf_ticks=self.n_kf_ticks,
                                  kf_restarts=self.n_kf_resets, excitation_vo2=got, required_excitation_vo2=need,
                                  t_excite_s=self.t_excite, imu_source=self.imu_source, imu_samples=self.n_imu,
                                  imu_invalid=self.n_imu_invalid, imu_missing_ticks=self.n_imu_missing))
