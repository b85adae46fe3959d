"""Calibrate α for the SITL vehicle + real VO the way the paper did: zero-intercept regression of the
detected critical gain ``K_cr`` on the realized scale λ over a set of calibration flights.

Usage::

    python -m deploy.freeze deploy/calibration/sitl_base_tuned_params.json --out runs/sitl_base.json
    python -m deploy.calibrate_alpha --artifact runs/sitl_base.json --scales 0.7,1.4,3.0 --distances 2,4,6 \\
        --seeds 101,102 --jobs 2 --out runs/alpha_cal
    python -m deploy.freeze runs/alpha_cal/tuned_params.json --out deploy/estimator_sitl.json

Each flight is ``deploy/fly.py --vehicle sim`` (a subprocess) with the base artifact; α only enters
the flight through λ' (horizontal gains) and λ̂, not through ``K_cr``, so any base α works (up to one
k quantum in a single flight: the horizontal motion changes what the VO sees). The fit:
``α̂ = Σ K λ / Σ λ²`` with λ the realized VO map scale against ground truth (``summary.scale_true``:
robust 3-axis fit, ``deploy.metrics``), and the centered ``R² = 1 − Σ(K − α̂λ)² / Σ(K − K̄)²``. Writes
``calibration.json`` (every flight + the fit) and ``tuned_params.json`` (:mod:`diffscale.params`: the base
law with α̂ as one constant α, the base artifact's control mode, rate, vehicle and camera, provenance naming
this calibration, the calibration numbers as metrics).
"""
from __future__ import annotations

import argparse
import concurrent.futures as cf
import dataclasses
import datetime as _dt
import hashlib
import itertools
import json
import logging
import subprocess
import sys
from pathlib import Path

import numpy as np

from diffscale.config import to_dict
from diffscale.params import AlphaModel, TunedParams, write_tuned

from deploy.artifact import canonical_json, load_artifact
from deploy.freeze import git_rev

log = logging.getLogger(__name__)
FLY = Path(__file__).resolve().parent / "fly.py"


def fit_alpha(k_cr, lam) -> tuple:
    """Zero-intercept least squares ``K = α λ``; returns ``(α, centered R²)``."""
    k, l = np.asarray(k_cr, float), np.asarray(lam, float)
    a = float(np.sum(k * l) / np.sum(l * l))
    ss_tot = float(np.sum((k - k.mean()) ** 2))
    r2 = 1.0 - float(np.sum((k - a * l) ** 2)) / ss_tot if ss_tot > 0 else float("nan")
    return a, r2


