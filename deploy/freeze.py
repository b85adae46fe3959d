"""Freeze ``tuned_params.json`` (the tuning job's output) into a versioned estimator artifact.

Usage::

    python -m deploy.freeze DIR/tuned_params.json --out estimator.json [--hover-thrust-norm 0.5] [--delay-steps N]
    # provisional input until the tuning job exists: LawConfig defaults + α from diffscale.theory
    python -m deploy.freeze --write-provisional DIR/tuned_params.json [--delay-steps 4]

``tuned_params.json`` is the tuned-parameters document of :mod:`diffscale.params` (read with
``read_tuned``, written with ``write_tuned``; its schema is in that module's docstring). Missing law fields
take the LawConfig defaults (the artifact lists every field explicitly).
"""
from __future__ import annotations

import dataclasses
import datetime as _dt
import hashlib
import json
import logging
import sys
from pathlib import Path

from diffscale.config import ConfigError, LawConfig, to_dict
from diffscale.io import git_rev
from diffscale.params import AlphaModel, TunedParams, alpha_for_delay, read_tuned, write_tuned

from deploy.artifact import ArtifactError, build_artifact, canonical_json, vehicle_block, write_artifact

log = logging.getLogger(__name__)


def freeze(tuned_path: str | Path, out: str | Path, *, hover_thrust_norm: float | None = None,
           limits: dict | None = None, delay_steps: int | None = None):
    """Read ``tuned_path`` (:func:`diffscale.params.read_tuned`), write the artifact to ``out``; returns the
    :class:`Artifact`.

    A tuning output with a delay-aware calibration (``alpha_model.mode == "delay"``: α(N) per link delay
    N in control ticks) is frozen for ONE delay: ``delay_steps`` (the vehicle's measured camera-to-command
    delay; default the tuning's ``nominal_delay_steps``); the artifact's α is ``alpha_by_delay_steps[N]``
    and its provenance records the table, the ``alpha_factor`` and the N used. The document's ``camera``
    block (the camera the law was tuned for) goes into the artifact; frozen for another delay than the
    nominal one, its ``latency_s`` becomes ``N / rate_hz`` (the tuned block is kept in the provenance).
    The vehicle block's mass is the tuned scenario's (preset + ``vehicle_overrides``).
    """
    tuned_path = Path(tuned_path)
    try:
        tp = read_tuned(tuned_path)
    except ConfigError as e:
        raise ArtifactError(str(e)) from None
    law = tp.law
    am = tp.alpha_model
    alpha_info = None
    camera = tp.camera
    if am is not None and am.mode == "delay":
        n = am.nominal_delay_steps if delay_steps is None else int(delay_steps)
        try:
            law = dataclasses.replace(law, alpha=alpha_for_delay(tp, n))
        except ConfigError as e:
            raise ArtifactError(f"{tuned_path}: {e}") from None
        alpha_info = {"mode": "delay", "alpha_factor": am.alpha_factor, "delay_steps": n,
                      "alpha_by_delay_steps": list(am.alpha_by_delay_steps)}
        if camera is not None and n != am.nominal_delay_steps:
            camera = {"rate_hz": camera["rate_hz"], "latency_s": n / tp.rate_hz}
    elif delay_steps is not None:
        raise ArtifactError(f"{tuned_path}: --delay-steps {delay_steps} given but the tuning used one constant alpha")
    hover = hover_thrust_norm if hover_thrust_norm is not None else (tp.hover_thrust_norm or 0.5)
    veh = vehicle_block(tp.vehicle, hover_thrust_norm=hover, mass_kg=tp.vehicle_config().mass_kg)
    prov = dict(tp.provenance)
    prov["frozen_from"] = str(tuned_path)
    if alpha_info is not None:
        prov["alpha_model"] = alpha_info
    if camera != tp.camera:
        prov["camera_tuned"] = tp.camera
    if tp.method:
        prov["tuning_method"] = tp.method
    prov["frozen_git_rev"] = git_rev()
    prov["frozen_at"] = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
    lim = dict(tp.limits or {})
    lim.update(limits or {})
    art = build_artifact(law, control=tp.control, rate_hz=tp.rate_hz, vehicle=veh, limits=lim,
                         metrics=tp.metrics, provenance=prov, camera=camera)
    write_artifact(art, out)
    log.info("froze %s -> %s (sha256 %s)", tuned_path, out, art.sha256[:12])
    return art


