"""Vehicle identification: fly short manoeuvres with the real VO, write the study's vehicle profile.

Examples::

    # SITL: one flight per wall distance (the camera/realism flags are fly.py's)
    python -m deploy.identify --vehicle sim --sim-camera-fps 30 --sim-camera-latency-ms 50 --out runs/ident
    # a real vehicle (one flight per call at the wall distance the operator measured; flights accumulate in DIR)
    python -m deploy.identify --vehicle mavlink --connect /dev/ttyAMA0,921600 --camera 0 --calib cam.json \\
        --camera-fps 30 --camera-latency-ms 50 --distances 3.0 --out runs/ident_real
    # re-analyse identification logs (or fly.py logs) without flying
    python -m deploy.identify --from-logs runs/ident/flights/* --out runs/ident2

Each flight: take-off, VO initialization as ``deploy.flight.Flight`` does it (pilot sway), then OFFBOARD
with :class:`IdentController`: a weak vertical loop on the VO (``u = −k_v v_z − k_p (z − z_0)`` in VO
units, gains safe for any λ in [0.2, 10], checked by :func:`deploy.ident_fit.closed_loop_peak`), a
known logarithmic chirp in ``u_z`` (:class:`deploy.ident_fit.Excitation`), horizontal hold on the VO
position, a plain hover, then it asks the flight to land. From the logs alone (never from SITL
ground truth) :mod:`deploy.ident_fit` estimates the camera rate, the camera-to-command latency, the
motor lag (thrust mode) or velocity-loop lag (velocity mode), the VO noise against scene distance
and the hover thrust offset; ``DIR/vehicle_profile.toml`` is a scenario file for
``sweeps/tune_thresholds.py --scenarios`` and ``sweeps/monte_carlo.py --scenarios``, with the
evidence in ``DIR/report.html`` and every number in ``DIR/identification.json``.

Exit status: 0 written, 1 error (bad input, a flight that could not be analysed), 2 refused to arm.
"""
from __future__ import annotations

import argparse
import concurrent.futures as cf
import json
import logging
import math
import sys
from dataclasses import asdict
from pathlib import Path

import numpy as np

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from deploy import ident_fit as F      # noqa: E402
from deploy.runtime import RuntimeCommand, law_static      # noqa: E402

log = logging.getLogger("deploy.identify")
#: the eq. 29 step limit written into the profile's [law] table (see the profile's comment)
LAW_STEP_RATIO = 0.3
#: velocity mode's step limit: with step 2's fall back (VELOCITY_STEP2) k_down comes from the slow rise, not from the
#: x(1 + step) ladder, which only brackets K_cr, so its rungs can be coarser and the rise shorter. The 30/50 SITL
#: velocity profile's tuned law (sliding check) with only this changed (study, 512 episodes, seed 8101): step 0.3 /
#: 0.5 / 0.7: median |err| 3.45 / 3.38 / 3.36 %, p90 8.3 / 9.1 / 9.5 %, failures (time-outs, all at λ > 2.5) 4.7 / 0 /
#: 0 %, median t_est 21.4 / 18.4 / 16.7 s (docs/sitl/velocity_mode.md)
VELOCITY_STEP_RATIO = 0.5
#: the capped rise of the law over the envelope's K_cr range may take this share of the time the estimate
#: must come in (the rest: the detection window, the slow decrease of step 2, the stable window)
RISE_SHARE = 0.6
#: K_cr from k_down alone (LawConfig.k_up_weight): k_up sits on the capped rise's x1.3 ladder and one missed
#: detection puts it a whole rung higher; within one delay the study's k_down/λ deviates 1.8 % (median, p90
#: 3.3 %) against 3.8 % (p90 8.2 %) for the paper's midpoint (SITL profile, 1024 test episodes)
K_UP_WEIGHT = 0.0
#: step 2's stability test (LawConfig.stable_check): every tick on the last n_windows_stable sub-windows, not once per
#: such window, so k_down is found to one tick's decrease instead of e^(r · 1 s) (×1.37 for the 25 fps / 100 ms law's
#: 0.317/s): study test medians with the same tuned laws 6.6 -> 1.6 % (25/100), 3.3 -> 0.3 % (30/50), 3.8 -> 0.4 % (45/80)
#: (docs/sitl/heldout_cameras.md). Velocity mode too: with the fall back it also tests the slow rise's and the capped
#: rise's detection every tick (law.rolling_rise, no blind W samples after a window restart); the 30/50 SITL velocity
#: chain's study test 8.3 -> 3.3 % median (window: session 10's chain), held-out flights (docs/sitl/velocity_mode.md)
STABLE_CHECK = "sliding"
#: velocity mode's step 2 (LawConfig.step2): above a few cm of oscillation the vertical velocity loop saturates (the
#: rotor thrust clamp) and the oscillation outlives K_cr: with the paper's slow decrease from the detected gain k_down
#: ends at K_cr/2-K_cr/4 (docs/sitl/velocity_mode.md). The fall back to the last gain without detection ends the
#: oscillation while it is small, and the slow rise from there detects K_cr from below
VELOCITY_STEP2 = "fallback"
#: the slow rise's start value of decrease_rate_per_s (tuned): from the fall-back gain (up to x(1 + step) below K_cr)
#: to K_cr in ln(1.3)/0.15 = 1.7 s, so the estimate still comes within the time-out after the capped rise
VELOCITY_RISE_RATE_PER_S = 0.15
#: velocity mode's fall_boost: the settling at the fall-back gain leaves a large (saturated) oscillation faster than
#: the slow rise's rate, which sets the estimate (one decrease_rate_per_s serves both); SITL profile, 96 episodes at
#: the rate 0.15/s: median peak oscillation 0.24 -> 0.12 m, the error unchanged (5.5 / 5.7 %)
VELOCITY_FALL_BOOST = 3.0
#: velocity mode's step-2 stable test at this share of D_thr (LawConfig.stable_fraction): the settling at the fall-back
#: gain ends on a quiet loop, so the slow rise does not start from a residual oscillation up to D_thr (which made the
#: next detection come early: λ 0.5 flights read −14 / −11 %). The shipped law with only this changed, SITL, 30 fps /
#: 50 ms, realism on, 22 flights (seeds 5123 / 6247 and λ 0.5 of 7411): 1 / 0.5 / 0.3: median 1.7 / 1.5 / 2.2 %, max
#: 14.3 / 9.6 / 7.2 %, max t_est 26.1 / 26.5 / 26.5 s; the study sees no difference (512 episodes: median 2.4 / 2.3 /
#: 2.3 %, p90 5.7 / 5.7 / 5.5 %) (docs/sitl/velocity_mode.md)
VELOCITY_STABLE_FRACTION = 0.3
#: velocity profiles' [objective] amp_free_m (diffscale.tune.ObjectiveWeights): the tuning objective counts the peak
#: oscillation above this only. With the whole peak counted (0.005 per 5 cm) the chain at f = 0.3 shipped CMA-ES for its
#: 1 cm peaks (validation J 0.00863 against the gradient's 0.00900) at a study median of 4.3 % / p90 9.9 % against the
#: gradient's 2.3 % / 5.8 % (4.3 cm peaks): the amplitude term (+0.0033) outweighed the error term (−0.0030). A fifth
#: of the flight's 0.5 m oscillation limit (deploy.artifact LIMIT_SPECS osc_amp_limit_m)
VELOCITY_AMP_FREE_M = 0.1
#: the scale range the identification gains must be safe for (m per VO unit)
SAFE_SCALE = (0.2, 10.0)
# fly.py flags identify takes over as they are (the vehicle, camera and SITL ones)
_FLY_FLAGS = {"artifact", "vehicle", "connect", "autopilot", "lockstep", "vehicle_control", "vehicle_mass_kg",
              "rate_hz", "camera", "calib", "camera_fps", "camera_latency_ms", "seed", "verbose"}
