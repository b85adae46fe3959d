"""Twin agreement: the fixed-gain stability boundary in the SITL against the study's, point by point.

Usage::

    python -m deploy.twin --scales 0.5,1,2,4 --distances 2,4,6 --sim-camera-fps 100 --sim-camera-latency-ms 0 \\
        --sim-realism off --out runs/twin_off
    python -m deploy.twin --profile runs/ident/vehicle_profile.toml --out runs/twin_on      # realism on, identified

Each SITL flight (CPU MuJoCo + rendered wall + the real VO, :mod:`deploy.fly`'s vehicle and camera) takes
off, initializes the VO, and then flies the probe protocol of :mod:`diffscale.twin` at a grid of fixed
gains (no law): settle at a low gain, a vertical velocity kick, ``PROBE.test_s`` at the probe gain; the
growth rate of the true vertical velocity between two windows; ``K_cr`` where it crosses zero. It is
reported per unit of the VO map scale ``λ_map`` (the scale the VO actually delivered, :mod:`deploy.metrics`).
The study runs the same probes in MJX on the scenario that describes this SITL (camera rate, latency in
ticks, the VO's velocity filter; or the identified ``--profile``). Outputs in ``--out``: ``twin.json``
(every point, both growth curves, resolved config, git revision), ``twin.md`` (the table), ``twin.png``.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import sys
import time
from pathlib import Path

import numpy as np

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from diffscale.twin import (CLAMPED, GROWTH_BAND_HZ, PROBE, clamped, envelope_growth, growth_rate,  # noqa: E402
                            kick_velocity, zero_crossing)

log = logging.getLogger("deploy.twin")
GAIN_GRID = tuple(float(x) for x in np.exp(np.linspace(np.log(0.8), np.log(1.25), 7)))
SETTLE_S = 1.0
SETTLE_FRACTION = 0.5


@dataclasses.dataclass(frozen=True)
class _Static:
    u_max: float


class ProbeController:
    """Fixed-gain probes instead of the law (the ``controller`` of :class:`deploy.flight.Flight`).

    For each gain ``K_i`` (VO units): ``SETTLE_S`` at ``SETTLE_FRACTION · min(K)``, one tick of thrust kick
    (velocity mode: a velocity-command step) worth :func:`diffscale.twin.kick_velocity`, then ``PROBE.test_s``
    at ``K_i``.
    The vertical command is ``u = -K v_z`` (thrust) or ``u = K (z_ref - z)`` (velocity, eq. 37); the
    horizontal hold uses the SITL's requested scale ``lam_h`` (a diagnostic harness, not an estimator).
    """

    def __init__(self, gains, *, control: str, dt_s: float, mass_kg: float, u_max: float, lam_h: float,
                 xy_kp: float = 1.2, xy_kd: float = 1.6):
        self.gains = [float(k) for k in gains]
        self.control, self.dt, self.m, self.lam_h = control, float(dt_s), float(mass_kg), float(lam_h)
        self.static = _Static(u_max=float(u_max))
        self.kp, self.kd = xy_kp, xy_kd
        self.state = None
        self.in_rtf = self.estimated = False
        self.scale = self.lam_h
        n_settle = int(round(SETTLE_S / self.dt))
        n_test = int(round(PROBE.test_s / self.dt))
        self.segments = []          # (first tick of settle, kick tick, last tick + 1, gain)
        t = 0
        for k in self.gains:
            self.segments.append((t, t + n_settle, t + n_settle + 1 + n_test, k))
            t += n_settle + 1 + n_test
        self.n_ticks = t
        self.k_settle = SETTLE_FRACTION * min(self.gains)
        self.tick = 0

    @property
    def finished(self) -> bool:
        return self.tick >= self.n_ticks

    def reset(self, pos0=None) -> None:
        self.pos0 = np.zeros(3) if pos0 is None else np.asarray(pos0, float).copy()
        self.tick = 0
        self._last = (self.pos0.copy(), np.zeros(3))

    def _gain(self, n: int) -> tuple:
        for s0, kick, end, k in self.segments:
            if s0 <= n < end:
                return (self.k_settle if n < kick else k), n == kick
        return self.k_settle, False

    def step(self, pos, vel, valid: bool = True):
        from deploy.runtime import RuntimeCommand
        pos = np.asarray(pos, float)
        vel = np.asarray(vel, float)
        if valid and np.all(np.isfinite(pos)) and np.all(np.isfinite(vel)):
            self._last = (pos, vel)
        pos, vel = self._last
        k, kick = self._gain(self.tick)
        self.tick += 1
        v_kick = float(kick_velocity(self.control, k, self.lam_h, self.static.u_max)) if kick else 0.0
        if self.control == "thrust":
            u = -k * vel[2] + self.m * v_kick / self.dt
        else:
            u = k * (self.pos0[2] - pos[2]) + v_kick
        u = float(np.clip(u, -self.static.u_max, self.static.u_max))
        a = self.lam_h * (-self.kp * (pos[:2] - self.pos0[:2]) - self.kd * vel[:2])
        return RuntimeCommand(u_z=u, a_xy=a, d=0.0, k=k, phase=0, scale=self.lam_h)


def _fly_probe(job: dict) -> dict:
    """One SITL flight of probes at ``job['gains']``; returns growth per gain and the realized map scale."""
    from deploy.artifact import load_artifact
    from deploy.flight import Flight, FlightConfig
    from deploy.log import FlightLog, read_log
    from deploy.vehicles.realism import RealismConfig
    from deploy.vehicles.sim import SimVehicle
    from deploy.vo_adapter import VOAdapter
    logging.getLogger("deploy").setLevel(logging.WARNING)
    art = load_artifact(job["artifact"])
    realism = RealismConfig(**job["realism"]) if job["realism"] else RealismConfig.off()
    veh = SimVehicle(vehicle=art.vehicle["name"], control=job["control"], rate_hz=art.rate_hz, seed=job["seed"],
                     scene_distance_m=job["distance_m"], camera_fps=job["camera_fps"],
                     camera_latency_s=job["camera_latency_s"], realism=realism)
    vo = VOAdapter(veh.camera.camera, sim_scale=job["scale"], truth_center=veh.camera.true_center)
    from deploy.runtime import law_static
    u_max = law_static(art).u_max if art.control == job["control"] else 2.0
    probe = ProbeController(job["gains"], control=job["control"], dt_s=art.dt_s, mass_kg=art.vehicle["mass_kg"],
                            u_max=u_max, lam_h=job["scale"])
    logdir = Path(job["logdir"])
    flog = FlightLog(logdir)
    cfg = FlightConfig(duration_s=probe.n_ticks * art.dt_s + 5.0, rtf_hover_s=0.0)
    camera = {"rate_hz": job["camera_fps"], "latency_s": job["camera_latency_s"]}
    flight = Flight(art, veh, vo, veh.frame, flog, cfg, meta=dict(job), camera=camera,
                    truth_at=veh.camera.true_center, controller=probe)
    with flight:
        flight.run()
    summ = json.loads((logdir / "summary.json").read_text())
    cols = read_log(logdir / "flight_log.csv")
    t, vz = np.asarray(cols["t_s"], float), np.asarray(cols["true_vz_mps"], float)
    uz = np.asarray(cols["cmd_u_z"], float)
    growth, scale_v, env = [], [], []
    for s0, kick, end, k in probe.segments:
        t_kick = flight.t_offboard + kick * art.dt_s
        env.append(envelope_growth(t, vz, t_kick))
        try:
            g = growth_rate(t, vz, t_kick, freq_hz=GROWTH_BAND_HZ[job['control']])
            growth.append(CLAMPED if clamped(t, uz, t_kick, u_max) else g)
        except ValueError:
            growth.append(float("nan"))
        scale_v.append(vertical_scale(cols, t_kick, t_kick + PROBE.test_s))
    return dict(job, growth=growth, growth_envelope=env, scale_map=summ.get("scale_true"), scale_vertical=scale_v,
                ended_by=summ.get("ended_by"), t_offboard=flight.t_offboard)


def vertical_scale(cols: dict, t0_s: float, t1_s: float) -> float:
    """The VO's vertical scale during ``[t0_s, t1_s)`` (m per VO unit): the least-squares slope of the true
    height at each new frame's capture time on the frame's VO height (NaN with < 20 frames or no motion).

    A diagnostic beside ``λ_map`` (the 3-axis fit over the whole flight, dominated by the initialization's
    sideways sway): at far walls the VO's map reads sub-millimetre vertical motion with a scale that is not
    λ_map and changes during the flight (docs/sitl/velocity_mode.md, 2026-12-15 twin section)."""
    f = lambda k: np.array([float(x) if x not in ("", None) else np.nan for x in cols[k]])   # noqa: E731
    t, new, tc = f("t_s"), f("frame_new"), f("frame_t_s")
    vo, zt = f("vo_z"), f("true_z_m")
    m = (np.nan_to_num(new) > 0.5) & (t >= t0_s) & (t < t1_s) & np.isfinite(vo) & np.isfinite(tc)
    if m.sum() < 20:
        return float("nan")
    x = vo[m] - vo[m].mean()
    y = np.interp(tc[m], t, zt)
    den = float(np.sum(x * x))
    return float(np.sum(x * (y - y.mean())) / den) if den > 0 else float("nan")


def _bracket_scale(gains, growth, scales) -> float:
    """The geometric mean of :func:`vertical_scale` over the two probes around the first sign change (NaN if none)."""
    k, g, sv = (np.asarray(a, float) for a in (gains, growth, scales))
    o = np.argsort(k)
    k, g, sv = k[o], g[o], sv[o]
    for i in range(len(k) - 1):
        if np.isfinite(g[i]) and not np.isnan(g[i + 1]) and g[i] <= 0 < g[i + 1]:
            return float(np.sqrt(sv[i] * sv[i + 1]))
    return float("nan")


def study_scenario(args):
    """The study's description of this SITL: camera rate, latency in ticks, the VO's velocity filter."""
    from diffscale.config import ScenarioConfig, load_scenarios
    from vo.config import VOConfig
    if args.profile:
        return load_scenarios(args.profile)
    vc = VOConfig()
    n = int(round(args.sim_camera_latency_ms / 1e3 * args.rate_hz))
    return ScenarioConfig(control=args.control, rate_hz=args.rate_hz, vo_rate_hz=min(args.sim_camera_fps, args.rate_hz),
                          delay_steps=(n, n), vo_velocity="filter", vo_filter_accel_density=vc.velocity_process_accel,
                          vo_filter_meas_sigma=vc.velocity_meas_sigma)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m deploy.twin", description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    f = lambda s: [float(x) for x in s.split(",") if x]               # noqa: E731
    ap.add_argument("--scales", type=f, default=[0.5, 1.0, 2.0, 4.0], help="SITL scales λ")
    ap.add_argument("--distances", type=f, default=[2.0, 4.0, 6.0], help="wall distances, m")
    ap.add_argument("--control", choices=("thrust", "velocity"), default="thrust")
    ap.add_argument("--rate-hz", type=float, default=100.0, help="control rate")
    ap.add_argument("--sim-camera-fps", type=float, default=30.0)
    ap.add_argument("--sim-camera-latency-ms", type=float, default=50.0)
    ap.add_argument("--sim-realism", choices=("on", "off"), default="on")
    ap.add_argument("--profile", default=None, help="the study side from this scenario TOML (identified profile) "
                                                    "instead of the SITL's nominal description")
    ap.add_argument("--study-noise", action="store_true", help="run the study's probes with its VO noise model")
    ap.add_argument("--artifact", default=str(Path(__file__).resolve().parent / "estimator_sitl_handset.json"),
                    help="artifact for the flight plumbing (limits, vehicle block); its law is not used")
    ap.add_argument("--seed", type=int, default=300)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--out", required=True)
    return ap


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    from diffscale.io import git_rev
    from diffscale.twin import critical_gain_ratio
    from vo.io import atomic_write_json, atomic_write_text
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for k in ("scales", "distances"):
        if not getattr(args, k) or min(getattr(args, k)) <= 0:
            print(f"error: --{k} = {getattr(args, k)!r}: expected positive numbers", file=sys.stderr)
            return 2
    t0 = time.time()
    sc = study_scenario(args)
    if args.control != sc.control:
        print(f"error: --control {args.control} but the profile is {sc.control}", file=sys.stderr)
        return 2
    n_delay = int(round(0.5 * (sc.delay_steps[0] + sc.delay_steps[1])))
    pts = [(s, d) for s in args.scales for d in args.distances]
    # the study's prediction per point first: it centres the SITL's gain grid
    study = critical_gain_ratio(sc, np.array([p[0] for p in pts]), n_delay, np.array([p[1] for p in pts]),
                                noise=args.study_noise, seed=args.seed)
    log.info("study K_cr/λ: %s (%.0f s)", np.round(study, 2).tolist(), time.time() - t0)
    from deploy.vehicles.realism import RealismConfig
    realism = {} if args.sim_realism == "off" else dataclasses.asdict(RealismConfig())
    jobs = [dict(scale=s, distance_m=d, control=args.control, seed=args.seed + i, artifact=args.artifact,
                 camera_fps=args.sim_camera_fps, camera_latency_s=args.sim_camera_latency_ms / 1e3, realism=realism,
                 gains=[float(a * s * g) for g in GAIN_GRID], logdir=str(out / "flights" / f"s{s:g}_d{d:g}"))
            for i, ((s, d), a) in enumerate(zip(pts, study))]
    import multiprocessing as mp

    from tqdm import tqdm
    res = []
    with mp.get_context("spawn").Pool(max(1, args.jobs)) as pool:
        for r in tqdm(pool.imap(_fly_probe, jobs), total=len(jobs), desc="SITL probe flights", unit="flight"):
            res.append(r)
    rows = []
    for r, a_study in zip(res, study):
        k_cr = zero_crossing(r["gains"], r["growth"])
        lam = r["scale_map"] or float("nan")
        ratio = k_cr / lam
        lam_v = _bracket_scale(r["gains"], r["growth"], r["scale_vertical"])
        rows.append(dict(scale_requested=r["scale"], scale_map=lam, distance_m=r["distance_m"], k_cr_sitl=k_cr,
                         alpha_sitl=ratio, alpha_study=float(a_study), rel_diff=float(a_study / ratio - 1.0),
                         scale_vertical=lam_v, alpha_sitl_vertical=k_cr / lam_v,
                         rel_diff_vertical=float(a_study * lam_v / k_cr - 1.0),
                         gains=r["gains"], growth=r["growth"], growth_envelope=r["growth_envelope"],
                         scale_vertical_per_probe=r["scale_vertical"],
                         ended_by=r["ended_by"]))
    diffs = np.array([abs(r["rel_diff"]) for r in rows])
    dv = np.array([abs(r["rel_diff_vertical"]) for r in rows])
    fin = lambda a, fn: float(fn(a)) if np.isfinite(a).any() else None      # noqa: E731
    summary = dict(max_abs_rel_diff=fin(diffs, np.nanmax), median_abs_rel_diff=fin(diffs, np.nanmedian),
                   n_bracketed=int(np.isfinite(diffs).sum()), n_points=len(rows),
                   max_abs_rel_diff_vertical=fin(dv, np.nanmax), median_abs_rel_diff_vertical=fin(dv, np.nanmedian))
    doc = dict(rows=rows, summary=summary, study_scenario=sc.to_dict(), delay_steps_study=n_delay,
               args=vars(args), probe=PROBE._asdict(), gain_grid=GAIN_GRID, git_rev=git_rev(),
               created=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), wall_s=time.time() - t0)
    atomic_write_json(out / "twin.json", _json_safe(doc))
    md = ["| λ (map) | wall m | SITL K_cr/λ | study K_cr/λ | study − SITL | VO vertical scale / λ_map | "
          "SITL K_cr/λ_vertical | study − SITL (vertical) |", "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        md.append(f"| {r['scale_map']:.3f} | {r['distance_m']:g} | {r['alpha_sitl']:.2f} | {r['alpha_study']:.2f} | "
                  f"{100 * r['rel_diff']:+.1f} % | {r['scale_vertical'] / r['scale_map']:.3f} | "
                  f"{r['alpha_sitl_vertical']:.2f} | {100 * r['rel_diff_vertical']:+.1f} % |")
    atomic_write_text(out / "twin.md", "\n".join(md) + "\n")
    _plot(rows, out / "twin.png")
    print("\n".join(md))
    print(f"max |study/SITL - 1| = {summary['max_abs_rel_diff']}, median {summary['median_abs_rel_diff']} "
          f"({summary['n_bracketed']}/{summary['n_points']} bracketed); per the VO's vertical scale during the "
          f"probes: max {summary['max_abs_rel_diff_vertical']}, median {summary['median_abs_rel_diff_vertical']}")
    return 0


def _json_safe(o):
    """Plain JSON: a clamped probe's growth (inf) as "clamped", NaN as null."""
    if isinstance(o, dict):
        return {k: _json_safe(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_json_safe(v) for v in o]
    if isinstance(o, float) and not math.isfinite(o):
        return "clamped" if o > 0 else None
    return o


def _plot(rows, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(7, 4))
    for r in rows:
        k = np.asarray(r["gains"]) / r["scale_map"] if r["scale_map"] else np.asarray(r["gains"])
        g = np.asarray(r["growth"], float)
        g = np.where(np.isinf(g), np.nan, g)
        ax.plot(k, g, "o-", ms=3, lw=1, label=f"λ {r['scale_requested']:g}, {r['distance_m']:g} m")
        ax.axvline(r["alpha_study"], color=ax.lines[-1].get_color(), ls=":", lw=0.8)
    ax.axhline(0, color="k", lw=0.8)
    ax.set_xlabel("probe gain K / λ_map (N per m/s)")
    ax.set_ylabel("growth rate of true v_z (1/s)")
    ax.set_title("SITL fixed-gain probes (dots) and the study's K_cr/λ (dotted)")
    ax.legend(fontsize=6, ncol=2)
    fig.tight_layout()
    from vo.io import atomic_savefig
    atomic_savefig(fig, path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
