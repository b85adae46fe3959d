"""The frozen estimator artifact: schema, freeze, canonical checksum, load + validation.

An artifact is one JSON object::

    {"schema": "diffscale.estimator", "schema_version": 1,
     "law": {...every LawConfig field...}, "units": {...unit of every law field...},
     "control": "thrust" | "velocity", "rate_hz": 100.0,
     "vehicle": {"name", "mass_kg", "mass_class", "max_thrust_n", "max_tilt_rad", "hover_thrust_norm"},
     "limits": {...failsafe limits and output clamps, see LIMIT_SPECS...},
     "camera": {"rate_hz": 30.0, "latency_s": 0.05},    (optional: the camera the law was tuned for)
     "metrics": {...held-out metrics of the tuning job...},
     "provenance": {"git_rev", "config_hash", "created", "source", ...},
     "sha256": "<hex digest of the canonical JSON of everything above>"}

The canonical JSON is ``json.dumps(obj_without_sha256, sort_keys=True, separators=(",", ":"),
ensure_ascii=True, allow_nan=False)`` encoded as UTF-8. :func:`load_artifact` refuses (raises
:class:`ArtifactError` naming the problem) on a wrong schema, a wrong version, a bad checksum, a
missing/unknown key, a wrong type or an out-of-range value; it never returns a half-valid object.

The ``camera`` block (frame rate and capture-to-companion latency the study tuned for: ``vo_rate_hz``
and ``delay_steps = round(latency_s * rate_hz)``) is optional: artifacts frozen before it existed
load with ``camera = None`` ("unknown"), and the preflight then warns instead of refusing.
"""
from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

from diffscale.config import VEHICLE_PRESETS, ConfigError, LawConfig, law_from_dict, to_dict

SCHEMA = "diffscale.estimator"
SCHEMA_VERSION = 1
G = 9.81

# mass classes (kg, lower bound inclusive): an artifact tuned for one class must not fly another
MASS_CLASSES = (("micro", 0.0, 0.25), ("small", 0.25, 1.0), ("medium", 1.0, 5.0), ("large", 5.0, math.inf))


class ArtifactError(ValueError):
    """The artifact is unreadable, corrupted, of another schema/version, or does not fit the vehicle."""


def mass_class(mass_kg: float) -> str:
    """Mass class name of a vehicle of ``mass_kg`` kilograms (see :data:`MASS_CLASSES`)."""
    for name, lo, hi in MASS_CLASSES:
        if lo <= mass_kg < hi:
            return name
    raise ArtifactError(f"mass_kg = {mass_kg!r}: expected a positive mass")


def law_units(control: str) -> dict:
    """Unit of every :class:`LawConfig` field for ``control`` mode (``VO`` = one VO length unit)."""
    if control == "thrust":
        k = "N*s/VO"           # K maps VO velocity (VO/s) to thrust offset (N)
        d = "m/s^2"            # eq. 25: mean |u| / m
        alpha = "N*s/m"        # K_cr per unit λ (λ in m/VO)
    else:
        k = "1/s*m/VO"         # K maps VO height error (VO) to vertical velocity (m/s)
        d = "m/s"              # eq. 28: mean |u|
        alpha = "1/s"
    return {"d_thr": d, "p_gain": "1", "alpha": alpha, "k0": k, "decrease_rate_per_s": "1/s",
            "window_samples": "samples", "n_windows": "1", "n_windows_stable": "1", "max_step_ratio": "1",
            "k_up_weight": "1", "noise_floor_gain": "1", "noise_bias_gain": "1", "noise_bias_alpha_gain": "1",
            "noise_bias_quad": "1", "noise_bias_quad_alpha_gain": "1", "noise_ratio_max": "1", "fall_boost": "1", "detector": "-",
            "step2": "-", "stable_check": "-", "stable_fraction": "1", "k_max": k, "timeout_s": "s", "xy_kp_per_s2": "1/s^2", "xy_kd_per_s": "1/s",
            "rtf_z_kp_per_s2": "1/s^2", "rtf_z_kd_per_s": "1/s", "rtf_z_kp_vel_per_s": "1/s",
            "rtf_settle_s": "s"}