def run_flight(artifact: str, scale: float, distance: float, seed: int, out: Path, extra=(), reuse=False) -> dict:
    """One SITL flight as a subprocess; returns its summary (plus the command)."""
    out.mkdir(parents=True, exist_ok=True)
    if reuse and (out / "summary.json").exists():
        from deploy.metrics import realized_scale_from_log
        s = json.loads((out / "summary.json").read_text())
        s.update(realized_scale_from_log(out))
        return s
    cmd = [sys.executable, str(FLY), "--vehicle", "sim", "--artifact", artifact, "--sim-scale", str(scale),
           "--sim-scene-distance-m", str(distance), "--seed", str(seed), "--log", str(out), *extra]
    p = subprocess.run(cmd, capture_output=True, text=True)
    (out / "stderr.txt").write_text(p.stderr[-20000:])
    s = json.loads((out / "summary.json").read_text()) if (out / "summary.json").exists() else {}
    if (out / "flight_log.csv").exists():
        from deploy.metrics import realized_scale_from_log
        s.update(realized_scale_from_log(out))       # the realized λ with this checkout's definition
    s["returncode"] = p.returncode
    s["command"] = " ".join(cmd)
    return s


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m deploy.calibrate_alpha", description=__doc__.split("\n\n")[0])
    ap.add_argument("--artifact", default=str(Path(__file__).resolve().parent / "estimator_default.json"))
    ap.add_argument("--scales", default="0.7,1.4,3.0")
    ap.add_argument("--distances", default="3,5")
    ap.add_argument("--seeds", default="101")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--out", default="runs/alpha_cal")
    ap.add_argument("--reuse", action="store_true", help="re-evaluate flights already in --out instead of flying")
    argv = sys.argv[1:] if argv is None else list(argv)
    extra = []
    if "--" in argv:                       # everything after "--" goes to every deploy/fly.py flight (camera, realism)
        i = argv.index("--")
        argv, extra = argv[:i], argv[i + 1:]
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    out = Path(args.out)
    grid = list(itertools.product([float(x) for x in args.scales.split(",")],
                                  [float(x) for x in args.distances.split(",")],
                                  [int(x) for x in args.seeds.split(",")]))
    with cf.ThreadPoolExecutor(max_workers=args.jobs) as ex:
        futs = {ex.submit(run_flight, args.artifact, lam, d, seed, out / f"lam{lam:g}_d{d:g}_s{seed}",
                          extra=extra, reuse=args.reuse): (lam, d, seed)
                for lam, d, seed in grid}
        flights = []
        for f in cf.as_completed(futs):
            lam, d, seed = futs[f]
            s = f.result()
            flights.append(dict(scale_requested=lam, scene_distance_m=d, seed=seed, k_cr=s.get("k_cr"),
                                scale_true=s.get("scale_true"), scale_fit_rms_m=s.get("scale_fit_rms_m"),
                                scale_vertical_osc=s.get("scale_vertical_osc"),
                                k_up=s.get("k_up"), k_down=s.get("k_down"), t_est_s=s.get("t_est_s"),
                                estimated=s.get("estimated"), failsafes=[e["name"] for e in s.get("failsafes", [])]))
            log.info("flight λ=%g d=%g seed=%d: k_cr %s, realized (map) λ %s", lam, d, seed, s.get("k_cr"), s.get("scale_true"))
    good = [f for f in flights if f["estimated"] and f["k_cr"] and f["scale_true"]]
    if len(good) < 2:
        log.error("only %d usable calibration flights", len(good))
        return 1
    alpha, r2 = fit_alpha([f["k_cr"] for f in good], [f["scale_true"] for f in good])
    base = load_artifact(args.artifact)
    law = dataclasses.replace(base.law, alpha=alpha)
    flights.sort(key=lambda f: (f["scale_requested"], f["scene_distance_m"], f["seed"]))
    for f in flights:
        f["k_cr_over_scale"] = f["k_cr"] / f["scale_true"] if f in good else None
        f["in_sample_error"] = f["k_cr"] / alpha / f["scale_true"] - 1.0 if f in good else None
    cal = dict(alpha_fit=alpha, r2_zero_intercept=r2, n_flights=len(flights), n_used=len(good),
               command="python -m deploy.calibrate_alpha " + " ".join(a for a in (argv or sys.argv[1:]) if a != "--reuse"),
               scale_true=("the VO map scale against ground truth (summary.scale_true: robust 3-axis fit of VO vs true "
                           "positions, deploy.metrics.fit_scale_robust)"),
               base_artifact=str(args.artifact), base_artifact_sha256=base.sha256, git_rev=git_rev(), flights=flights)
    out.mkdir(parents=True, exist_ok=True)
    (out / "calibration.json").write_text(json.dumps(cal, indent=2) + "\n")
    tuned = TunedParams(
        law=law, control=base.control, rate_hz=base.rate_hz, vehicle=base.vehicle["name"],
        hover_thrust_norm=base.vehicle["hover_thrust_norm"], camera=base.camera,
        alpha_model=AlphaModel(mode="constant"), method="sitl_alpha_calibration",
        metrics={"calibration_alpha_fit": alpha, "calibration_r2_zero_intercept": r2,
                 "calibration_flights": len(good),
                 "calibration_scales": sorted({f["scale_requested"] for f in good}),
                 "calibration_distances_m": sorted({f["scene_distance_m"] for f in good}),
                 "calibration_seeds": sorted({f["seed"] for f in good})},
        provenance={"git_rev": git_rev(),
                    "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
                    "config_hash": hashlib.sha256(canonical_json(to_dict(law))).hexdigest()[:16],
                    "provisional": True,
                    "source": ("PROVISIONAL: law of the base artifact ("
                               + str(base.provenance.get("source", "?")).split(";")[0]
                               + "); alpha from SITL calibration flights "
                               f"(python -m deploy.calibrate_alpha {' '.join(argv or sys.argv[1:])}) "
                               "with the real VO, zero-intercept regression of k_cr on the realized "
                               "VO map scale vs ground truth (robust 3-axis fit, deploy.metrics); "
                               "the tuning job re-freezes the other parameters"),
                    "base_artifact_sha256": base.sha256})
    write_tuned(out / "tuned_params.json", tuned)
    log.info("alpha = %.4g (R² %.3f, %d flights) -> %s", alpha, r2, len(good), out / "tuned_params.json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
