"""The tuned-parameters document (``tuned_params.json``): one type, one reader, one writer.

Everything that flows between tuning (``diffscale.tune``), Monte-Carlo evaluation
(``diffscale.montecarlo``, ``sweeps/monte_carlo.py --params``), freezing (``deploy.freeze``) and the SITL α
calibration (``deploy.calibrate_alpha``) is a :class:`TunedParams`; files are read only by
:func:`read_tuned` and written only by :func:`write_tuned`. numpy only (``deploy/`` imports it on the drone).

The document (JSON object; units in the names)::

    {"schema": "diffscale.tuned_params", "schema_version": 1,
     "law": {LawConfig fields},                 law.alpha = α (K_cr per unit scale) at nominal_delay_steps
     "control": "thrust" | "velocity", "rate_hz": 100.0 (control / VO-tick rate, Hz),
     "vehicle": "ardrone",                      a config.VEHICLE_PRESETS name
     "camera": {"rate_hz": 30.0, "latency_s": 0.04},            optional: the camera the law was tuned for
                                                (frames/s; capture-to-command latency = nominal delay / rate_hz, s)
     "alpha_model": {"mode": "delay",           optional; absent = one constant α = law.alpha
                     "alpha_factor": 1.02,      the tuned dimensionless multiplier (1)
                     "fixed_gain_alpha_by_delay_steps": [α_0(0), α_0(1), ...],   fixed-gain K_cr/λ per delay N
                     "alpha_by_delay_steps": [α(0), α(1), ...],  α(N) = alpha_factor · α_0(N)
                     "nominal_delay_steps": 4, "note": "..."}
                    | {"mode": "constant", "nominal_delay_steps": 4},
     "scenario": {ScenarioConfig.to_dict()},    optional: the resolved scenario (vehicle profile incl.
                                                vehicle_overrides) it was tuned on
     "metrics": {...}, "provenance": {"git_rev", "config_hash", "created", ...},
     optional "method", "objective" (strings), "limits" ({name: number}), "hover_thrust_norm" (0..1)}

Documents written before this module (no ``schema``) read as version 1; their ``alpha_model.c`` is the
``alpha_factor``, and their ``alpha_model`` may lack the fixed-gain table (an α_theory-based tuning).
Every error is a :class:`~diffscale.config.ConfigError` of one line naming the file, the key and the value.

``alpha`` is only ever the scale coefficient α (eq. 22: ``K_cr = α λ``); its multiplier is ``alpha_factor``.
"""
from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from . import law as L
from .config import (VEHICLE_PRESETS, ConfigError, LawConfig, ScenarioConfig, VehicleConfig, law_from_dict,
                     scenarios_from_dict, to_dict)

SCHEMA = "diffscale.tuned_params"
SCHEMA_VERSION = 1
ALPHA_MODES = ("delay", "constant")
KEYS = ("schema", "schema_version", "law", "control", "rate_hz", "vehicle", "camera", "alpha_model", "scenario",
        "metrics", "provenance", "method", "objective", "limits", "hover_thrust_norm")
REQUIRED = ("law", "control", "rate_hz", "vehicle", "provenance")
PROVENANCE_REQUIRED = ("git_rev", "config_hash", "created")
CAMERA_KEYS = ("rate_hz", "latency_s")
ALPHA_MODEL_KEYS = ("mode", "alpha_factor", "alpha_by_delay_steps", "fixed_gain_alpha_by_delay_steps",
                    "nominal_delay_steps", "note")
DELAY_NOTE = ("alpha(N) = alpha_factor * alpha_0(N) for a measured camera-to-command delay of N control ticks "
              "(alpha_by_delay_steps[N]); alpha_0(N) = fixed_gain_alpha_by_delay_steps[N], the fixed-gain "
              "K_cr/lambda of the tuned scenario's closed loop (diffscale.twin); law.alpha = "
              "alpha(nominal_delay_steps), for a runtime with one constant alpha")
_REL_TOL = 1e-9