# name -> (unit, low, high, default). Ranges are inclusive; None = unbounded.
LIMIT_SPECS: dict[str, tuple] = {
    "max_tilt_rad": ("rad", 0.02, 0.8, 0.35),          # clamp of the commanded roll/pitch
    "u_z_max": ("N|m/s", 0.0, None, None),             # clamp of |u_z| (thrust offset N, or m/s); None = law's
    "k_max": ("same as k0", 0.0, None, 1e4),           # clamp of the adaptive gain
    "scale_min": ("m/VO", 1e-3, None, 0.05),           # clamp of λ' and λ̂
    "scale_max": ("m/VO", 1e-3, None, 50.0),
    "vo_lost_s": ("s", 0.0, 10.0, 0.3),                # VO invalid this long -> level hold
    "level_hold_s": ("s", 0.0, 30.0, 2.0),             # level hold this long without VO -> land
    "link_lost_s": ("s", 0.05, 30.0, 1.0),             # no autopilot heartbeat this long -> land
    "osc_amp_limit_m": ("m", 0.01, 5.0, 0.5),          # K/α_0-scaled vertical oscillation amplitude -> abort
    "geofence_radius_m": ("m", 0.1, 1e4, 3.0),         # horizontal distance from the RTF hold point (RTF only)
    "geofence_height_m": ("m", 0.1, 1e4, 1.5),         # vertical distance from the RTF hold point (RTF only)
    "min_vo_points": ("count", 0, None, 20),           # preflight: VO map points required
}


@dataclass(frozen=True)
class Artifact:
    """A validated estimator artifact (build with :func:`load_artifact` or :func:`build_artifact`)."""
    law: LawConfig
    control: str
    rate_hz: float
    vehicle: dict
    limits: dict
    metrics: dict = field(default_factory=dict)
    provenance: dict = field(default_factory=dict)
    sha256: str = ""
    path: str = ""
    camera: dict | None = None

    @property
    def dt_s(self) -> float:
        return 1.0 / self.rate_hz

    def to_json_obj(self) -> dict:
        """The artifact as a JSON object, checksum included."""
        obj = _body(self.law, self.control, self.rate_hz, self.vehicle, self.limits, self.metrics, self.provenance,
                    self.camera)
        obj["sha256"] = checksum(obj)
        return obj


