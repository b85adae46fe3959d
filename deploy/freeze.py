"""Freeze ``tuned_params.json`` (the tuning job's output) into a versioned estimator artifact.

Usage::

    python -m deploy.freeze DIR/tuned_params.json --out estimator.json [--hover-thrust-norm 0.5]
    # provisional input until the tuning job exists: LawConfig defaults + α from diffscale.theory
    python -m deploy.freeze --write-provisional DIR/tuned_params.json [--delay-steps 4]

``tuned_params.json``: ``{"law": {LawConfig fields}, "control": "thrust"|"velocity", "rate_hz": 100.0,
"vehicle": "ardrone", "metrics": {...}, "provenance": {"git_rev", "config_hash", "created"},
optional "limits": {...}, optional "hover_thrust_norm": 0.5, optional "camera": {"rate_hz", "latency_s"}}``. Missing law fields take the LawConfig
defaults (the artifact lists every field explicitly).
"""
from __future__ import annotations

import argparse
import datetime as _dt
import hashlib
import json
import logging
import sys
from pathlib import Path

from diffscale.config import ConfigError, LawConfig, law_from_dict, to_dict
from diffscale.io import git_rev

from deploy.artifact import ArtifactError, build_artifact, canonical_json, vehicle_block, write_artifact

log = logging.getLogger(__name__)


def freeze(tuned_path: str | Path, out: str | Path, *, hover_thrust_norm: float | None = None,
           limits: dict | None = None, delay_steps: int | None = None):
    """Read ``tuned_path``, validate, write the artifact to ``out``; returns the :class:`Artifact`.

    A tuning output with a delay-aware calibration (``alpha_model.mode == "delay"``: α(N) per link delay
    N in control ticks) is frozen for ONE delay: ``delay_steps`` (the vehicle's measured camera-to-command
    delay; default the tuning's ``nominal_delay_steps``); the artifact's α is ``alpha_by_delay_steps[N]``
    and its provenance records the table and the N used.
    """
    tuned_path = Path(tuned_path)
    try:
        tuned = json.loads(tuned_path.read_text())
    except FileNotFoundError:
        raise ArtifactError(f"{tuned_path}: tuned params file does not exist") from None
    except json.JSONDecodeError as e:
        raise ArtifactError(f"{tuned_path}: not valid JSON ({e})") from None
    if not isinstance(tuned, dict):
        raise ArtifactError(f"{tuned_path}: expected a JSON object")
    known = {"law", "control", "rate_hz", "vehicle", "metrics", "provenance", "limits", "hover_thrust_norm",
             "alpha_model", "method", "objective", "camera"}
    unknown = sorted(set(tuned) - known)
    if unknown:
        raise ArtifactError(f"{tuned_path}: key {unknown[0]!r} is unknown (known: {', '.join(sorted(known))})")
    for k in ("law", "control", "rate_hz", "vehicle"):
        if k not in tuned:
            raise ArtifactError(f"{tuned_path}: key {k!r} is missing")
    try:
        law = law_from_dict(tuned["law"])
    except ConfigError as e:
        raise ArtifactError(f"{tuned_path}: {e}") from None
    am = tuned.get("alpha_model")
    alpha_info = None
    if isinstance(am, dict) and am.get("mode") == "delay":
        table = [float(a) for a in am.get("alpha_by_delay_steps", [])]
        n = int(am.get("nominal_delay_steps", 0)) if delay_steps is None else int(delay_steps)
        if not 0 <= n < len(table):
            raise ArtifactError(f"{tuned_path}: delay_steps = {n}: the alpha(N) table covers 0..{len(table) - 1}")
        law = law_from_dict({"alpha": table[n]}, base=law)
        alpha_info = {"mode": "delay", "c": am.get("c"), "delay_steps": n, "alpha_by_delay_steps": table}
    elif delay_steps is not None:
        raise ArtifactError(f"{tuned_path}: --delay-steps {delay_steps} given but the tuning used one constant alpha")
    hover = hover_thrust_norm if hover_thrust_norm is not None else tuned.get("hover_thrust_norm", 0.5)
    veh = vehicle_block(tuned["vehicle"], hover_thrust_norm=hover)
    prov = dict(tuned.get("provenance") or {})
    prov.setdefault("config_hash", hashlib.sha256(canonical_json(tuned["law"])).hexdigest()[:16])
    prov.setdefault("git_rev", "unknown")
    prov["frozen_from"] = str(tuned_path)
    if alpha_info is not None:
        prov["alpha_model"] = alpha_info
    if tuned.get("method"):
        prov["tuning_method"] = tuned["method"]
    prov["frozen_git_rev"] = git_rev()
    prov["frozen_at"] = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
    lim = dict(tuned.get("limits") or {})
    lim.update(limits or {})
    art = build_artifact(law, control=tuned["control"], rate_hz=tuned["rate_hz"], vehicle=veh, limits=lim,
                         metrics=tuned.get("metrics") or {}, provenance=prov, camera=tuned.get("camera"))
    write_artifact(art, out)
    log.info("froze %s -> %s (sha256 %s)", tuned_path, out, art.sha256[:12])
    return art