_FLY_SKIP = {"sim_scene_distance_m"}       # identify flies --distances instead


def law_structure(scale_range, rate_hz: float, estimate_within_s: float, *, step_ratio: float | None = None,
                  window_samples: int | None = None, control: str = "thrust", velocity_tau_s: float = 0.0,
                  delay_steps_max: int = 0) -> dict:
    """The law's structural parameters for an envelope: ``[law]`` of the profile (the base of the tuning).

    From a start below the smallest ``K_cr`` the eq.-29 rise, capped at ``x(1 + step_ratio)`` per main window
    of ``n_windows`` sub-windows of ``W`` ticks, needs ``ceil(ln(λ_max/λ_min) / ln(1 + step_ratio))`` windows
    to reach the largest. ``n_windows`` is the longest main window (at most the default) for which that rise
    takes at most ``RISE_SHARE`` of ``estimate_within_s``, which becomes the law's ``timeout_s``: an estimate
    later than that is a failure in the study, as it is for the user.

    ``step_ratio`` defaults to :data:`LAW_STEP_RATIO` (thrust) or :data:`VELOCITY_STEP_RATIO` (velocity).
    Velocity mode also gets step 2's fall back (:data:`VELOCITY_STEP2`), the slow rise's rate and ``k0`` one capped
    step below the smallest ``K_cr`` (theory's ``α`` of the identified velocity loop at the largest delay, x the
    smallest scale): the rise above needs the start below the envelope, and from the default ``K0`` = 1 the capped
    rise reaches no ``K_cr`` of the envelope within the time-out.
    """
    from diffscale.config import LawConfig
    if step_ratio is None:
        step_ratio = VELOCITY_STEP_RATIO if control == "velocity" else LAW_STEP_RATIO
    lo, hi = (float(x) for x in scale_range)
    W = int(window_samples or LawConfig.window_samples)
    if not (0 < lo < hi):
        raise F.IdentError(f"--envelope-scale {lo:g},{hi:g}: expected 0 < min < max")
    if not (math.isfinite(estimate_within_s) and estimate_within_s > 0):
        raise F.IdentError(f"--estimate-within-s {estimate_within_s!r}: expected a positive number of seconds")
    rungs = math.ceil(math.log(hi / lo) / math.log1p(step_ratio))
    sub_s = W / float(rate_hz)
    # velocity mode: the main window is the x(1 + LAW_STEP_RATIO) ladder's, so the coarser ladder shortens the rise
    # (the time left goes to the settling and the slow rise, which the budget does not count); the window of its own
    # budget (4 sub-windows instead of 3 on the SITL profile) with the same tuned law: median |err| 3.4 -> 4.8 %, p90
    # 9.1 -> 17.1 % (study, 512 episodes)
    budget_rungs = math.ceil(math.log(hi / lo) / math.log1p(LAW_STEP_RATIO)) if control == "velocity" else rungs
    n = min(LawConfig.n_windows, math.floor(RISE_SHARE * estimate_within_s / (max(rungs, budget_rungs) * sub_s) + 1e-9))
    if n < 2:
        raise F.IdentError(f"an envelope of λ {lo:g}..{hi:g} ({rungs} capped x{1 + step_ratio:g} rises of >= 2 x "
                           f"{sub_s:g} s) cannot be estimated within {estimate_within_s:g} s: narrow --envelope-scale "
                           f"or raise --estimate-within-s")
    out = dict(max_step_ratio=float(step_ratio), n_windows=int(n), timeout_s=float(estimate_within_s),
               k_up_weight=K_UP_WEIGHT,
               rise_windows=int(rungs), rise_s=float(rungs * n * sub_s))
    out["stable_check"] = STABLE_CHECK     # velocity mode: the fall back's slow rise is then tested every tick too
    if control == "velocity":
        from diffscale.theory import alpha_prediction
        alpha = alpha_prediction(ts_s=1.0 / float(rate_hz), delay_steps=int(delay_steps_max), mode="velocity",
                                 tau_s=float(velocity_tau_s))
        out.update(step2=VELOCITY_STEP2, decrease_rate_per_s=VELOCITY_RISE_RATE_PER_S, fall_boost=VELOCITY_FALL_BOOST,
                   stable_fraction=VELOCITY_STABLE_FRACTION, amp_free_m=VELOCITY_AMP_FREE_M,
                   k0=float(f"{alpha * lo / (1.0 + step_ratio):.4g}"), alpha_theory=float(alpha))
    return out


# --------------------------------------------------------------------------- the controller

class IdentController:
    """The identification manoeuvre, with the interface ``deploy.flight.Flight`` uses of the estimator.

    Vertical (VO units; ``exc`` the chirp of ``spec``): thrust mode ``u = −k_v v_z − k_p (z − z_0) + exc``
    (N), velocity mode ``u = −k_p (z − z_0) + exc`` (m/s). Horizontal: ``a = xy_kp (xy_0 − xy) − xy_kd v_xy``
    (m/s² per VO unit, clipped at ``a_xy_max``). ``finished`` turns True after ``spec.total_s``: Flight then lands. ``scale``
    (used by the safety monitor's oscillation guard) is 1: VO units are taken as metres there.
    """

    def __init__(self, art, spec: F.Excitation, *, kv: float = 0.3, kp: float = 0.6, xy_kp: float = 0.2,
                 xy_kd: float = 0.4, a_xy_max: float = 1.0):
        self.art = art
        self.spec = spec
        self.control = art.control
        self.kv, self.kp, self.xy_kp, self.xy_kd = float(kv), float(kp), float(xy_kp), float(xy_kd)
        self.static = law_static(art)
        self.dt_s = art.dt_s
        # gentle: the VO's depth (x, towards the wall) is its noisiest axis, and at small λ the VO-unit gains are
        # large in metres (λ = 0.3 with 0.4/0.6 went unstable in x)
        self.a_max = float(min(a_xy_max, 9.81 * math.tan(art.limits["max_tilt_rad"])))
        self.state = None           # no law state: the log's law columns stay empty
        self.in_rtf = False
        self.estimated = False
        self.scale = 1.0
        self.t_est_s = float("nan")
        self.k_cr = float("nan")
        self.finished = False
        self.t_s = 0.0
        self._pos0 = np.zeros(3)
        self._pos = np.zeros(3)
        self._vel = np.zeros(3)

    def reset(self, pos0=None) -> None:
        self._pos0 = np.zeros(3) if pos0 is None else np.asarray(pos0, float).reshape(3).copy()
        self._pos, self._vel = self._pos0.copy(), np.zeros(3)
        self.t_s = 0.0
        self.finished = False

    def step(self, pos, vel, valid: bool = True) -> RuntimeCommand:
        pos = np.asarray(pos, float).reshape(3)
        vel = np.asarray(vel, float).reshape(3)
        if valid and np.all(np.isfinite(pos)) and np.all(np.isfinite(vel)):
            self._pos, self._vel = pos, vel
        exc = float(F.excitation_signal(self.t_s, self.spec))
        ez = self._pos[2] - self._pos0[2]
        if self.control == "thrust":
            u = -self.kv * self._vel[2] - self.kp * ez + exc
        else:
            u = -self.kp * ez + exc
        clamped = ()
        if abs(u) > self.static.u_max:
            u, clamped = math.copysign(self.static.u_max, u), ("u_z",)
        a = self.xy_kp * (self._pos0[:2] - self._pos[:2]) - self.xy_kd * self._vel[:2]
        a = np.clip(a, -self.a_max, self.a_max)
        self.t_s += self.dt_s
        if self.t_s >= self.spec.total_s - 1e-9:
            self.finished = True
        return RuntimeCommand(u_z=float(u), a_xy=a, d=float("nan"), k=self.kv, phase=0, scale=float("nan"),
                              clamped=clamped)

    def rtf_hold_vo(self):
        return np.full(3, np.nan)