def provisional_tuned(*, control: str = "thrust", rate_hz: float = 100.0, vehicle: str = "ardrone",
                      delay_steps: int = 4, drag_per_s: float = 0.0, alpha: float | None = None,
                      note: str = "", metrics: dict | None = None) -> TunedParams:
    """A tuned-parameters document from LawConfig defaults with α from :func:`diffscale.theory.alpha_prediction`
    (one constant α; write it with :func:`diffscale.params.write_tuned`).

    PROVISIONAL: stands in for the tuning job's output until it exists (its provenance says so).
    """
    from diffscale.config import VEHICLE_PRESETS
    from diffscale.theory import alpha_prediction
    m = VEHICLE_PRESETS[vehicle].mass_kg
    a_theory = float(alpha_prediction(mass_kg=m if control == "thrust" else 1.0, ts_s=1.0 / rate_hz,
                                      delay_steps=delay_steps, drag_per_s=drag_per_s, mode=control))
    law = dataclasses.replace(LawConfig(), alpha=float(alpha) if alpha is not None else a_theory)
    return TunedParams(
        law=law, control=control, rate_hz=float(rate_hz), vehicle=vehicle, metrics=metrics or {},
        alpha_model=AlphaModel(mode="constant", nominal_delay_steps=int(delay_steps)),
        provenance={"git_rev": git_rev(), "config_hash": hashlib.sha256(canonical_json(to_dict(law))).hexdigest()[:16],
                    "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
                    "provisional": True,
                    "source": ("PROVISIONAL: LawConfig defaults, alpha = "
                               + (f"{alpha} ({note})" if alpha is not None else
                                  f"diffscale.theory.alpha_prediction(mass_kg={m}, ts_s={1.0 / rate_hz}, "
                                  f"delay_steps={delay_steps}, drag_per_s={drag_per_s}, mode={control!r})")
                               + "; the tuning job (sweeps/tune_thresholds.py) re-freezes this"),
                    "alpha_theory": a_theory})


def _json_object(where: str, text: str) -> dict:
    try:
        obj = json.loads(text)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ConfigError(f"{where}: not valid JSON ({e})") from None
    if not isinstance(obj, dict):
        raise ConfigError(f"{where} = {obj!r}: expected a JSON object")
    return obj


def _metrics_file(path: str) -> dict:
    try:
        text = Path(path).read_bytes().decode()
    except OSError as e:
        raise ConfigError(f"--metrics = {path!r}: cannot read it ({e.strerror})") from None
    except UnicodeDecodeError:
        raise ConfigError(f"--metrics = {path!r}: not a text (JSON) file") from None
    return _json_object(f"--metrics = {path!r}", text)


def _out_path(path: str | None) -> None:
    if path is not None and Path(path).is_dir():
        raise ConfigError(f"--out = {path!r}: is a folder (give the artifact's file name)")


def main(argv=None) -> int:
    from diffscale import cli
    from diffscale.config import VEHICLE_PRESETS
    ap = cli.ArgumentParser(prog="python -m deploy.freeze",
                            description="Freeze tuned_params.json (the tuning job's output, diffscale.params) into "
                                        "a versioned, checksummed estimator artifact for deploy/fly.py.")
    ap.add_argument("tuned", nargs="?", help="tuned_params.json from the tuning job")
    ap.add_argument("--out", help="artifact path to write (e.g. estimator.json)")
    ap.add_argument("--hover-thrust-norm", type=cli.number(0.05, 0.95), default=None,
                    help="normalized hover thrust 0.05..0.95 (MAVLink thrust mapping); default: tuned file or 0.5")
    ap.add_argument("--limits", default=None, help="JSON object of limit overrides, e.g. '{\"geofence_radius_m\": 2}'")
    ap.add_argument("--write-provisional", metavar="TUNED_JSON", default=None,
                    help="write a PROVISIONAL tuned_params.json (defaults + theory α) and exit")
    ap.add_argument("--control", default="thrust", choices=("thrust", "velocity"),
                    help="provisional: the control mode the law is for")
    ap.add_argument("--rate-hz", type=cli.number(0, 1000, lo_open=True), default=100.0,
                    help="provisional: control rate, Hz")
    ap.add_argument("--vehicle", default="ardrone", choices=sorted(VEHICLE_PRESETS),
                    help="provisional: vehicle preset (diffscale.config)")
    ap.add_argument("--delay-steps", type=cli.count(0, 64), default=None,
                    help="the vehicle's VO-to-command delay in control ticks: picks α(N) of a delay-aware "
                         "tuning (default: its nominal delay); provisional: theory α at this delay (default 4)")
    ap.add_argument("--alpha", type=cli.number(0, lo_open=True), default=None,
                    help="provisional: use this α instead of theory")
    ap.add_argument("--alpha-note", default="", help="provisional: where --alpha came from (default: none)")
    ap.add_argument("--metrics", default=None, help="provisional: JSON file of metrics to embed")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:                                   # every input is read and checked before anything is written
        if args.write_provisional:
            _out_path(args.write_provisional)
            tp = provisional_tuned(control=args.control, rate_hz=args.rate_hz, vehicle=args.vehicle,
                                    delay_steps=4 if args.delay_steps is None else args.delay_steps,
                                    alpha=args.alpha, note=args.alpha_note,
                                    metrics=_metrics_file(args.metrics) if args.metrics else None)
            p = write_tuned(args.write_provisional, tp)
            log.info("wrote provisional %s (alpha %.4g)", p, tp.law.alpha)
            return 0
        if not args.tuned or not args.out:
            ap.error("give TUNED_JSON and --out (or --write-provisional)")
        _out_path(args.out)
        freeze(args.tuned, args.out, hover_thrust_norm=args.hover_thrust_norm,
               limits=_json_object("--limits", args.limits) if args.limits else None, delay_steps=args.delay_steps)
    except (ArtifactError, ConfigError) as e:
        return cli.fail(str(e))
    return 0


if __name__ == "__main__":
    sys.exit(main())