def _number(where: str, v: Any, *, lo: float | None = None, lo_open: bool = False, hi: float | None = None,
            hi_open: bool = False) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
        raise ConfigError(f"{where} = {v!r}: expected a number")
    v = float(v)
    if not math.isfinite(v):
        raise ConfigError(f"{where} = {v!r}: expected a finite number")
    if lo is not None and (v <= lo if lo_open else v < lo):
        raise ConfigError(f"{where} = {v!r}: expected {'>' if lo_open else '>='} {lo}")
    if hi is not None and (v >= hi if hi_open else v > hi):
        raise ConfigError(f"{where} = {v!r}: expected {'<' if hi_open else '<='} {hi}")
    return v


def _integer(where: str, v: Any, *, lo: int = 0) -> int:
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
        raise ConfigError(f"{where} = {v!r}: expected an integer")
    if v < lo:
        raise ConfigError(f"{where} = {v!r}: expected >= {lo}")
    return int(v)


def _table(where: str, v: Any) -> tuple:
    if isinstance(v, np.ndarray):
        v = v.tolist()
    if not isinstance(v, (list, tuple)) or not v:
        raise ConfigError(f"{where} = {v!r}: expected a non-empty list of numbers (one per delay 0, 1, ...)")
    return tuple(_number(f"{where}[{i}]", x, lo=0.0, lo_open=True) for i, x in enumerate(v))


def _plain(obj: Any, where: str) -> Any:
    """JSON-plain copy (tuples → lists, numpy scalars → Python, non-finite floats → None)."""
    if isinstance(obj, Mapping):
        return {str(k): _plain(v, where) for k, v in obj.items()}
    if isinstance(obj, (list, tuple, np.ndarray)):
        return [_plain(v, where) for v in (obj.tolist() if isinstance(obj, np.ndarray) else obj)]
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        return float(obj) if math.isfinite(obj) else None
    if obj is None or isinstance(obj, str):
        return obj
    if isinstance(obj, Path):
        return str(obj)
    raise ConfigError(f"{where} = {obj!r}: not JSON data ({type(obj).__name__})")