def provisional_tuned(*, control: str = "thrust", rate_hz: float = 100.0, vehicle: str = "ardrone",
                      delay_steps: int = 4, drag_per_s: float = 0.0, alpha: float | None = None,
                      note: str = "") -> dict:
    """A ``tuned_params.json`` object from LawConfig defaults with α from :func:`diffscale.theory.alpha_prediction`.

    PROVISIONAL: stands in for the tuning job's output until it exists (its provenance says so).
    """
    from diffscale.config import VEHICLE_PRESETS
    from diffscale.theory import alpha_prediction
    m = VEHICLE_PRESETS[vehicle].mass_kg
    a_theory = float(alpha_prediction(mass_kg=m if control == "thrust" else 1.0, ts_s=1.0 / rate_hz,
                                      delay_steps=delay_steps, drag_per_s=drag_per_s, mode=control))
    law = to_dict(LawConfig())
    law["alpha"] = float(alpha) if alpha is not None else a_theory
    return {"law": law, "control": control, "rate_hz": float(rate_hz), "vehicle": vehicle, "metrics": {},
            "provenance": {"git_rev": git_rev(), "config_hash": hashlib.sha256(canonical_json(law)).hexdigest()[:16],
                           "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
                           "provisional": True,
                           "source": ("PROVISIONAL: LawConfig defaults, alpha = "
                                      + (f"{alpha} ({note})" if alpha is not None else
                                         f"diffscale.theory.alpha_prediction(mass_kg={m}, ts_s={1.0 / rate_hz}, "
                                         f"delay_steps={delay_steps}, drag_per_s={drag_per_s}, mode={control!r})")
                                      + "; the tuning job (sweeps/tune_thresholds.py) re-freezes this"),
                           "alpha_theory": a_theory}}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m deploy.freeze", description=__doc__.split("\n\n")[0])
    ap.add_argument("tuned", nargs="?", help="tuned_params.json from the tuning job")
    ap.add_argument("--out", help="artifact path to write (e.g. estimator.json)")
    ap.add_argument("--hover-thrust-norm", type=float, default=None,
                    help="normalized hover thrust 0..1 (MAVLink thrust mapping); default: tuned file or 0.5")
    ap.add_argument("--limits", default=None, help="JSON object of limit overrides, e.g. '{\"geofence_radius_m\": 2}'")
    ap.add_argument("--write-provisional", metavar="TUNED_JSON", default=None,
                    help="write a PROVISIONAL tuned_params.json (defaults + theory α) and exit")
    ap.add_argument("--control", default="thrust", choices=("thrust", "velocity"))
    ap.add_argument("--rate-hz", type=float, default=100.0)
    ap.add_argument("--vehicle", default="ardrone")
    ap.add_argument("--delay-steps", type=int, default=None,
                    help="the vehicle's VO-to-command delay in control ticks: picks α(N) of a delay-aware "
                         "tuning (default: its nominal delay); provisional: theory α at this delay (default 4)")
    ap.add_argument("--alpha", type=float, default=None, help="provisional: use this α instead of theory")
    ap.add_argument("--alpha-note", default="", help="provisional: where --alpha came from")
    ap.add_argument("--metrics", default=None, help="provisional: JSON file of metrics to embed")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        if args.write_provisional:
            obj = provisional_tuned(control=args.control, rate_hz=args.rate_hz, vehicle=args.vehicle,
                                    delay_steps=4 if args.delay_steps is None else args.delay_steps,
                                    alpha=args.alpha, note=args.alpha_note)
            if args.metrics:
                obj["metrics"] = json.loads(Path(args.metrics).read_text())
            p = Path(args.write_provisional)
            p.parent.mkdir(parents=True, exist_ok=True)
            p.write_text(json.dumps(obj, indent=2, sort_keys=True) + "\n")
            log.info("wrote provisional %s (alpha %.4g)", p, obj["law"]["alpha"])
            return 0
        if not args.tuned or not args.out:
            ap.error("give TUNED_JSON and --out (or --write-provisional)")
        freeze(args.tuned, args.out, hover_thrust_norm=args.hover_thrust_norm,
               limits=json.loads(args.limits) if args.limits else None, delay_steps=args.delay_steps)
    except (ArtifactError, json.JSONDecodeError) as e:
        log.error("%s", e)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