def canonical_json(obj: Mapping) -> bytes:
    """The canonical byte string the checksum covers (sorted keys, no whitespace, no NaN)."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=False).encode()


def checksum(obj: Mapping) -> str:
    """sha256 hex digest of the canonical JSON of ``obj`` without its ``sha256`` key."""
    return hashlib.sha256(canonical_json({k: v for k, v in obj.items() if k != "sha256"})).hexdigest()


#: law parameters added after artifacts were first frozen, with the value every older artifact's law used
#: (an artifact without the key was frozen before the parameter existed and flies as it always did)
#: law parameters that are names, not numbers (LawConfig validates the choice)
LAW_CHOICES = ("detector", "step2", "stable_check")
LAW_ADDED_LATER = {"k_up_weight": 0.5, "noise_floor_gain": 0.0, "noise_bias_gain": 0.0, "fall_boost": 0.0,
                   "detector": "mean_abs", "noise_bias_alpha_gain": 0.0, "noise_bias_quad": 0.0, "step2": "decrease",
                   "stable_check": "window", "noise_bias_quad_alpha_gain": 0.0,
                   "noise_ratio_max": 0.0, "stable_fraction": 1.0}


def _body(law: LawConfig, control, rate_hz, vehicle, limits, metrics, provenance, camera=None) -> dict:
    # a law parameter added later is written only where it differs from what older artifacts flew with, so
    # they keep their checksum and round-trip (validate() reads the absent key as that value)
    law_d = {k: v for k, v in to_dict(law).items() if not (k in LAW_ADDED_LATER and v == LAW_ADDED_LATER[k])}
    units = {k: v for k, v in law_units(control).items() if k in law_d}
    obj = {"schema": SCHEMA, "schema_version": SCHEMA_VERSION, "law": law_d, "units": units,
           "control": control, "rate_hz": float(rate_hz), "vehicle": dict(vehicle), "limits": dict(limits),
           "metrics": dict(metrics), "provenance": dict(provenance)}
    if camera is not None:             # absent (not null) when unknown: old artifacts keep their checksum
        obj["camera"] = ({k: float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else v
                          for k, v in camera.items()} if isinstance(camera, Mapping) else camera)
    return obj


def vehicle_block(name: str, *, hover_thrust_norm: float = 0.5, mass_kg: float | None = None) -> dict:
    """The ``vehicle`` block from a preset name (mass, thrust and tilt limits) plus the hover thrust.

    ``hover_thrust_norm`` is the normalized collective thrust (0..1, MAVLink ``SET_ATTITUDE_TARGET``
    ``thrust``) at which the vehicle hovers (PX4 ``MPC_THR_HOVER``, ArduPilot ``MOT_THST_HOVER``).
    """
    if name not in VEHICLE_PRESETS:
        raise ArtifactError(f"vehicle = {name!r}: expected one of {sorted(VEHICLE_PRESETS)}")
    v = VEHICLE_PRESETS[name]
    m = float(v.mass_kg if mass_kg is None else mass_kg)
    return {"name": name, "mass_kg": m, "mass_class": mass_class(m), "max_thrust_n": 4 * v.max_thrust_per_rotor_n,
            "max_tilt_rad": float(v.max_tilt_rad), "hover_thrust_norm": float(hover_thrust_norm)}


def default_limits(vehicle: Mapping, law: LawConfig) -> dict:
    lim = {k: spec[3] for k, spec in LIMIT_SPECS.items()}
    lim["max_tilt_rad"] = float(min(lim["max_tilt_rad"], vehicle["max_tilt_rad"]))
    lim["k_max"] = float(law.k_max)
    lim["u_z_max"] = None
    return lim


def build_artifact(law: LawConfig, *, control: str, rate_hz: float, vehicle: Mapping, limits: Mapping | None = None,
                   metrics: Mapping | None = None, provenance: Mapping | None = None,
                   camera: Mapping | None = None) -> Artifact:
    """Validate the pieces and return an :class:`Artifact` (checksum filled in).

    ``camera``: ``{"rate_hz": frames/s, "latency_s": s}`` the law was tuned for, or None (unknown).
    """
    lim = default_limits(vehicle, law)
    lim.update(limits or {})
    obj = _body(law, control, rate_hz, vehicle, lim, metrics or {}, provenance or {}, camera)
    obj["sha256"] = checksum(obj)
    return validate(obj)


def write_artifact(art: Artifact, path: str | Path) -> Path:
    """Write ``art`` as indented JSON (atomically: temp file + rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(art.to_json_obj(), indent=2, sort_keys=True, allow_nan=False) + "\n")
    tmp.replace(path)
    return path


# --------------------------------------------------------------------------- validation

def _num(where: str, v: Any, lo=None, hi=None, *, integer: bool = False) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or (integer and not isinstance(v, int)):
        raise ArtifactError(f"{where} = {v!r}: expected {'an integer' if integer else 'a number'}")
    if not math.isfinite(v):
        raise ArtifactError(f"{where} = {v!r}: expected a finite number")
    if lo is not None and v < lo:
        raise ArtifactError(f"{where} = {v!r}: expected >= {lo}")
    if hi is not None and v > hi:
        raise ArtifactError(f"{where} = {v!r}: expected <= {hi}")
    return v


def validate(obj: Any, *, path: str = "") -> Artifact:
    """Check a parsed artifact object completely; return the :class:`Artifact` or raise ArtifactError."""
    src = f"{path}: " if path else ""
    try:
        return _validate(obj, path)
    except ConfigError as e:
        raise ArtifactError(f"{src}{e}") from None
    except ArtifactError as e:
        raise ArtifactError(f"{src}{e}") from None