@dataclass(frozen=True)
class AlphaModel:
    """How α depends on the camera-to-command delay ``N`` (control ticks).

    ``mode = "delay"``: ``α(N) = alpha_factor · α_0(N)`` with ``α_0 = fixed_gain_alpha_by_delay_steps``
    (may be empty for documents of an α_theory-based tuning), tabulated in ``alpha_by_delay_steps``.
    ``mode = "constant"``: one α (``law.alpha``) for every delay; only ``nominal_delay_steps`` may be given.
    Build a delay model with :meth:`delay`.
    """
    mode: str
    alpha_factor: float | None = None
    alpha_by_delay_steps: tuple = ()
    fixed_gain_alpha_by_delay_steps: tuple = ()
    nominal_delay_steps: int | None = None
    note: str = ""

    def __post_init__(self):
        w = "alpha_model"
        if self.mode not in ALPHA_MODES:
            raise ConfigError(f"{w}.mode = {self.mode!r}: expected one of {list(ALPHA_MODES)}")
        if self.nominal_delay_steps is not None:
            object.__setattr__(self, "nominal_delay_steps", _integer(f"{w}.nominal_delay_steps",
                                                                     self.nominal_delay_steps))
        if not isinstance(self.note, str):
            raise ConfigError(f"{w}.note = {self.note!r}: expected a string")
        if self.mode == "constant":
            for k in ("alpha_factor", "alpha_by_delay_steps", "fixed_gain_alpha_by_delay_steps"):
                if getattr(self, k) not in (None, ()):
                    raise ConfigError(f"{w}.{k} = {getattr(self, k)!r}: not used by mode 'constant' (one alpha = "
                                      "law.alpha)")
            return
        object.__setattr__(self, "alpha_factor", _number(f"{w}.alpha_factor", self.alpha_factor, lo=0.0,
                                                         lo_open=True))
        tab = _table(f"{w}.alpha_by_delay_steps", self.alpha_by_delay_steps)
        object.__setattr__(self, "alpha_by_delay_steps", tab)
        if self.fixed_gain_alpha_by_delay_steps not in (None, (), []):
            fixed = _table(f"{w}.fixed_gain_alpha_by_delay_steps", self.fixed_gain_alpha_by_delay_steps)
            if len(fixed) != len(tab):
                raise ConfigError(f"{w}.fixed_gain_alpha_by_delay_steps = {list(fixed)!r}: {len(fixed)} values, "
                                  f"expected {len(tab)} (one per alpha_by_delay_steps entry)")
            for n, (a, a0) in enumerate(zip(tab, fixed)):
                if not math.isclose(a, self.alpha_factor * a0, rel_tol=_REL_TOL):
                    raise ConfigError(f"{w}.alpha_by_delay_steps[{n}] = {a!r}: expected alpha_factor * "
                                      f"fixed_gain_alpha_by_delay_steps[{n}] = {self.alpha_factor * a0!r}")
            object.__setattr__(self, "fixed_gain_alpha_by_delay_steps", fixed)
        else:
            object.__setattr__(self, "fixed_gain_alpha_by_delay_steps", ())
        if self.nominal_delay_steps is None:
            raise ConfigError(f"{w}.nominal_delay_steps is missing (the delay whose alpha is law.alpha)")
        if self.nominal_delay_steps >= len(tab):
            raise ConfigError(f"{w}.nominal_delay_steps = {self.nominal_delay_steps!r}: the alpha(N) table covers "
                              f"0..{len(tab) - 1}")

    @classmethod
    def delay(cls, alpha_factor: float, fixed_gain_alpha_by_delay_steps, nominal_delay_steps: int,
              note: str = DELAY_NOTE) -> "AlphaModel":
        """The delay model ``α(N) = alpha_factor · α_0(N)`` (the table is computed here)."""
        fixed = tuple(float(a) for a in np.asarray(fixed_gain_alpha_by_delay_steps, float))
        return cls(mode="delay", alpha_factor=float(alpha_factor),
                   alpha_by_delay_steps=tuple(float(alpha_factor) * a for a in fixed),
                   fixed_gain_alpha_by_delay_steps=fixed, nominal_delay_steps=int(nominal_delay_steps), note=note)

    def to_json(self) -> dict:
        d = {"mode": self.mode}
        if self.mode == "delay":
            d.update(alpha_factor=self.alpha_factor, alpha_by_delay_steps=list(self.alpha_by_delay_steps))
            if self.fixed_gain_alpha_by_delay_steps:
                d["fixed_gain_alpha_by_delay_steps"] = list(self.fixed_gain_alpha_by_delay_steps)
        if self.nominal_delay_steps is not None:
            d["nominal_delay_steps"] = self.nominal_delay_steps
        if self.note:
            d["note"] = self.note
        return d


