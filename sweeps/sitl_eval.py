"""Fly an artifact in the SITL on held-out flights and judge its scale estimates against the VO map scale.

    python sweeps/sitl_eval.py --artifact A.json --scales 0.35,1.3,4.2 --distances 2.5,4.5,6.5 --seeds 901 \\
        --jobs 2 --out runs/eval [-- any deploy/fly.py flags, e.g. --sim-camera-fps 30 --sim-camera-latency-ms 50]

Every (scale, distance, seed) is one ``deploy/fly.py --vehicle sim`` flight (a subprocess, realism on unless
the pass-through flags say otherwise). The error of a flight is ``λ̂ / λ_map − 1`` with ``λ_map`` the scale
the VO delivered (``deploy.metrics``: robust 3-axis fit against ground truth). Writes ``flights.json`` (every
flight's summary and command), ``summary.json`` (median / max |error|, max time to estimate, failures, the
goals of issue 12 and whether each is met, git revision, argv) and ``flights.md``; prints the table.
"""
from __future__ import annotations

import argparse
import concurrent.futures as cf
import itertools
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

GOALS = {"median_abs_error": 0.05, "max_abs_error": 0.10, "max_t_est_s": 30.0}


def _floats(s: str) -> list:
    try:
        v = [float(x) for x in s.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{s!r}: expected comma-separated numbers") from None
    if not v or min(v) <= 0:
        raise argparse.ArgumentTypeError(f"{s!r}: expected positive numbers")
    return v


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    extra = []
    if "--" in argv:
        i = argv.index("--")
        argv, extra = argv[:i], argv[i + 1:]
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--artifact", required=True)
    ap.add_argument("--scales", type=_floats, default=_floats("0.35,1.3,4.2"))
    ap.add_argument("--distances", type=_floats, default=_floats("2.5,4.5,6.5"))
    ap.add_argument("--seeds", default="901", help="comma-separated integers")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--out", required=True)
    ap.add_argument("--estimator", choices=("stability", "inertial"), default=None,
                    help="passed to deploy/fly.py --estimator (default: fly.py's, the stability law)")
    a = ap.parse_args(argv)
    if a.estimator is not None:
        extra = [*extra, "--estimator", a.estimator]
    try:
        seeds = [int(x) for x in a.seeds.split(",") if x.strip()]
    except ValueError:
        ap.error(f"--seeds {a.seeds!r}: expected comma-separated integers")
    from deploy.artifact import ArtifactError, load_artifact
    from deploy.calibrate_alpha import run_flight
    from diffscale.io import git_rev
    from vo.io import atomic_write_json, atomic_write_text
    try:
        load_artifact(a.artifact)
    except ArtifactError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    grid = list(itertools.product(a.scales, a.distances, seeds))
    t0 = time.time()
    from tqdm import tqdm
    rows = []
    with cf.ThreadPoolExecutor(max_workers=max(1, a.jobs)) as ex:
        futs = {ex.submit(run_flight, a.artifact, lam, d, s, out / f"lam{lam:g}_d{d:g}_s{s}", extra=extra): (lam, d, s)
                for lam, d, s in grid}
        for f in tqdm(cf.as_completed(futs), total=len(futs), desc="SITL flights", unit="flight"):
            lam, d, s = futs[f]
            r = f.result()
            # λ_map of the flight itself (VO against the true camera centre at each frame's capture), the one its
            # scale_error is against; run_flight's log recomputation uses the tick's true position, which lags the
            # capture by the camera latency (it matters once the vehicle moves, e.g. the inertial excitation)
            fs = out / f"lam{lam:g}_d{d:g}_s{s}" / "summary.json"
            flight_true = json.loads(fs.read_text()).get("scale_true") if fs.exists() else None
            rows.append(dict(scale_requested=lam, scene_distance_m=d, seed=s, scale_est=r.get("scale_est"),
                             scale_true=flight_true if flight_true is not None else r.get("scale_true"),
                             scale_true_log=r.get("scale_true"), scale_error=r.get("scale_error"), t_est_s=r.get("t_est_s"),
                             k_up=r.get("k_up"), k_down=r.get("k_down"), ended_by=r.get("ended_by"),
                             estimator=r.get("estimator", "stability"),
                             kf_rel_sd=(r.get("inertial") or {}).get("kf_rel_sd_at_estimate"),
                             failsafes=[e.get("name") for e in r.get("failsafes", [])], command=r.get("command"),
                             returncode=r.get("returncode")))
    rows.sort(key=lambda r: (r["scale_requested"], r["scene_distance_m"], r["seed"]))
    err = np.array([abs(r["scale_error"]) if r["scale_error"] is not None else np.nan for r in rows])
    t_est = np.array([r["t_est_s"] if r["t_est_s"] is not None else np.nan for r in rows])
    ok = np.isfinite(err)
    summ = dict(n_flights=len(rows), n_estimates=int(ok.sum()),
                median_abs_error=float(np.median(np.where(ok, err, np.inf))) if len(rows) else None,
                max_abs_error=float(np.max(np.where(ok, err, np.inf))) if len(rows) else None,
                max_t_est_s=float(np.max(np.where(np.isfinite(t_est), t_est, np.inf))) if len(rows) else None,
                mean_signed_error=float(np.mean([r["scale_error"] for r in rows if r["scale_error"] is not None]))
                if ok.any() else None)
    summ["goals"] = GOALS
    summ["goals_met"] = {k: bool(summ[k] is not None and summ[k] <= v) for k, v in GOALS.items()}
    doc = dict(summary=summ, artifact=str(a.artifact), estimator=a.estimator or "stability", fly_flags=extra, git_rev=git_rev(), argv=["sweeps/sitl_eval.py", *argv],
               created=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), wall_s=time.time() - t0)
    atomic_write_json(out / "flights.json", dict(doc, flights=rows))
    atomic_write_json(out / "summary.json", doc)
    md = ["| λ requested | wall m | seed | λ_map | λ̂ | error | t_est s |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        f = lambda v, fmt: (fmt.format(v) if v is not None else "–")            # noqa: E731
        md.append(f"| {r['scale_requested']:g} | {r['scene_distance_m']:g} | {r['seed']} | {f(r['scale_true'], '{:.3f}')} | "
                  f"{f(r['scale_est'], '{:.3f}')} | {f(r['scale_error'] and 100 * r['scale_error'], '{:+.1f} %')} | "
                  f"{f(r['t_est_s'], '{:.1f}')} |")
    atomic_write_text(out / "flights.md", "\n".join(md) + "\n")
    print("\n".join(md))
    print(f"median |error| {summ['median_abs_error']:.3%}, max {summ['max_abs_error']:.3%}, "
          f"max t_est {summ['max_t_est_s']:.1f} s, {summ['n_estimates']}/{summ['n_flights']} estimated; goals met: "
          f"{summ['goals_met']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