def check_gains(kv: float, kp: float, *, control: str, mass_kg: float, tau_s: float, dt_s: float,
                camera_rate_hz: float, latency_s: float) -> list:
    """``(scale, latency, lag, peak)`` where the identification loop is not clearly stable over
    :data:`SAFE_SCALE` (latency ``latency_s`` and 1.5× + 10 ms, lag ``tau_s`` and 1.5×); empty = safe."""
    bad = []
    for lam in np.geomspace(*SAFE_SCALE, 7):
        for L in (latency_s, 1.5 * latency_s + 0.01):
            for tau in (tau_s, 1.5 * tau_s):
                p = F.closed_loop_peak(kv, kp, float(lam), control=control, mass_kg=mass_kg, tau_s=tau, dt_s=dt_s,
                                       latency_s=L, camera_rate_hz=camera_rate_hz, duration_s=40.0)
                if not p < 1.0:
                    bad.append((float(lam), float(L), float(tau), p))
    return bad


# --------------------------------------------------------------------------- CLI

def _floats(text: str) -> list:
    try:
        v = [float(x) for x in str(text).split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected comma-separated numbers") from None
    if not v:
        raise argparse.ArgumentTypeError(f"{text!r}: expected at least one number")
    return v


def _range(text: str) -> tuple:
    v = _floats(text)
    if len(v) != 2 or not (0 < v[0] <= v[1]):
        raise argparse.ArgumentTypeError(f"{text!r}: expected 'low,high' with 0 < low <= high")
    return (v[0], v[1])


def build_parser() -> argparse.ArgumentParser:
    from deploy.fly import build_parser as fly_parser
    ap = argparse.ArgumentParser(prog="python -m deploy.identify", description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog=__doc__.split("\n\n", 1)[1])
    ap.add_argument("--out", required=True, help="output directory (vehicle_profile.toml, report.html, "
                                                 "identification.json, flights/)")
    ap.add_argument("--from-logs", nargs="+", default=None, metavar="LOGDIR",
                    help="analyse these flight logs (identification or fly.py flights; a folder with flights/ "
                         "counts as all of them) instead of flying")
    ap.add_argument("--distances", type=_floats, default=None,
                    help="scene (wall) distances, m, one flight each (default: both ends and the middle of "
                         "--envelope-distances, so the noise law is measured where the study extrapolates it "
                         "least); mavlink: the measured distance of this flight")
    ap.add_argument("--envelope-distances", type=_range, default=(2.0, 7.0),
                    help="scene_distance_m range the profile asks the study to tune for (default 2,7)")
    ap.add_argument("--envelope-scale", type=_range, default=(0.3, 5.0),
                    help="scale range λ of the profile (default 0.3,5)")
    ap.add_argument("--chirp-s", type=float, default=F.Excitation.duration_s, help="chirp duration, s")
    ap.add_argument("--chirp-hz", type=_range, default=(F.Excitation.f0_hz, F.Excitation.f1_hz),
                    help="chirp band 'f0,f1' Hz (default 0.5,8)")
    ap.add_argument("--chirp-amp", type=float, default=None,
                    help="chirp amplitude at f1: N (thrust; default 8.5 %% of hover thrust) or m/s (velocity; 0.1)")
    ap.add_argument("--hover-s", type=float, default=F.Excitation.hover_s, help="plain hover after the chirp, s")
    ap.add_argument("--gain-kv", type=float, default=0.3, help="vertical damping on VO velocity (thrust mode), "
                                                               "N per VO unit/s")
    ap.add_argument("--gain-kp", type=float, default=0.6, help="vertical VO position gain: N (thrust) or 1/s "
                                                               "(velocity) per VO unit")
    ap.add_argument("--gain-xy", type=_floats, default=[0.2, 0.4],
                    help="horizontal hold 'kp,kd' on VO position/velocity, m/s² per VO unit (and per VO unit/s)")
    ap.add_argument("--profile-position-noise", choices=("measured", "velocity-equivalent"), default="measured",
                    help="[vo_noise] position_sigma_m: the measured VO position noise (default), or the white noise "
                         "whose VO-filter velocity noise is the measured VO velocity noise (the VO's position noise is "
                         "correlated frame to frame, so the filter of the measured σ_p overstates the velocity noise)")
    ap.add_argument("--estimate-within-s", type=float, default=30.0,
                    help="the estimate must come within this many seconds of adaptation (default 30): the law's "
                         "timeout_s and the window length of its rise over the envelope (profile [law])")
    ap.add_argument("--jobs", type=int, default=1, help="SITL flights in parallel (default 1)")
    # the vehicle / camera / SITL flags of deploy/fly.py, taken over from its parser
    for a in fly_parser()._actions:
        if a.dest in _FLY_SKIP or a.dest == "help":
            continue
        if a.dest in _FLY_FLAGS or a.dest.startswith("sim_"):
            ap._add_action(a)
    return ap


def _excitation(args, art) -> F.Excitation:
    if args.chirp_amp is not None:
        amp = args.chirp_amp
    else:
        amp = 0.085 * float(art.vehicle["mass_kg"]) * F.G if art.control == "thrust" else 0.1
    return F.Excitation(f0_hz=args.chirp_hz[0], f1_hz=args.chirp_hz[1], duration_s=args.chirp_s, amp_hi=amp,
                        hover_s=args.hover_s)


def _vo_config() -> dict:
    from vo.config import VOConfig
    c = VOConfig()
    return {"velocity_process_accel": float(c.velocity_process_accel),
            "velocity_meas_sigma": float(c.velocity_meas_sigma)}


def _fly_sim(argv_ns: dict, distance: float, seed: int, out: str) -> dict:
    """One SITL identification flight (in this or a worker process); returns ``{"dir", "summary"}``."""
    args = argparse.Namespace(**argv_ns)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    from deploy.artifact import load_artifact
    from deploy.flight import Flight, FlightConfig
    from deploy.fly import HANDSET_SITL_ARTIFACT as SITL_ARTIFACT
    from deploy.log import FlightLog
    from deploy.vehicles.realism import EFFECTS, parse_realism_flags
    from deploy.vehicles.sim import SimVehicle
    from deploy.vo_adapter import VOAdapter
    art = load_artifact(args.artifact or str(SITL_ARTIFACT))
    spec = _excitation(args, art)
    control = args.vehicle_control or art.control
    # mirrors deploy/fly.py main() for --vehicle sim (keep in step with it)
    realism = parse_realism_flags(args.sim_realism, [e for e in EFFECTS if getattr(args, f"sim_no_{e}")])
    camera = {"rate_hz": args.sim_camera_fps, "latency_s": args.sim_camera_latency_ms / 1e3}
    veh = SimVehicle(vehicle=art.vehicle["name"], control=control, rate_hz=args.rate_hz, seed=seed,
                     scene_distance_m=distance, image_px=tuple(int(x) for x in args.sim_image_px),
                     link_loss_at_s=args.sim_link_loss_at_s, gust_mps=args.sim_gust_mps,
                     wind_mps=(args.sim_wind_mps[0], args.sim_wind_mps[1], 0.0),
                     camera_fps=camera["rate_hz"], camera_latency_s=camera["latency_s"], realism=realism)
    if args.sim_vo_blackout:
        veh.camera.blackout(*args.sim_vo_blackout)
    vo = VOAdapter(veh.camera.camera, sim_scale=args.sim_scale, truth_center=veh.camera.true_center)
    ctrl = IdentController(art, spec, kv=args.gain_kv, kp=args.gain_kp, xy_kp=args.gain_xy[0], xy_kd=args.gain_xy[1])
    meta = dict(seed=seed, vehicle="sim", scene_distance_m=distance, scale_requested=args.sim_scale,
                camera=camera, realism=realism.as_dict(), image_px=list(args.sim_image_px),
                gust_mps=args.sim_gust_mps, wind_mps=list(args.sim_wind_mps),
                identification=_ident_meta(art, spec, ctrl, control))
    flog = FlightLog(out)
    cfg = FlightConfig(duration_s=spec.total_s + 2.0)
    flight = Flight(art, veh, vo, veh.frame, flog, cfg, meta=meta, camera=camera, truth_at=veh.camera.true_center,
                    controller=ctrl)
    with flight:
        flight.run()
    return {"dir": out, "summary": json.loads((Path(out) / "summary.json").read_text())}


def _ident_meta(art, spec, ctrl, control) -> dict:
    return dict(manoeuvre="deploy.identify chirp", excitation=asdict(spec), control=control, rate_hz=art.rate_hz,
                mass_kg=float(art.vehicle["mass_kg"]), max_thrust_n=float(art.vehicle["max_thrust_n"]),
                hover_thrust_norm=art.vehicle.get("hover_thrust_norm"), vehicle_preset=art.vehicle["name"],
                gains=dict(kv=ctrl.kv, kp=ctrl.kp, xy_kp=ctrl.xy_kp, xy_kd=ctrl.xy_kd), vo_config=_vo_config(),
                artifact=art.path, artifact_sha256=art.sha256, motor_tau_nominal_s=_preset_tau(art.vehicle["name"]))


def _preset_tau(name: str) -> float | None:
    from diffscale.config import VEHICLE_PRESETS
    v = VEHICLE_PRESETS.get(name)
    return float(v.motor_tau_s) if v is not None else None


def _fly_mavlink(args, distance: float, out: str) -> dict:
    """One identification flight on a MAVLink vehicle (mirrors deploy/fly.py main() for --vehicle mavlink;
    ``--camera sim`` renders the SITL wall at ``distance`` from the autopilot's reported pose, for the
    loopback autopilot)."""
    from deploy.artifact import load_artifact
    from deploy.flight import Flight, FlightConfig
    from deploy.fly import DEFAULT_ARTIFACT
    from deploy.fly import HANDSET_SITL_ARTIFACT as SITL_ARTIFACT
    from deploy.log import FlightLog
    from deploy.vo_adapter import VOAdapter
    sim_cam = args.camera == "sim"
    art = load_artifact(args.artifact or str(SITL_ARTIFACT if sim_cam else DEFAULT_ARTIFACT))
    spec = _excitation(args, art)
    control = args.vehicle_control or art.control
    closers = []
    if sim_cam:
        from deploy.vehicles.realism import EFFECTS, parse_realism_flags
        from deploy.vehicles.sim_camera import SimCamera, StatePoseSource
        realism = parse_realism_flags(args.sim_realism, [e for e in EFFECTS if getattr(args, f"sim_no_{e}")])
        camera = {"rate_hz": args.sim_camera_fps, "latency_s": args.sim_camera_latency_ms / 1e3}
        simcam = SimCamera(distance, width_px=int(args.sim_image_px[0]), height_px=int(args.sim_image_px[1]),
                           seed=args.seed + 1, camera_fps=camera["rate_hz"], camera_latency_s=camera["latency_s"],
                           realism=realism)
        cam_model, frames, truth = simcam.camera, StatePoseSource(simcam), simcam.true_center
        vo = VOAdapter(cam_model, sim_scale=args.sim_scale, truth_center=truth)
    else:
        from deploy.camera import CaptureFrames, load_calibration
        if args.calib is None or args.camera is None:
            raise F.IdentError("--vehicle mavlink needs --camera and --calib (the VO runs on the real camera)")
        camera = ({"rate_hz": args.camera_fps, "latency_s": args.camera_latency_ms / 1e3}
                  if args.camera_fps is not None and args.camera_latency_ms is not None else None)
        cam_model = load_calibration(args.calib)
        frames = CaptureFrames(args.camera, cam_model, latency_s=(camera or {}).get("latency_s", 0.0))
        closers.append(frames.close)
        vo, truth = VOAdapter(cam_model), None
    from deploy.fly import mavlink_vehicle
    veh = mavlink_vehicle(args, art, control)
    closers.append(veh.close)
    try:
        veh.connect(timeout_s=10.0)
        ctrl = IdentController(art, spec, kv=args.gain_kv, kp=args.gain_kp, xy_kp=args.gain_xy[0],
                               xy_kd=args.gain_xy[1])
        meta = dict(seed=args.seed, vehicle="mavlink", scene_distance_m=distance, camera=camera,
                    identification=_ident_meta(art, spec, ctrl, control))
        if sim_cam:
            meta.update(scale_requested=args.sim_scale)
        flight = Flight(art, veh, vo, frames, FlightLog(out), FlightConfig(duration_s=spec.total_s + 2),
                        meta=meta, camera=camera, truth_at=truth, controller=ctrl)
        with flight:
            flight.run()
    finally:
        for c in closers:
            c()
    return {"dir": out, "summary": json.loads((Path(out) / "summary.json").read_text())}


# --------------------------------------------------------------------------- analysis

def load_flight(log_dir) -> tuple:
    """``(FlightSeries, info)`` of one flight directory: the window where the identification controller
    (or, for a fly.py log, the law) flew, on the VO map it started with."""
    from deploy.log import read_log
    d = Path(log_dir)
    if not (d / "flight_log.csv").is_file():
        raise F.IdentError(f"{str(d)!r}: no flight_log.csv (expected a flight log directory)")
    summ = json.loads((d / "summary.json").read_text()) if (d / "summary.json").is_file() else {}
    L = read_log(d)
    mode = L["flight_mode"]
    ident = summ.get("identification")
    active = np.isin(mode, ["adapt"] if ident else ["adapt", "rtf", "waypoint"])
    if not active.any():
        raise F.IdentError(f"{str(d)!r}: no row flown by the identification controller or the law "
                           f"(flight modes {sorted(set(mode.tolist()))})")
    i0 = int(np.argmax(active))
    i1 = i0 + int(np.argmin(active[i0:])) if not active[i0:].all() else active.size
    sl = slice(i0, i1)
    mp = L["vo_map_id"][sl]
    first_map = mp[np.isfinite(mp)][0] if np.isfinite(mp).any() else np.nan
    same = (mp == first_map) | ~np.isfinite(mp)
    if not same.all():
        i1 = i0 + int(np.argmin(same))
        sl = slice(i0, i1)
    t = L["t_s"][sl]
    fn = L["frame_new"][sl]
    new_frame = (fn > 0.5) if np.isfinite(fn).any() else np.ones(t.size, bool)
    ft = L["frame_t_s"][sl]
    ft = ft if np.isfinite(ft).any() else t.copy()
    distance = summ.get("scene_distance_m")
    if distance is None:
        raise F.IdentError(f"{str(d)!r}: summary.json has no scene_distance_m (needed for the noise law)")
    fl = F.FlightSeries(t_s=t, u=L["cmd_u_z"][sl], y=L["vo_z"][sl], vz=L["vo_vz"][sl], new_frame=new_frame,
                        frame_t_s=ft, ok=(L["vo_ok"][sl] > 0.5), distance_m=float(distance), name=d.name)
    info = dict(dir=str(d), summary=summ, ident=ident, t0_s=float(t[0]), t1_s=float(t[-1]),
                capture_t_s=L["frame_t_s"][sl] if np.isfinite(L["frame_t_s"][sl]).any() else None)
    return fl, info


def _flight_dirs(paths) -> list:
    out = []
    for p in paths:
        p = Path(p)
        if (p / "flight_log.csv").is_file():
            out.append(p)
        elif (p / "flights").is_dir():
            out += sorted(q for q in (p / "flights").iterdir() if (q / "flight_log.csv").is_file())
        else:
            raise F.IdentError(f"--from-logs {str(p)!r}: neither a flight log directory nor a folder with flights/")
    if not out:
        raise F.IdentError(f"--from-logs {list(map(str, paths))!r}: no flight logs found")
    return out


def analyse(dirs, *, envelope_distances=(2.0, 7.0), envelope_scale=(0.3, 5.0)) -> dict:
    """Every estimate from the flight logs in ``dirs`` (see the module docstring); a JSON-able dict."""
    loaded, skipped = [], []
    for d in dirs:
        try:
            fl, info = load_flight(d)
            F._prep(fl, float(info["summary"].get("rate_hz") or 100.0), (0.8, 5.0), 1.0)   # enough frames?
            loaded.append((fl, info))
        except F.IdentError as e:
            log.warning("flight %s skipped: %s", d, e)
            skipped.append(dict(dir=str(d), reason=str(e)))
    if not loaded:
        raise F.IdentError(f"no usable identification flight among {[str(d) for d in dirs]}: "
                           + "; ".join(x["reason"] for x in skipped))
    flights = [f for f, _ in loaded]
    infos = [i for _, i in loaded]
    idents = [i["ident"] or {} for i in infos]
    controls = {i.get("control") or i["summary"].get("control") for i in infos}
    if len(controls) != 1 or None in controls:
        raise F.IdentError(f"flights of different or unknown control modes: {sorted(map(str, controls))}")
    control = controls.pop()
    rates = {float(i["summary"].get("rate_hz") or 100.0) for i in infos}
    if len(rates) != 1:
        raise F.IdentError(f"flights at different control rates: {sorted(rates)}")
    rate_hz = rates.pop()
    dt = 1.0 / rate_hz
    masses = {float(x.get("mass_kg")) for x in idents if x.get("mass_kg")}
    if not masses:
        from diffscale.config import VEHICLE_PRESETS
        masses = {VEHICLE_PRESETS["ardrone"].mass_kg}
        log.warning("no vehicle mass in the logs (fly.py logs): using the ardrone preset's %.3g kg", *masses)
    if len(masses) != 1:
        raise F.IdentError(f"flights of different vehicle masses: {sorted(masses)} kg")
    mass = masses.pop()
    voc = next((x["vo_config"] for x in idents if x.get("vo_config")), _vo_config())
    preset = _closest_preset(mass)
    from diffscale.config import VEHICLE_PRESETS
    sim_dt = VEHICLE_PRESETS[preset].sim_dt_s
    cams = [F.camera_rate(f.t_s, f.new_frame, i["capture_t_s"]) for f, i in zip(flights, infos)]
    for c, f, i in zip(cams, flights, infos):
        if i["capture_t_s"] is not None:
            nf = f.new_frame
            c["stamp_latency_s"] = float(np.nanmedian(f.t_s[nf] - i["capture_t_s"][nf]))
    cam_rate = float(np.mean([c["rate_hz"] for c in cams]))
    log.info("camera: %.2f frames/s (flights: %s)", cam_rate, ", ".join(f"{c['rate_hz']:.2f}" for c in cams))
    exc = next((x["excitation"] for x in idents if x.get("excitation")), None)
    ref = None
    if exc:      # the chirp's part below 3 Hz: there the VO's amplitude is right (its gain is 1/λ)
        f_ref = min(3.0, exc["f1_hz"])
        r = math.log(exc["f1_hz"] / exc["f0_hz"])
        ref = (exc["settle_s"] + exc["taper_s"],
               exc["settle_s"] + exc["duration_s"] * max(math.log(f_ref / exc["f0_hz"]), 0.0) / r)
    fit_kw = dict(dt_s=dt, control=control, mass_kg=mass, camera_rate_hz=cam_rate, gain_ref_window_s=ref,
                  sim_dt_s=sim_dt, motor_tau_s=_preset_tau(preset) if control == "velocity" else None)
    fit = F.fit_response(flights, **fit_kw)
    # per-flight estimates (each flight's own surface): their spread is the honest check of the joint sigma
    per = [dict(p, vo_gain=g) for p, g in zip(fit.extra["per_flight"], fit.gain)]
    lat_sig = fit.latency_sigma_s
    spread = float(np.std([p["latency_s"] for p in per if "latency_s" in p], ddof=1)) if len(per) > 1 else 0.0
    lat_unc = float(max(lat_sig, spread / math.sqrt(max(len(per), 1))))
    # thrust slope at hover from the fitted curvature (thrust mode): the metric scale is λ̂ = s / g. One vehicle,
    # one curve: the flights' curvatures are combined by inverse variance (a noisy flight counts little)
    quads = fit.extra["quadratic"]
    slopes = [1.0] * len(quads)
    c2_comb = c2_sig = float("nan")
    if control == "thrust":
        w = np.array([1.0 / max(q["c2_sigma"], 1e-12) ** 2 for q in quads])
        c2_comb = float(np.sum(w * np.array([q["c2"] for q in quads])) / np.sum(w))
        c2_sig = float(1.0 / math.sqrt(np.sum(w)))
        if c2_comb > 2 * c2_sig:
            try:
                slopes = [F.thrust_slope_from_curvature(c2_comb, mass * F.G)] * len(quads)
            except F.IdentError as e:
                log.warning("thrust slope: %s; taking 1", e)
    thrust_slope = float(np.mean(slopes))
    noises = []
    for k, (f, i) in enumerate(zip(flights, infos)):
        exc = (i["ident"] or {}).get("excitation")
        hover_from = i["t0_s"] + exc["settle_s"] + exc["duration_s"] if exc else None
        n = F.noise_from_fit(f, fit, k, dt_s=dt, control=control, mass_kg=mass,
                             accel_density=voc["velocity_process_accel"], meas_sigma=voc["velocity_meas_sigma"],
                             hover_from_s=hover_from, thrust_slope=thrust_slope,
                             chirp_window_s=((exc["settle_s"], exc["settle_s"] + exc["duration_s"]) if exc else None))
        noises.append(n)
    hov = [F.hover_offset(f, n.scale, dt_s=dt, mass_kg=mass, control=control, thrust_slope=thrust_slope)
           for f, n in zip(flights, noises)]
    # the fitted latency is the effective one: capture to the tick that uses the frame, so it includes the wait
    # for the next tick after the frame arrives. The study models that wait itself (a frame captured inside a
    # tick interval is sampled at its end, then delayed delay_steps ticks), so the camera latency it needs is
    # the effective one less the wait its frame model adds: mean(ceil(t_cap / T) T − t_cap) over the frames'
    # capture stamps on the tick grid (T/2 without stamps)
    waits = [F.tick_wait(f, dt) for f in flights]
    wait = float(np.mean(waits))
    cam_lat = max(fit.latency_s - wait, 0.0)
    steps = int(round(cam_lat * rate_hz))
    lo = min(steps - 1, int(math.floor((cam_lat - 2 * lat_unc) * rate_hz)))
    hi = max(steps + 1, int(math.ceil((cam_lat + 2 * lat_unc) * rate_hz)))
    law_p = F.fit_noise_law([n.distance_m for n in noises], [n.position_sigma_m for n in noises])
    law_v = F.fit_noise_law([n.distance_m for n in noises], [n.velocity_std_mps for n in noises])
    veh_over = {}
    if control == "thrust":
        veh_over["motor_tau_s"] = round(fit.tau_s, 5)         # the response model is the study's own MuJoCo step
    else:
        veh_over["velocity_loop_tau_s"] = round(fit.tau_s, 4)
    if abs(VEHICLE_PRESETS[preset].mass_kg - mass) > 1e-9:
        veh_over["mass_kg"] = mass
    thr = {x.get("max_thrust_n") for x in idents if x.get("max_thrust_n")}
    if thr:
        per_rotor = float(thr.pop()) / 4.0
        if abs(VEHICLE_PRESETS[preset].max_thrust_per_rotor_n - per_rotor) > 1e-9:
            veh_over["max_thrust_per_rotor_n"] = per_rotor
    return dict(
        control=control, rate_hz=rate_hz, mass_kg=mass, vehicle_preset=preset, vo_config=voc,
        camera=dict(rate_hz=cam_rate, per_flight=cams),
        latency=dict(latency_s=cam_lat, effective_latency_s=fit.latency_s, tick_wait_s=wait,
                     tick_wait_per_flight_s=waits, sigma_s=lat_unc, sigma_fit_s=lat_sig,
                     spread_across_flights_s=spread, delay_steps=steps, delay_steps_range=[max(lo, 0), hi],
                     on_grid_edge=fit.on_edge, band_hz=list(fit.band_hz),
                     definition=("latency_s: camera latency (capture to arrival at the companion) = "
                                 "effective_latency_s "
                                 "(fitted: capture to the tick whose command acts on the frame) - tick_wait_s (the "
                                 "mean wait for the next tick, which the study's frame model adds itself); "
                                 "delay_steps = round(latency_s * rate_hz)")),
        response=dict(tau_s=fit.tau_s, sigma_s=fit.tau_sigma_s,
                      lag=("motor lag tau (m z'' = f, tau f' = u - f)" if control == "thrust"
                           else "velocity loop tau_v (tau_v z'' = u - z')"),
                      study_motor_tau_s=veh_over.get("motor_tau_s"), model=fit.extra["model"],
                      gain_terms=fit.extra["gain_terms"], gain_ref_window_s=ref,
                      vo_amplitude_response=fit.extra["gain_curves"],
                      vo_gain=fit.gain, gain_sigma=fit.gain_sigma, rmse_vo=fit.rmse,
                      thrust_curvature=fit.extra["quadratic"], thrust_curvature_combined=[c2_comb, c2_sig],
                      thrust_slope=thrust_slope,
                      thrust_slope_model=("thrust = T_h + s u + (s - 1) u^2 / T_h: a curve quadratic through zero, "
                                          "mixer linear through zero and hover (PX4 THR_MDL_FAC-like); the metric "
                                          "scale is s / VO gain"),
                      scales=[n.scale for n in noises]),
        hover=hov,
        per_flight=[dict(dir=i["dir"], scene_distance_m=n.distance_m, fit=p, camera=c,
                         noise={k: v for k, v in n.__dict__.items() if not isinstance(v, np.ndarray) and v is not None},
                         hover=h, ended_by=i["summary"].get("ended_by"), failsafes=i["summary"].get("failsafes"),
                         t_window_s=[i["t0_s"], i["t1_s"]])
                    for i, n, p, c, h in zip(infos, noises, per, cams, hov)],
        noise_law=dict(position=law_p, velocity=law_v),
        vehicle_overrides=veh_over,
        envelope=dict(scene_distance_m=list(envelope_distances), scale=list(envelope_scale)),
        skipped_flights=skipped,
        _fit=fit, _noises=noises, _flights=flights, _infos=infos)


def _closest_preset(mass_kg: float) -> str:
    from diffscale.config import VEHICLE_PRESETS
    return min(VEHICLE_PRESETS, key=lambda k: abs(math.log(VEHICLE_PRESETS[k].mass_kg / mass_kg)))


def _noise_table(res: dict, position_noise: str = "measured") -> dict:
    """``[vo_noise]`` columns: one row per distance (flights at the same distance averaged)."""
    by = {}
    for n in res["_noises"]:
        by.setdefault(round(n.distance_m, 6), []).append(n)
    d = sorted(by)
    col = lambda f: [float(np.mean([f(n) for n in by[x]])) for x in d]     # noqa: E731
    pos = (lambda n: n.position_sigma_m) if position_noise == "measured" else \
        (lambda n: n.position_sigma_velocity_equiv_m)
    return dict(distance_m=d, position_sigma_m=col(pos), position_sigma_measured_m=col(lambda n: n.position_sigma_m),
                position_sigma_velocity_equiv_m=col(lambda n: n.position_sigma_velocity_equiv_m),
                velocity_std_mps=col(lambda n: n.velocity_std_mps),
                velocity_from_position_mps=col(lambda n: n.velocity_from_position_mps),
                velocity_sigma_mps=col(lambda n: n.velocity_extra_sigma_mps),
                overestimation_mps=col(lambda n: n.overestimation_mps),
                dropout_rate_per_s=col(lambda n: n.dropout_rate_per_s),
                dropout_duration_s=col(lambda n: n.dropout_duration_s))


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(float(f"{v:.6g}"))
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"no TOML for {v!r}")