@dataclass(frozen=True)
class TunedParams:
    """A validated tuned-parameters document (module docstring). Build one directly (it validates) or read
    it with :func:`read_tuned`; write it with :func:`write_tuned`."""
    law: LawConfig
    control: str
    rate_hz: float
    vehicle: str
    provenance: dict
    metrics: dict = field(default_factory=dict)
    camera: dict | None = None
    alpha_model: AlphaModel | None = None
    scenario: dict | None = None
    method: str | None = None
    objective: str | None = None
    limits: dict | None = None
    hover_thrust_norm: float | None = None

    def __post_init__(self):
        if not isinstance(self.law, LawConfig):
            raise ConfigError(f"law = {self.law!r}: expected a LawConfig")
        if self.control not in ("thrust", "velocity"):
            raise ConfigError(f"control = {self.control!r}: expected 'thrust' or 'velocity'")
        object.__setattr__(self, "rate_hz", _number("rate_hz", self.rate_hz, lo=0.0, lo_open=True))
        if not isinstance(self.vehicle, str) or self.vehicle not in VEHICLE_PRESETS:
            raise ConfigError(f"vehicle = {self.vehicle!r}: expected one of {sorted(VEHICLE_PRESETS)}")
        if not isinstance(self.provenance, Mapping):
            raise ConfigError(f"provenance = {self.provenance!r}: expected a table")
        for k in PROVENANCE_REQUIRED:
            if k not in self.provenance:
                raise ConfigError(f"provenance.{k} is missing (expected {', '.join(PROVENANCE_REQUIRED)})")
            if not isinstance(self.provenance[k], str):
                raise ConfigError(f"provenance.{k} = {self.provenance[k]!r}: expected a string")
        object.__setattr__(self, "provenance", _plain(self.provenance, "provenance"))
        if not isinstance(self.metrics, Mapping):
            raise ConfigError(f"metrics = {self.metrics!r}: expected a table")
        object.__setattr__(self, "metrics", _plain(self.metrics, "metrics"))
        if self.camera is not None:
            if not isinstance(self.camera, Mapping):
                raise ConfigError(f"camera = {self.camera!r}: expected a table {{rate_hz, latency_s}}")
            for k in sorted(set(self.camera) - set(CAMERA_KEYS)):
                raise ConfigError(f"camera.{k} = {self.camera[k]!r}: unknown key (known: {', '.join(CAMERA_KEYS)})")
            for k in CAMERA_KEYS:
                if k not in self.camera:
                    raise ConfigError(f"camera.{k} is missing")
            object.__setattr__(self, "camera", {
                "rate_hz": _number("camera.rate_hz", self.camera["rate_hz"], lo=0.0, lo_open=True),
                "latency_s": _number("camera.latency_s", self.camera["latency_s"], lo=0.0)})
        am = self.alpha_model
        if am is not None:
            if not isinstance(am, AlphaModel):
                raise ConfigError(f"alpha_model = {am!r}: expected an AlphaModel")
            if am.mode == "delay":
                want = am.alpha_by_delay_steps[am.nominal_delay_steps]
                if not math.isclose(self.law.alpha, want, rel_tol=1e-6):
                    raise ConfigError(f"law.alpha = {self.law.alpha!r}: expected alpha_model.alpha_by_delay_steps"
                                      f"[nominal_delay_steps = {am.nominal_delay_steps}] = {want!r}")
        if self.scenario is not None:
            if isinstance(self.scenario, ScenarioConfig):
                object.__setattr__(self, "scenario", self.scenario.to_dict())
            sc = _scenario_config(self.scenario)          # validates every key and value
            for k in ("control", "rate_hz", "vehicle"):
                if getattr(sc, k) != getattr(self, k):
                    raise ConfigError(f"scenario.{k} = {getattr(sc, k)!r}: expected {k} = {getattr(self, k)!r} "
                                      "(the document's own)")
            object.__setattr__(self, "scenario", _plain(self.scenario, "scenario"))
        for k in ("method", "objective"):
            v = getattr(self, k)
            if v is not None and not isinstance(v, str):
                raise ConfigError(f"{k} = {v!r}: expected a string")
        if self.limits is not None:
            if not isinstance(self.limits, Mapping):
                raise ConfigError(f"limits = {self.limits!r}: expected a table")
            for k, v in self.limits.items():
                if v is not None:
                    _number(f"limits.{k}", v)
            object.__setattr__(self, "limits", _plain(self.limits, "limits"))
        if self.hover_thrust_norm is not None:
            object.__setattr__(self, "hover_thrust_norm", _number("hover_thrust_norm", self.hover_thrust_norm,
                                                                  lo=0.0, lo_open=True, hi=1.0, hi_open=True))

    # ------------------------------------------------------------------ derived
    def scenario_config(self) -> ScenarioConfig | None:
        """The scenario it was tuned on (None for documents without one)."""
        return None if self.scenario is None else _scenario_config(self.scenario)

    def vehicle_config(self) -> VehicleConfig:
        """The vehicle profile: the scenario's (preset + ``vehicle_overrides``), else the preset."""
        sc = self.scenario_config()
        return VEHICLE_PRESETS[self.vehicle] if sc is None else sc.vehicle_config()

    @property
    def nominal_delay_steps(self) -> int | None:
        return None if self.alpha_model is None else self.alpha_model.nominal_delay_steps

    def to_json(self) -> dict:
        """The document as a plain JSON object (optional keys that are None are left out)."""
        d = {"schema": SCHEMA, "schema_version": SCHEMA_VERSION, "law": to_dict(self.law), "control": self.control,
             "rate_hz": self.rate_hz, "vehicle": self.vehicle, "metrics": dict(self.metrics),
             "provenance": dict(self.provenance)}
        if self.alpha_model is not None:
            d["alpha_model"] = self.alpha_model.to_json()
        for k in ("camera", "scenario", "method", "objective", "limits", "hover_thrust_norm"):
            if getattr(self, k) is not None:
                d[k] = getattr(self, k)
        return _plain(d, "tuned_params")