def _validate(obj: Any, path: str) -> Artifact:
    if not isinstance(obj, Mapping):
        raise ArtifactError(f"artifact = {type(obj).__name__}: expected a JSON object")
    if obj.get("schema") != SCHEMA:
        raise ArtifactError(f"schema = {obj.get('schema')!r}: expected {SCHEMA!r}")
    ver = obj.get("schema_version")
    if ver != SCHEMA_VERSION:
        raise ArtifactError(f"schema_version = {ver!r}: this runtime reads version {SCHEMA_VERSION} only "
                            "(re-freeze the artifact with this checkout's `python -m deploy.freeze`)")
    expected = {"schema", "schema_version", "law", "units", "control", "rate_hz", "vehicle", "limits", "metrics",
                "provenance", "sha256"}
    missing = sorted(expected - set(obj))
    expected.add("camera")              # optional
    if missing:
        raise ArtifactError(f"key {missing[0]!r} is missing")
    unknown = sorted(set(obj) - expected)
    if unknown:
        raise ArtifactError(f"key {unknown[0]!r} is unknown (known: {', '.join(sorted(expected))})")
    digest = obj["sha256"]
    if not isinstance(digest, str) or checksum(obj) != digest:
        raise ArtifactError(f"sha256 = {digest!r} does not match the content (expected {checksum(obj)}): "
                            "the file was edited or corrupted after freezing; re-freeze it")
    control = obj["control"]
    if control not in ("thrust", "velocity"):
        raise ArtifactError(f"control = {control!r}: expected 'thrust' or 'velocity'")
    rate = _num("rate_hz", obj["rate_hz"], 1.0, 1000.0)
    law_raw = obj["law"]
    if not isinstance(law_raw, Mapping):
        raise ArtifactError(f"law = {law_raw!r}: expected a table")
    known = set(to_dict(LawConfig()))
    law_raw = {**LAW_ADDED_LATER, **law_raw}
    missing = sorted(known - set(law_raw))
    if missing:
        raise ArtifactError(f"law.{missing[0]} is missing (a frozen artifact lists every law parameter)")
    for k, v in law_raw.items():
        if k in ("window_samples", "n_windows", "n_windows_stable"):
            _num(f"law.{k}", v, 1, 100000, integer=True)
        elif k in known and k not in LAW_CHOICES:
            _num(f"law.{k}", v)
    law = law_from_dict(law_raw)
    units = {**{k: law_units(control)[k] for k in LAW_ADDED_LATER if k not in obj["law"]}, **obj["units"]}
    if units != law_units(control):
        bad = sorted(k for k in set(law_units(control)) | set(units)
                     if units.get(k) != law_units(control).get(k))
        raise ArtifactError(f"units.{bad[0]} = {units.get(bad[0])!r}: expected "
                            f"{law_units(control).get(bad[0])!r} for control = {control!r}")
    veh = obj["vehicle"]
    if not isinstance(veh, Mapping):
        raise ArtifactError(f"vehicle = {veh!r}: expected a table")
    vkeys = {"name", "mass_kg", "mass_class", "max_thrust_n", "max_tilt_rad", "hover_thrust_norm"}
    for k in sorted(vkeys - set(veh)):
        raise ArtifactError(f"vehicle.{k} is missing")
    for k in sorted(set(veh) - vkeys):
        raise ArtifactError(f"vehicle.{k} is unknown (known: {', '.join(sorted(vkeys))})")
    if not isinstance(veh["name"], str):
        raise ArtifactError(f"vehicle.name = {veh['name']!r}: expected a string")
    m = _num("vehicle.mass_kg", veh["mass_kg"], 1e-3, 1e3)
    if veh["mass_class"] != mass_class(m):
        raise ArtifactError(f"vehicle.mass_class = {veh['mass_class']!r}: a {m} kg vehicle is {mass_class(m)!r}")
    tmax = _num("vehicle.max_thrust_n", veh["max_thrust_n"], 0.0)
    if tmax <= m * G:
        raise ArtifactError(f"vehicle.max_thrust_n = {tmax!r}: cannot lift mass_kg = {m} ({m * G:.3f} N)")
    _num("vehicle.max_tilt_rad", veh["max_tilt_rad"], 0.02, 1.2)
    _num("vehicle.hover_thrust_norm", veh["hover_thrust_norm"], 0.05, 0.95)
    lim = obj["limits"]
    if not isinstance(lim, Mapping):
        raise ArtifactError(f"limits = {lim!r}: expected a table")
    _check_keys("limits", lim, LIMIT_SPECS)
    for k, (unit, lo, hi, _) in LIMIT_SPECS.items():
        if k == "u_z_max" and lim[k] is None:
            continue
        _num(f"limits.{k} [{unit}]", lim[k], lo, hi, integer=(k == "min_vo_points"))
    if lim["scale_min"] >= lim["scale_max"]:
        raise ArtifactError(f"limits.scale_min = {lim['scale_min']!r}: must be below scale_max ({lim['scale_max']})")
    if lim["max_tilt_rad"] > veh["max_tilt_rad"]:
        raise ArtifactError(f"limits.max_tilt_rad = {lim['max_tilt_rad']!r}: exceeds the vehicle's "
                            f"max_tilt_rad ({veh['max_tilt_rad']})")
    if lim["k_max"] > law.k_max:
        raise ArtifactError(f"limits.k_max = {lim['k_max']!r}: exceeds law.k_max ({law.k_max})")
    for k in ("metrics", "provenance"):
        if not isinstance(obj[k], Mapping):
            raise ArtifactError(f"{k} = {obj[k]!r}: expected a table")
    camera = _validate_camera(obj["camera"]) if "camera" in obj else None
    return Artifact(law=law, control=control, rate_hz=float(rate), vehicle=dict(veh), limits=dict(lim),
                    metrics=dict(obj["metrics"]), provenance=dict(obj["provenance"]), sha256=digest, path=path,
                    camera=camera)