def profile_toml(res: dict, *, git_rev: str, created: str, position_noise: str = "measured") -> str:
    """The vehicle profile: a scenario TOML (``[scenarios]``, ``[vehicle]``, ``[vo_noise]``)."""
    lat = res["latency"]
    nt = _noise_table(res, position_noise)
    sc = [("control", res["control"]), ("rate_hz", float(res["rate_hz"])),
          ("vo_rate_hz", round(res["camera"]["rate_hz"], 2)),
          ("delay_steps", [int(x) for x in lat["delay_steps_range"]]),
          ("vo_velocity", "filter"),
          ("vo_filter_accel_density", float(res["vo_config"]["velocity_process_accel"])),
          ("vo_filter_meas_sigma", float(res["vo_config"]["velocity_meas_sigma"])),
          ("scene_distance_m", [float(x) for x in res["envelope"]["scene_distance_m"]]),
          ("scale", [float(x) for x in res["envelope"]["scale"]]),
          ("vehicle", res["vehicle_preset"])]
    v_hover = [f["noise"]["velocity_std_hover_mps"] for f in res.get("per_flight", [])
               if f.get("noise") and np.isfinite(f["noise"].get("velocity_std_hover_mps", np.nan))]
    if v_hover:
        sc.append(("initial_velocity_mps", float(f"{max(v_hover):.4g}")))
    notes = {"initial_velocity_mps": ("the vertical velocity the law starts from: the largest VO velocity std of "
                                      "the plain hovers (an upper bound of the vehicle's own motion); the default "
                                      "0.05 m/s kick forces a detection threshold far above the SITL's noise"),
             "vo_rate_hz": "identified camera rate, frames/s",
             "delay_steps": (f"camera latency {lat['latency_s'] * 1e3:.1f} ± {lat['sigma_s'] * 1e3:.1f} ms = "
                             f"{lat['delay_steps']} ticks (range: ±1 tick at least; effective "
                             f"{lat['effective_latency_s'] * 1e3:.1f} ms with the wait for the tick)"),
             "vo_velocity": "the VO's constant-velocity Kalman filter on the sampled positions",
             "vehicle": f"preset closest in mass ({res['mass_kg']:.3g} kg)"}
    lines = [f"# written by deploy.identify at {git_rev}, {created}; evidence: report.html, identification.json",
             "[scenarios]"]
    for k, v in sc:
        lines.append(f"{k} = {_toml_value(v)}" + (f"    # {notes[k]}" if k in notes else ""))
    lines.append("")
    lines.append("[vehicle]                         # identified overrides of diffscale.config.VehicleConfig")
    r = res["response"]
    for k, v in res["vehicle_overrides"].items():
        note = ""
        if k == "motor_tau_s":
            note = (f"    # identified lag {r['tau_s'] * 1e3:.1f} ± {r['sigma_s'] * 1e3:.1f} ms (continuous), as the "
                    "study's MuJoCo filter per physics step")
        elif k == "velocity_loop_tau_s":
            note = f"    # ± {r['sigma_s']:.3g} s"
        lines.append(f"{k} = {_toml_value(v)}{note}")
    if res["control"] == "thrust":
        hv = [h.get("thrust_offset_n") for h in res["hover"]]
        lines.append(f"thrust_gain = {r['thrust_slope']:.4g}    # identified thrust slope at hover (actual / "
                     "commanded thrust change; 1 = a linear thrust curve)")
        lines.append("# hover thrust offset per flight, N: " + ", ".join(f"{x:+.3g}" for x in hv if x is not None))
    lines.append("")
    lines.append("[vo_noise]                        # per scene distance; metric (x identified scale)")
    for k in ("distance_m", "position_sigma_m", "velocity_sigma_mps", "overestimation_mps", "dropout_rate_per_s",
              "dropout_duration_s"):
        note = {"position_sigma_m": ("1-sigma VO position noise" if position_noise == "measured" else
                                     "white-equivalent: gives the measured VO velocity noise through the filter"),
                "velocity_sigma_mps": "extra velocity noise beyond what the filter makes of position noise",
                "overestimation_mps": "one-sided tail mean (0: not significant)"}.get(k)
        lines.append(f"{k} = {_toml_value([float(x) for x in nt[k]])}" + (f"    # {note}" if note else ""))
    lines.append("latency_s = 0.0                   # the latency is in delay_steps")
    fmt = lambda v: ", ".join(f"{x:.3g}" for x in v)       # noqa: E731
    lines.append(f"# measured VO velocity noise, m/s: {fmt(nt['velocity_std_mps'])}; the filter of white "
                 f"position_sigma_m gives {fmt(nt['velocity_from_position_mps'])}")
    lines.append(f"# position noise: measured {fmt(nt['position_sigma_measured_m'])} m, white-equivalent for the "
                 f"velocity {fmt(nt['position_sigma_velocity_equiv_m'])} m (--profile-position-noise)")
    lines.append("")
    lw = res["law"]
    lines.append("[law]                             # the law's structure for this vehicle (base of the tuning)")
    lines.append(f"max_step_ratio = {lw['max_step_ratio']:g}    # eq. 29 rise limited to x{1 + lw['max_step_ratio']:g} per "
                 + ("window: k_down comes from the fall back's slow rise, the ladder only brackets K_cr (x1.3: "
                    "4.7 % time-outs at large λ in the SITL profile's study)" if "step2" in lw else
                    "window: doubling steps read K_cr off a bracket up to 2x wide (SITL profile, 30 fps: median |err| "
                    "9.8 % vs 3.8 %)"))
    lines.append(f"n_windows = {lw['n_windows']}    # main window of {lw['n_windows']} sub-windows: the capped rise over "
                 f"the envelope's K_cr range takes {lw['rise_windows']} windows = {lw['rise_s']:.1f} s")
    lines.append(f"timeout_s = {lw['timeout_s']!r}    # the estimate must come within this (--estimate-within-s); "
                 "later is a failure")
    lines.append(f"k_up_weight = {lw['k_up_weight']!r}    # K_cr = w k_up + (1 - w) k_down: k_up is on the x"
                 f"{1 + lw['max_step_ratio']:g} ladder, k_down (where the decrease found the loop stable) is 2x tighter "
                 "in the study")
    if "stable_check" in lw:
        lines.append(f"stable_check = {lw['stable_check']!r}    # step 2's stable window tested every tick (sliding), "
                     "not once per window: k_down is not quantized by the window's decrease"
                     + (" (fallback: nor the slow rise's detection by restarts)" if "step2" in lw else ""))
    if "step2" in lw:
        lines.append(f"step2 = {lw['step2']!r}    # on detection back to the last gain without detection, then a slow rise "
                     "to the next detection (= k_down): the velocity loop's oscillation saturates above a few cm and "
                     "then outlives K_cr")
        lines.append(f"decrease_rate_per_s = {lw['decrease_rate_per_s']!r}    # start of the tuning: the slow rise's "
                     "rate, fall-back gain to K_cr within ~2 s")
        lines.append(f"fall_boost = {lw['fall_boost']!r}    # settling at the fall-back gain leaves a large oscillation "
                     "faster than the slow rise's rate")
        lines.append(f"stable_fraction = {lw['stable_fraction']!r}    # the settling ends once D < this x D_thr: the "
                     "slow rise starts from a quiet loop, not from a residual oscillation")
        lines.append(f"k0 = {lw['k0']!r}    # one capped step below the smallest K_cr: theory's alpha "
                     f"{lw['alpha_theory']:.3g} (velocity loop, largest delay) x the smallest scale")
    if "amp_free_m" in lw:
        lines += ["", "[objective]                       # the tuning objective's weights for this vehicle",
                  f"amp_free_m = {lw['amp_free_m']!r}    # oscillation below this peak costs nothing in the objective "
                  "(a fifth of the flight's oscillation limit): cm of oscillation do not outweigh accuracy"]
    return "\n".join(lines) + "\n"