def _scenario_config(d: Mapping) -> ScenarioConfig:
    """``ScenarioConfig.to_dict()`` back to a validated ScenarioConfig."""
    if not isinstance(d, Mapping):
        raise ConfigError(f"scenario = {d!r}: expected a table (ScenarioConfig.to_dict())")
    sc = dict(d)
    doc = {}
    vo, veh = sc.pop("vo_noise", None), sc.pop("vehicle_overrides", None)
    if vo is not None:
        doc["vo_noise"] = ({k: tuple(v) if isinstance(v, list) else v for k, v in vo.items()}
                           if isinstance(vo, Mapping) else vo)
    if veh:
        doc["vehicle"] = veh
    try:
        return scenarios_from_dict({"scenarios": sc, **doc})
    except ConfigError as e:
        msg = str(e)
        for a, b in (("scenarios.", "scenario."), ("vo_noise.", "scenario.vo_noise."),
                     ("vehicle.", "scenario.vehicle_overrides."), ("vehicle[", "scenario.vehicle_overrides[")):
            if msg.startswith(a):
                msg = b + msg[len(a):]
                break
        raise ConfigError(msg) from None


# --------------------------------------------------------------------------- reader / writer

def read_tuned(src: str | Path | Mapping) -> TunedParams:
    """Read and validate a tuned-parameters document (a path, or an already parsed JSON object).

    Raises :class:`ConfigError` (one line: the file, the key and the bad value). Documents from before
    this schema read as version 1 (``alpha_model.c`` is the ``alpha_factor``)."""
    where = "tuned params"
    if isinstance(src, Mapping):
        obj = src
    else:
        path = Path(src)
        where = str(path)
        if not path.is_file():
            raise ConfigError(f"{where}: tuned params file does not exist")
        try:
            obj = json.loads(path.read_text())
        except (UnicodeDecodeError, json.JSONDecodeError) as e:
            raise ConfigError(f"{where}: not valid JSON ({e})") from None
    try:
        return _from_json(obj)
    except ConfigError as e:
        raise ConfigError(f"{where}: {' '.join(str(e).split())}") from None