def _check_keys(where: str, table: Mapping, known: Mapping) -> None:
    """The table holds exactly the ``known`` keys: the first missing, then the first unknown one is refused."""
    for k in sorted(set(known) - set(table)):
        raise ArtifactError(f"{where}.{k} is missing")
    for k in sorted(set(table) - set(known)):
        raise ArtifactError(f"{where}.{k} is unknown (known: {', '.join(sorted(known))})")


CAMERA_KEYS = {"rate_hz": ("frames/s", 1.0, 1000.0), "latency_s": ("s", 0.0, 1.0)}


def _validate_camera(cam: Any) -> dict:
    if not isinstance(cam, Mapping):
        raise ArtifactError(f"camera = {cam!r}: expected a table {{rate_hz, latency_s}}")
    _check_keys("camera", cam, CAMERA_KEYS)
    for k, (unit, lo, hi) in CAMERA_KEYS.items():
        _num(f"camera.{k} [{unit}]", cam[k], lo, hi)
    return {k: float(cam[k]) for k in CAMERA_KEYS}


def load_artifact(path: str | Path) -> Artifact:
    """Read and validate an artifact file; raises :class:`ArtifactError` naming the problem."""
    path = Path(path)
    if not path.is_file():
        raise ArtifactError(f"{path}: artifact file does not exist")
    try:
        obj = json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ArtifactError(f"{path}: not valid JSON ({e}); the file is corrupted or truncated") from None
    return validate(obj, path=str(path))