def _jsonable(res: dict) -> dict:
    return {k: v for k, v in res.items() if not k.startswith("_")}


def write_outputs(res: dict, out: Path, *, config: dict, argv) -> dict:
    from diffscale.io import provenance, write_json_atomic, write_text_atomic
    prov = provenance(config, argv)
    text = profile_toml(res, git_rev=prov["git_rev"], created=prov["created"],
                        position_noise=config.get("profile_position_noise", "measured"))
    from diffscale.config import tomllib                   # tomli on Python 3.10
    try:
        tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:                    # a bug here must not leave a broken profile
        raise F.IdentError(f"the profile TOML does not parse: {e}") from None
    try:
        from diffscale.config import ConfigError, scenarios_from_dict
        scenarios_from_dict(tomllib.loads(text))
        res["profile_validated"] = "diffscale.config.scenarios_from_dict"
    except ConfigError as e:
        log.warning("the profile does not load with this checkout's diffscale.config (%s); written anyway", e)
        res["profile_validated"] = f"failed: {e}"
    write_text_atomic(out / "vehicle_profile.toml", text)
    doc = dict(_jsonable(res), config=config, provenance=prov, profile_toml=text)
    write_json_atomic(out / "identification.json", doc)
    from deploy import ident_report
    ident_report.write_report(res, out, provenance=prov, config=config)
    return prov