def _from_json(obj: Any) -> TunedParams:
    if not isinstance(obj, Mapping):
        raise ConfigError(f"document = {type(obj).__name__}: expected a JSON object")
    for k in obj:
        if k not in KEYS:
            raise ConfigError(f"{k} = {obj[k]!r}: unknown key (known: {', '.join(KEYS)})")
    if "schema" in obj and obj["schema"] != SCHEMA:
        raise ConfigError(f"schema = {obj['schema']!r}: expected {SCHEMA!r}")
    ver = obj.get("schema_version", SCHEMA_VERSION)
    if ver != SCHEMA_VERSION:
        raise ConfigError(f"schema_version = {ver!r}: this checkout reads version {SCHEMA_VERSION}")
    if "law" not in obj:
        raise ConfigError("law is missing (a table of LawConfig fields)")
    if not isinstance(obj["law"], Mapping):
        raise ConfigError(f"law = {obj['law']!r}: expected a table of LawConfig fields")
    law = law_from_dict(obj["law"])                 # first: a bad law value is named before a missing key
    for k in REQUIRED:
        if k not in obj:
            raise ConfigError(f"{k} is missing (required: {', '.join(REQUIRED)})")
    am = obj.get("alpha_model")
    if am is not None:
        if not isinstance(am, Mapping):
            raise ConfigError(f"alpha_model = {am!r}: expected a table")
        am = dict(am)
        if "c" in am:                               # documents before the alpha_factor name
            if "alpha_factor" in am:
                raise ConfigError(f"alpha_model.c = {am['c']!r}: give alpha_factor only")
            am["alpha_factor"] = am.pop("c")
        for k in am:
            if k not in ALPHA_MODEL_KEYS:
                raise ConfigError(f"alpha_model.{k} = {am[k]!r}: unknown key (known: {', '.join(ALPHA_MODEL_KEYS)})")
        if "mode" not in am:
            raise ConfigError(f"alpha_model.mode is missing (expected one of {list(ALPHA_MODES)})")
        for k in ("alpha_by_delay_steps", "fixed_gain_alpha_by_delay_steps"):
            if isinstance(am.get(k), list):
                am[k] = tuple(am[k])
        am = AlphaModel(**am)
    return TunedParams(law=law, control=obj["control"], rate_hz=obj["rate_hz"], vehicle=obj["vehicle"],
                       provenance=obj["provenance"], metrics=obj.get("metrics", {}), camera=obj.get("camera"),
                       alpha_model=am, scenario=obj.get("scenario"), method=obj.get("method"),
                       objective=obj.get("objective"), limits=obj.get("limits"),
                       hover_thrust_norm=obj.get("hover_thrust_norm"))


def write_tuned(path: str | Path, tp: TunedParams) -> Path:
    """Write ``tp`` to ``path`` atomically (temporary file + rename; sorted keys)."""
    from . import io as dio
    if not isinstance(tp, TunedParams):
        raise TypeError(f"write_tuned: expected a TunedParams, got {type(tp).__name__}")
    path = Path(path)
    dio.write_json_atomic(path, tp.to_json())
    return path


# --------------------------------------------------------------------------- use

def alpha_for_delay(tp: TunedParams, delay_steps):
    """α for a camera-to-command delay of ``delay_steps`` control ticks (an int or an integer array):
    ``alpha_by_delay_steps[N]`` for a delay model, else the constant ``law.alpha``.

    Raises ConfigError for a delay outside the table (or negative)."""
    d = np.asarray(delay_steps)
    if d.dtype == bool or not (np.issubdtype(d.dtype, np.integer) or np.all(np.mod(d, 1) == 0)) or \
            (d.size and d.min() < 0):
        raise ConfigError(f"delay_steps = {delay_steps!r}: expected whole control ticks >= 0")
    d = d.astype(int)
    am = tp.alpha_model
    if am is None or am.mode == "constant":
        out = np.full(d.shape, float(tp.law.alpha))
    else:
        tab = np.asarray(am.alpha_by_delay_steps, float)
        if d.size and d.max() >= len(tab):
            raise ConfigError(f"delay_steps = {int(d.max())}: the alpha(N) table (alpha_model.alpha_by_delay_steps) "
                              f"covers 0..{len(tab) - 1}")
        out = tab[d]
    return float(out) if out.ndim == 0 else out


def law_params(tp: TunedParams, delay_steps, xp=np) -> L.LawParams:
    """Per-episode LawParams (leading axis = episodes) for episodes with these delays (control ticks):
    the law's tuned values, with ``alpha = alpha_for_delay(tp, N)``. For ``rollout.run_batch``."""
    d = np.atleast_1d(np.asarray(delay_steps))
    vals = {k: np.full(d.shape, float(getattr(tp.law, k))) for k in L.LawParams._fields}
    vals["alpha"] = np.asarray(alpha_for_delay(tp, d), float)
    return L.LawParams(**{k: xp.asarray(v) for k, v in vals.items()})


def law_at_delay(tp: TunedParams, delay_steps: int) -> LawConfig:
    """The LawConfig for one vehicle with a delay of ``delay_steps`` ticks (α from :func:`alpha_for_delay`)."""
    return dataclasses.replace(tp.law, alpha=alpha_for_delay(tp, int(delay_steps)))