def boundary_alpha(art: Artifact) -> float:
    """``α_0(N)``: the fixed-gain stability boundary ``K_cr / λ`` at the artifact's delay (same unit as ``law.alpha``).

    A delay-aware calibration (``provenance.alpha_model.mode == "delay"``, written by ``deploy.freeze``) flies
    ``law.alpha = alpha_factor · α_0(N)``, so ``α_0(N) = law.alpha / alpha_factor``. Any other artifact (a constant
    α, hand-set or flight-fitted) carries no boundary of its own: ``law.alpha``.

    An oscillation that grows by itself needs ``K > K_cr = α_0 λ``, i.e. ``λ < K / α_0``: the flight's oscillation
    limit scales the VO amplitude by ``K / α_0`` while adapting (:attr:`deploy.runtime.Estimator.monitor_scale`),
    which is ≥ λ while the law's own oscillation grows and ≈ λ at its peak (K back at K_cr)."""
    am = art.provenance.get("alpha_model") if isinstance(art.provenance, Mapping) else None
    if isinstance(am, Mapping) and am.get("mode") == "delay":
        c = am.get("alpha_factor")
        if isinstance(c, (int, float)) and not isinstance(c, bool) and math.isfinite(c) and c > 0:
            return float(art.law.alpha) / float(c)
    return float(art.law.alpha)


#: preflight tolerance on the camera rate (relative); the latency may differ by at most one control tick
CAMERA_RATE_TOL = 0.05


def check_matches(art: Artifact, *, control: str, rate_hz: float, mass_kg: float | None = None,
                  camera_rate_hz: float | None = None, camera_latency_s: float | None = None) -> list:
    """Preflight: refuse an artifact whose control mode, rate, mass class or camera does not fit.

    The camera (frame rate, frames/s; capture-to-companion latency, s) must be within
    :data:`CAMERA_RATE_TOL` of the artifact's ``camera.rate_hz`` and within one control tick of its
    ``camera.latency_s``; an artifact with a camera block refuses a camera of unknown rate or latency
    (None). Returns warnings (an artifact without a camera block: the camera it was tuned for is unknown).
    """
    if art.control != control:
        raise ArtifactError(f"artifact control = {art.control!r} but the vehicle flies control = {control!r}")
    if abs(art.rate_hz - rate_hz) > 1e-6 * rate_hz:
        raise ArtifactError(f"artifact rate_hz = {art.rate_hz} but the control loop runs at {rate_hz} Hz "
                            "(the law's gains and α are rate-specific)")
    if mass_kg is not None and mass_class(mass_kg) != art.vehicle["mass_class"]:
        raise ArtifactError(f"artifact vehicle.mass_class = {art.vehicle['mass_class']!r} but this vehicle "
                            f"({mass_kg} kg) is {mass_class(mass_kg)!r}")
    return check_camera(art, camera_rate_hz=camera_rate_hz, camera_latency_s=camera_latency_s)


def check_camera(art: Artifact, *, camera_rate_hz: float | None, camera_latency_s: float | None) -> list:
    """The camera part of :func:`check_matches` (raises ArtifactError naming both values; returns warnings)."""
    have = "" if camera_rate_hz is None else f"{camera_rate_hz:g} fps"
    have += "" if camera_latency_s is None else f"{', ' if have else ''}{camera_latency_s * 1e3:g} ms latency"
    if art.camera is None:
        return [f"the artifact has no camera block: the camera rate and latency it was tuned for are unknown "
                f"(this camera: {have or 'unknown'}); re-freeze it from a tuning that records them"]
    want_r, want_l = art.camera["rate_hz"], art.camera["latency_s"]
    if camera_rate_hz is None or camera_latency_s is None:
        raise ArtifactError(f"the artifact was tuned for a {want_r:g} fps camera with {want_l * 1e3:g} ms latency "
                            "but this camera's rate and latency are not given (fly.py --camera-fps F "
                            "--camera-latency-ms L)")
    if abs(camera_rate_hz - want_r) > CAMERA_RATE_TOL * want_r:
        raise ArtifactError(f"camera {camera_rate_hz:g} fps but the artifact was tuned for {want_r:g} fps "
                            f"(tolerance {CAMERA_RATE_TOL:.0%}; the detector and α depend on the VO rate)")
    tick = 1.0 / art.rate_hz
    if abs(camera_latency_s - want_l) > tick + 1e-9:
        raise ArtifactError(f"camera latency {camera_latency_s * 1e3:g} ms but the artifact was tuned for "
                            f"{want_l * 1e3:g} ms (tolerance one control tick, {tick * 1e3:g} ms; α depends on "
                            "the delay)")
    return []