def main(argv=None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    out = Path(args.out)
    argv_list = list(sys.argv[1:] if argv is None else argv)
    try:
        for k in ("chirp_s", "hover_s", "gain_kv", "gain_kp"):
            if not getattr(args, k) >= 0 or not math.isfinite(getattr(args, k)):
                raise F.IdentError(f"--{k.replace('_', '-')} {getattr(args, k)!r}: expected a finite number >= 0")
        if len(args.gain_xy) != 2 or min(args.gain_xy) < 0:
            raise F.IdentError(f"--gain-xy {args.gain_xy!r}: expected 'kp,kd' >= 0")
        if args.jobs < 1:
            raise F.IdentError(f"--jobs {args.jobs!r}: expected >= 1")
        if args.distances is None:
            lo, hi = args.envelope_distances
            args.distances = [round(float(x), 3) for x in np.linspace(lo, hi, 3)]
        if any(not d > 0.5 for d in args.distances):
            raise F.IdentError(f"--distances {args.distances!r}: expected distances > 0.5 m")
        if args.from_logs:
            dirs = _flight_dirs(args.from_logs)
        else:
            dirs = _fly(args, out)
        res = analyse(dirs, envelope_distances=args.envelope_distances, envelope_scale=args.envelope_scale)
        res["law"] = law_structure(args.envelope_scale, res["rate_hz"], args.estimate_within_s, control=res["control"],
                                   velocity_tau_s=res["response"].get("tau_s", 0.0),
                                   delay_steps_max=int(res["latency"]["delay_steps_range"][1]))
    except F.IdentError as e:
        log.error("%s", e)
        return 1
    config = {k: (list(v) if isinstance(v, tuple) else v) for k, v in vars(args).items()}
    config["flight_dirs"] = [str(d) for d in dirs]
    prov = write_outputs(res, out, config=config, argv=argv_list)
    lat = res["latency"]
    log.info("camera latency %.1f ± %.1f ms = %d ticks (profile %s; effective %.1f ms); lag %.1f ± %.1f ms; "
             "camera %.2f fps; -> %s (git %s)",
             lat["latency_s"] * 1e3, lat["sigma_s"] * 1e3, lat["delay_steps"], lat["delay_steps_range"],
             lat["effective_latency_s"] * 1e3,
             res["response"]["tau_s"] * 1e3, res["response"]["sigma_s"] * 1e3, res["camera"]["rate_hz"],
             out / "vehicle_profile.toml", prov["git_rev"])
    for n in res["_noises"]:
        log.info("d = %.3g m: λ̂ %.4g, σ_p %.3g mm, σ_v %.3g mm/s (filter of σ_p: %.3g, extra %.3g), μ %.3g mm/s",
                 n.distance_m, n.scale, n.position_sigma_m * 1e3, n.velocity_std_mps * 1e3,
                 n.velocity_from_position_mps * 1e3, n.velocity_extra_sigma_mps * 1e3, n.overestimation_mps * 1e3)
    return 0


def _fly(args, out: Path) -> list:
    from deploy.artifact import ArtifactError, load_artifact
    from deploy.flight import PreflightError
    from deploy.fly import DEFAULT_ARTIFACT
    from deploy.fly import HANDSET_SITL_ARTIFACT as SITL_ARTIFACT
    try:
        art = load_artifact(args.artifact or str(SITL_ARTIFACT if args.vehicle == "sim" else DEFAULT_ARTIFACT))
    except ArtifactError as e:
        raise F.IdentError(f"--artifact: {e}") from None
    if (args.vehicle_control or art.control) != art.control:
        raise F.IdentError(f"--vehicle-control {args.vehicle_control!r}: the artifact {art.path} is for "
                           f"{art.control!r} (give an artifact of that mode: its limits and vehicle block are used)")
    fps = args.sim_camera_fps if args.vehicle == "sim" else (args.camera_fps or 30.0)
    lat = (args.sim_camera_latency_ms if args.vehicle == "sim" else (args.camera_latency_ms or 50.0)) / 1e3
    tau0 = _preset_tau(art.vehicle["name"]) or 0.02
    kv, kp = args.gain_kv, args.gain_kp
    for _ in range(4):          # the camera's latency is only nominal here: halve the gains until clearly safe
        bad = check_gains(kv, kp, control=art.control, mass_kg=float(art.vehicle["mass_kg"]),
                          tau_s=tau0 if art.control == "thrust" else 0.1, dt_s=art.dt_s, camera_rate_hz=fps,
                          latency_s=lat)
        if not bad:
            break
        lam, L, tau, p = bad[0]
        log.warning("gains kv %.3g / kp %.3g: the identification loop is not clearly stable at λ = %.3g (latency "
                    "%.0f ms, lag %.0f ms, peak %.3g): halving them", kv, kp, lam, L * 1e3, tau * 1e3, p)
        kv, kp = kv / 2, kp / 2
    else:
        raise F.IdentError(f"--gain-kv {args.gain_kv} / --gain-kp {args.gain_kp}: the identification loop is not "
                           f"clearly stable at λ = {lam:.3g} even at 1/16 of them (latency {L * 1e3:.0f} ms, lag "
                           f"{tau * 1e3:.0f} ms, peak {p:.3g})")
    args.gain_kv, args.gain_kp = kv, kp
    fl_dir = out / "flights"
    if args.vehicle == "mavlink":
        if len(args.distances) != 1:
            raise F.IdentError(f"--distances {args.distances!r}: a MAVLink flight is one distance (the wall "
                               "distance you measured); fly again for another, the flights accumulate in --out")
        n = len(list(fl_dir.glob("d*"))) if fl_dir.is_dir() else 0
        d = fl_dir / f"d{args.distances[0]:g}_{n}"
        try:
            _fly_mavlink(args, args.distances[0], str(d))
        except PreflightError as e:
            raise F.IdentError(f"refused to arm: {e}") from None
        except ConnectionError as e:
            raise F.IdentError(f"autopilot: {e}") from None
        return sorted(q for q in fl_dir.iterdir() if (q / "flight_log.csv").is_file())
    from tqdm import tqdm
    ns = vars(args).copy()
    jobs = [(float(d), args.seed + i, str(fl_dir / f"d{d:g}_s{args.seed + i}")) for i, d in enumerate(args.distances)]
    results = []
    bar = tqdm(total=len(jobs), desc="identification flights", unit="flight")
    try:
        if args.jobs == 1:
            for d, s, o in jobs:
                results.append(_fly_sim(ns, d, s, o))
                bar.update()
        else:
            import multiprocessing as mp
            with cf.ProcessPoolExecutor(max_workers=args.jobs, mp_context=mp.get_context("spawn")) as ex:
                futs = [ex.submit(_fly_sim, ns, d, s, o) for d, s, o in jobs]
                for f in cf.as_completed(futs):
                    results.append(f.result())
                    bar.update()
    except PreflightError as e:
        raise F.IdentError(f"refused to arm: {e}") from None
    finally:
        bar.close()
    for r in results:
        s = r["summary"]
        if s.get("ended_by") != "plan_complete":
            log.warning("flight %s ended by %s (failsafes: %s)", r["dir"], s.get("ended_by"),
                        [e["name"] for e in s.get("failsafes", [])])
    return [Path(o) for _, _, o in jobs]


if __name__ == "__main__":
    sys.exit(main())
