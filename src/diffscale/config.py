"""Configuration dataclasses (units in the names), TOML/JSON loading and validation.

Three independent groups:

* :class:`VehicleConfig` — the physical vehicle and its autopilot (physics/scenario side).
* :class:`ScenarioConfig` — the distribution that Monte-Carlo episodes are drawn from
  (``[scenarios]`` and the optional calibrated ``[vo_noise]`` table of a TOML file).
* :class:`LawConfig` — the estimator law's parameters (the tuning side); the continuous
  ones (``d_thr``, ``p_gain``, ``alpha`` ...) are what ``sweeps/tune_thresholds.py`` tunes.

Every loader rejects unknown keys, wrong types, empty ranges and out-of-range values with a
:class:`ConfigError` whose message names the key and the bad value.
"""
from __future__ import annotations

import dataclasses
import json
import math
try:
    import tomllib
except ModuleNotFoundError:          # Python 3.10: the same parser as the tomli package
    import tomli as tomllib
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, Mapping


class ConfigError(ValueError):
    """A configuration value is missing, unknown, of the wrong type or out of range."""


# --------------------------------------------------------------------------- helpers

def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _check_number(where: str, key: str, v: Any, *, lo: float | None = None, hi: float | None = None,
                  lo_open: bool = False, integer: bool = False) -> None:
    if integer:
        if not isinstance(v, int) or isinstance(v, bool):
            raise ConfigError(f"{where}.{key} = {v!r}: expected an integer")
    elif not _is_number(v):
        raise ConfigError(f"{where}.{key} = {v!r}: expected a number")
    if isinstance(v, float) and not math.isfinite(v):
        raise ConfigError(f"{where}.{key} = {v!r}: expected a finite number")
    if lo is not None and (v <= lo if lo_open else v < lo):
        raise ConfigError(f"{where}.{key} = {v!r}: expected {'>' if lo_open else '>='} {lo}")
    if hi is not None and v > hi:
        raise ConfigError(f"{where}.{key} = {v!r}: expected <= {hi}")


def _check_range(where: str, key: str, v: Any, *, lo: float | None = None, lo_open: bool = False,
                 integer: bool = False) -> tuple:
    """A ``[low, high]`` pair (a scalar means a degenerate range). Empty ranges are rejected."""
    if _is_number(v):
        v = [v, v]
    if not isinstance(v, (list, tuple)) or len(v) != 2:
        raise ConfigError(f"{where}.{key} = {v!r}: expected [low, high]")
    for x in v:
        _check_number(where, key, x, lo=lo, lo_open=lo_open, integer=integer)
    if v[0] > v[1]:
        raise ConfigError(f"{where}.{key} = {list(v)!r}: empty range (low > high)")
    return (v[0], v[1]) if integer else (float(v[0]), float(v[1]))


def _apply(cls, where: str, data: Mapping[str, Any], base=None):
    """Build dataclass ``cls`` from ``data`` over ``base`` (or the defaults); unknown keys fail."""
    if not isinstance(data, Mapping):
        raise ConfigError(f"{where} = {data!r}: expected a table")
    names = {f.name: f for f in fields(cls)}
    unknown = sorted(set(data) - set(names))
    if unknown:
        raise ConfigError(f"{where}.{unknown[0]} = {data[unknown[0]]!r}: unknown key "
                          f"(known: {', '.join(sorted(names))})")
    if base is None:
        return cls(**dict(data))
    return dataclasses.replace(base, **dict(data))


def _load_file(path: str | Path) -> dict:
    """A TOML (or ``.json``) file's top-level table; ConfigError naming the file if it is missing, unreadable,
    not text, not valid, or not a table at the top."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file {str(path)!r} does not exist")
    kind = "JSON" if path.suffix.lower() == ".json" else "TOML"
    try:
        text = path.read_bytes().decode("utf-8")
    except OSError as e:
        raise ConfigError(f"{path}: cannot read it ({e.strerror})") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not a {kind} text file (not UTF-8)") from None
    try:
        data = json.loads(text) if kind == "JSON" else tomllib.loads(text)
    except (json.JSONDecodeError, tomllib.TOMLDecodeError, RecursionError) as e:
        raise ConfigError(f"{path}: not valid {kind}: {' '.join(str(e).split())}") from None
    if not isinstance(data, Mapping):
        raise ConfigError(f"{path}: top level = {type(data).__name__}: expected a table of keys")
    return data


def _named(path, fn, *a):
    """``fn(*a)`` with a ConfigError's message prefixed by the file it came from."""
    try:
        return fn(*a)
    except ConfigError as e:
        msg = str(e)
        raise ConfigError(msg if msg.startswith(str(path)) else f"{path}: {msg}") from None


def to_dict(obj) -> dict:
    """Plain-JSON dict of a config dataclass (tuples become lists)."""
    def conv(v):
        if isinstance(v, tuple):
            return [conv(x) for x in v]
        return v
    return {f.name: conv(getattr(obj, f.name)) for f in fields(obj)}


# --------------------------------------------------------------------------- vehicle

@dataclass(frozen=True)
class VehicleConfig:
    """A quadrotor and its autopilot. Defaults: an AR.Drone-2.0-class vehicle (0.42 kg, indoor hull).

    ``ctrl_dt_s`` is the companion/VO control period (the paper's ``T_s``); ``sim_dt_s`` the physics
    step. ``n_substeps = ctrl_dt_s / sim_dt_s`` is derived and must be a whole number.
    """
    name: str = "ardrone"
    mass_kg: float = 0.42
    arm_length_m: float = 0.13            # rotor distance from the centre (X configuration)
    inertia_kgm2: tuple = (2.2e-3, 2.9e-3, 4.5e-3)
    max_thrust_per_rotor_n: float = 2.5
    motor_tau_s: float = 0.02             # first-order rotor thrust lag; 0 = ideal motors
    # actual / commanded change of collective thrust at hover (a thrust curve that is not linear: the
    # autopilot's mixer is exact at hover, its slope is not); identified by deploy.identify
    thrust_gain: float = 1.0
    yaw_moment_per_thrust_m: float = 0.016
    air_density_kgpm3: float = 1.225
    drag_area_vertical_m2: float = 0.05   # C_D * A for eq. 9 (vertical)
    drag_area_horizontal_m2: float = 0.04
    attitude_kp_per_s2: float = 150.0     # attitude PD, angular acceleration per rad of error
    attitude_kd_per_s: float = 22.0
    max_tilt_rad: float = 0.35
    velocity_loop_tau_s: float = 0.1      # velocity mode: autopilot's vertical-velocity loop lag
    sim_dt_s: float = 0.005
    ctrl_dt_s: float = 0.01
    hover_height_m: float = 1.5
    crash_height_deviation_m: float = 1.2  # |z - z0| beyond this counts as a crash

    def __post_init__(self):
        w = f"vehicle[{self.name}]"
        for k in ("mass_kg", "arm_length_m", "max_thrust_per_rotor_n", "air_density_kgpm3", "thrust_gain",
                  "attitude_kp_per_s2", "attitude_kd_per_s", "max_tilt_rad", "sim_dt_s", "ctrl_dt_s",
                  "hover_height_m", "crash_height_deviation_m", "yaw_moment_per_thrust_m"):
            _check_number(w, k, getattr(self, k), lo=0.0, lo_open=True)
        for k in ("motor_tau_s", "drag_area_vertical_m2", "drag_area_horizontal_m2", "velocity_loop_tau_s"):
            _check_number(w, k, getattr(self, k), lo=0.0)
        if not isinstance(self.inertia_kgm2, (list, tuple)) or len(self.inertia_kgm2) != 3:
            raise ConfigError(f"{w}.inertia_kgm2 = {self.inertia_kgm2!r}: expected [Ixx, Iyy, Izz]")
        for v in self.inertia_kgm2:
            _check_number(w, "inertia_kgm2", v, lo=0.0, lo_open=True)
        object.__setattr__(self, "inertia_kgm2", tuple(float(v) for v in self.inertia_kgm2))
        ratio = self.ctrl_dt_s / self.sim_dt_s
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise ConfigError(f"{w}.sim_dt_s = {self.sim_dt_s!r}: ctrl_dt_s ({self.ctrl_dt_s}) must be a "
                              "whole multiple of it")
        if 4 * self.max_thrust_per_rotor_n <= self.mass_kg * 9.81:
            raise ConfigError(f"{w}.max_thrust_per_rotor_n = {self.max_thrust_per_rotor_n!r}: "
                              "four rotors cannot lift mass_kg")

    @property
    def n_substeps(self) -> int:
        return int(round(self.ctrl_dt_s / self.sim_dt_s))

    @property
    def rate_hz(self) -> float:
        return 1.0 / self.ctrl_dt_s


VEHICLE_PRESETS: dict[str, VehicleConfig] = {
    # AR.Drone 2.0 class (the paper's real vehicle): ~0.42 kg with indoor hull, 100 Hz control.
    "ardrone": VehicleConfig(),
    # The paper's analysis vehicle (section III): m = 1 kg, T_s = 0.01 s.
    "paper": VehicleConfig(name="paper", mass_kg=1.0, arm_length_m=0.2, inertia_kgm2=(8e-3, 8e-3, 1.4e-2),
                           max_thrust_per_rotor_n=6.0, drag_area_vertical_m2=0.08,
                           drag_area_horizontal_m2=0.06),
}


def vehicle_from_dict(data: Mapping[str, Any], base: VehicleConfig | None = None) -> VehicleConfig:
    data = dict(data)
    preset = data.pop("preset", None)
    if preset is not None:
        if preset not in VEHICLE_PRESETS:
            raise ConfigError(f"vehicle.preset = {preset!r}: expected one of {sorted(VEHICLE_PRESETS)}")
        base = VEHICLE_PRESETS[preset]
    return _apply(VehicleConfig, "vehicle", data, base)


# --------------------------------------------------------------------------- scenarios

@dataclass(frozen=True)
class VONoiseTable:
    """VO noise calibrated per scene distance (``[vo_noise]``, written by ``sweeps/calibrate_vo_noise.py``).

    Interpolated linearly in distance and clamped at the ends. The metric velocity the VO reports is
    ``v + n + sign(v) * e`` with ``n ~ N(0, velocity_sigma_mps²)`` and ``e ~ Exp(mean=overestimation_mps)``.
    ``position_sigma_m`` (optional, written by ``deploy.identify``) is the metric VO position noise; with
    ``vo_velocity = "filter"`` it is what drives the velocity noise, and ``velocity_sigma_mps`` is only the
    extra velocity noise beyond what the filter makes of it.
    """
    distance_m: tuple = ()
    velocity_sigma_mps: tuple = ()
    overestimation_mps: tuple = ()
    dropout_rate_per_s: tuple = ()
    dropout_duration_s: tuple = ()
    latency_s: float = 0.0
    position_sigma_m: tuple = ()

    def __post_init__(self):
        w = "vo_noise"
        cols = ("distance_m", "velocity_sigma_mps", "overestimation_mps", "dropout_rate_per_s",
                "dropout_duration_s")
        n = None
        for k in cols:
            v = getattr(self, k)
            if not isinstance(v, (list, tuple)) or len(v) == 0:
                raise ConfigError(f"{w}.{k} = {v!r}: expected a non-empty list of numbers")
            for x in v:
                _check_number(w, k, x, lo=0.0)
            if n is None:
                n = len(v)
            elif len(v) != n:
                raise ConfigError(f"{w}.{k} = {list(v)!r}: expected {n} values (one per distance_m)")
            object.__setattr__(self, k, tuple(float(x) for x in v))
        d = self.distance_m
        if any(b <= a for a, b in zip(d, d[1:])):
            raise ConfigError(f"{w}.distance_m = {list(d)!r}: expected strictly increasing distances")
        _check_number(w, "latency_s", self.latency_s, lo=0.0)
        if self.position_sigma_m:
            p = self.position_sigma_m
            if not isinstance(p, (list, tuple)) or len(p) != n:
                raise ConfigError(f"{w}.position_sigma_m = {p!r}: expected {n} values (one per distance_m)")
            for x in p:
                _check_number(w, "position_sigma_m", x, lo=0.0)
            object.__setattr__(self, "position_sigma_m", tuple(float(x) for x in p))


VO_VELOCITY_MODELS = ("direct", "filter")
MAX_DELAY_STEPS = 64        # measurement delay (delay_steps + the VO latency's ticks) the delay line supports


@dataclass(frozen=True)
class ScenarioConfig:
    """The distribution of Monte-Carlo episodes (``[scenarios]`` of a TOML file).

    Ranges are ``[low, high]``; ``scale`` is log-uniform, ``delay_steps`` integer-uniform (inclusive),
    the rest uniform. One vehicle has a narrow delay band around its nominal link delay.
    """
    control: str = "thrust"                    # "thrust" (companion closes the vertical loop) or "velocity"
    rate_hz: float = 100.0                     # control / VO rate
    vo_rate_hz: float = 0.0                    # VO (camera) frame rate; 0 = rate_hz; need not divide rate_hz
    duration_s: float = 60.0
    vehicle: str = "ardrone"                   # vehicle preset
    scale: tuple = (0.3, 5.0)                  # λ = world / VO units, log-uniform
    delay_steps: tuple = (3, 5)                # samples of measurement delay, integer-uniform
    scene_distance_m: tuple = (2.0, 6.0)
    vo_velocity_noise_mps: float = 0.02        # 1-sigma metric VO velocity noise at 2 m scene distance
    noise_distance_exponent: float = 1.0       # sigma(d) = sigma_2m * (d / 2 m) ** exponent
    vo_overestimation_mps: float = 0.0         # mean one-sided |v| over-estimation at 2 m (Fig. 9)
    overestimation_distance_exponent: float = 2.0
    vo_position_noise_m: float = 0.002         # 1-sigma VO position noise at 2 m (same distance law)
    vo_noise_factor: tuple = (1.0, 1.0)        # per-episode multiplier of all VO noise (log-uniform): other VOs
    scale_drift_per_min: tuple = (0.0, 0.0)    # relative VO scale drift rate, uniform
    dropout_rate_per_s: float = 0.0            # tracking-loss events per second
    dropout_duration_s: float = 0.3            # mean tracking-loss duration (exponential)
    wind_mps: tuple = (0.0, 0.0)               # horizontal mean wind speed, uniform, random direction
    vertical_wind_mps: tuple = (0.0, 0.0)      # vertical mean wind, uniform
    gust_mps: float = 0.0                      # 1-sigma of a first-order (1 s) gust process per axis
    initial_velocity_mps: float = 0.05         # 1-sigma initial velocity disturbance per axis
    initial_offset_m: float = 0.0              # 1-sigma initial displacement from the hover setpoint per axis
    vo_noise: VONoiseTable | None = None       # calibrated per-distance table; overrides the parametric model
    # how the VO's velocity is made: "direct" = true velocity + noise (the paper's model); "filter" = the flight
    # VO's constant-velocity Kalman filter (vo/velocity.py) run on the noisy sampled positions at the frame rate
    vo_velocity: str = "direct"
    vo_filter_accel_density: float = 10.0      # VOConfig.velocity_process_accel (VO units / s^1.5)
    vo_filter_meas_sigma: float = 0.002        # VOConfig.velocity_meas_sigma (VO units); only the ratio matters
    # [vehicle] table: overrides of the preset's VehicleConfig fields (an identified vehicle), as (key, value)
    vehicle_overrides: tuple = ()

    def __post_init__(self):
        w = "scenarios"
        if self.control not in ("thrust", "velocity"):
            raise ConfigError(f"{w}.control = {self.control!r}: expected 'thrust' or 'velocity'")
        if not isinstance(self.vehicle, str) or self.vehicle not in VEHICLE_PRESETS:
            raise ConfigError(f"{w}.vehicle = {self.vehicle!r}: expected one of {sorted(VEHICLE_PRESETS)}")
        _check_number(w, "rate_hz", self.rate_hz, lo=0.0, lo_open=True)
        _check_number(w, "vo_rate_hz", self.vo_rate_hz, lo=0.0, hi=self.rate_hz)
        if self.vo_velocity not in VO_VELOCITY_MODELS:
            raise ConfigError(f"{w}.vo_velocity = {self.vo_velocity!r}: expected one of {list(VO_VELOCITY_MODELS)}")
        for k in ("vo_filter_accel_density", "vo_filter_meas_sigma"):
            _check_number(w, k, getattr(self, k), lo=0.0, lo_open=True)
        ov = self.vehicle_overrides
        if isinstance(ov, Mapping):
            ov = tuple(sorted(ov.items()))
        if not isinstance(ov, (list, tuple)) or not all(isinstance(p, (list, tuple)) and len(p) == 2 for p in ov):
            raise ConfigError(f"vehicle = {self.vehicle_overrides!r}: expected a table of VehicleConfig fields")
        ov = tuple((str(k), tuple(v) if isinstance(v, list) else v) for k, v in ov)
        object.__setattr__(self, "vehicle_overrides", ov)
        if ov:
            _apply(VehicleConfig, "vehicle", dict(ov), VEHICLE_PRESETS[self.vehicle])   # validates keys/values
        _check_number(w, "duration_s", self.duration_s, lo=0.0, lo_open=True)
        object.__setattr__(self, "scale", _check_range(w, "scale", self.scale, lo=0.0, lo_open=True))
        object.__setattr__(self, "delay_steps", _check_range(w, "delay_steps", self.delay_steps, lo=0,
                                                             integer=True))
        if self.delay_steps[1] > MAX_DELAY_STEPS:
            raise ConfigError(f"{w}.delay_steps = {list(self.delay_steps)!r}: at most {MAX_DELAY_STEPS} samples "
                              "supported")
        for k in ("scene_distance_m",):
            object.__setattr__(self, k, _check_range(w, k, getattr(self, k), lo=0.0, lo_open=True))
        for k in ("scale_drift_per_min",):
            object.__setattr__(self, k, _check_range(w, k, getattr(self, k)))
        object.__setattr__(self, "vo_noise_factor", _check_range(w, "vo_noise_factor", self.vo_noise_factor,
                                                                 lo=0.0, lo_open=True))
        for k in ("wind_mps", "vertical_wind_mps"):
            object.__setattr__(self, k, _check_range(w, k, getattr(self, k),
                                                     lo=0.0 if k == "wind_mps" else None))
        for k in ("vo_velocity_noise_mps", "noise_distance_exponent", "vo_overestimation_mps",
                  "overestimation_distance_exponent", "vo_position_noise_m", "dropout_rate_per_s",
                  "dropout_duration_s", "gust_mps", "initial_velocity_mps", "initial_offset_m"):
            _check_number(w, k, getattr(self, k), lo=0.0)
        if self.vo_noise is not None and not isinstance(self.vo_noise, VONoiseTable):
            object.__setattr__(self, "vo_noise", _apply(VONoiseTable, "vo_noise", self.vo_noise))
        if self.vo_noise is not None:      # the VO latency adds to every episode's delay: the same cap holds
            extra = int(round(self.vo_noise.latency_s * self.rate_hz))
            if self.delay_steps[1] + extra > MAX_DELAY_STEPS:
                raise ConfigError(f"vo_noise.latency_s = {self.vo_noise.latency_s!r}: {extra} ticks at {self.rate_hz:g} "
                                  f"Hz on top of delay_steps up to {self.delay_steps[1]}: at most "
                                  f"{MAX_DELAY_STEPS} ticks of delay supported")

    @property
    def ctrl_dt_s(self) -> float:
        return 1.0 / self.rate_hz

    @property
    def frame_rate_hz(self) -> float:
        """The VO (camera) frame rate, Hz."""
        return self.rate_hz if self.vo_rate_hz <= 0 else float(self.vo_rate_hz)

    @property
    def n_steps(self) -> int:
        return int(round(self.duration_s * self.rate_hz))

    def vehicle_config(self) -> VehicleConfig:
        """The vehicle preset at this scenario's control rate (physics step kept, or equal to it)."""
        v = VEHICLE_PRESETS[self.vehicle]
        if self.vehicle_overrides:
            v = _apply(VehicleConfig, "vehicle", dict(self.vehicle_overrides), v)
        ctrl = self.ctrl_dt_s
        sim = v.sim_dt_s if (ctrl / v.sim_dt_s) >= 1 - 1e-9 else ctrl
        ratio = ctrl / sim
        if abs(ratio - round(ratio)) > 1e-9:
            sim = ctrl / max(1, int(round(ratio)))
        return dataclasses.replace(v, ctrl_dt_s=ctrl, sim_dt_s=sim)

    def to_dict(self) -> dict:
        d = to_dict(self)
        d["vo_noise"] = None if self.vo_noise is None else to_dict(self.vo_noise)
        d["vehicle_overrides"] = {k: (list(v) if isinstance(v, tuple) else v) for k, v in self.vehicle_overrides}
        return d


def scenarios_from_dict(data: Mapping[str, Any]) -> ScenarioConfig:
    """Build a :class:`ScenarioConfig` from a parsed TOML document (``[scenarios]``, ``[vo_noise]``)."""
    if not isinstance(data, Mapping):
        raise ConfigError(f"scenario file: expected a table, got {data!r}")
    # [imu] / [altimeter]: the sensor models' tables, read by diffscale.sensor_config; [objective]: the tuning
    # objective's weights for this vehicle (load_profile_objective); neither is part of this config
    unknown = sorted(set(data) - {"scenarios", "vo_noise", "vehicle", "law", "imu", "altimeter", "objective"})
    if unknown:
        raise ConfigError(f"{unknown[0]} = {data[unknown[0]]!r}: unknown table (expected [scenarios], [vo_noise], "
                          "[vehicle], [law], [imu], [altimeter], [objective])")
    sc = dict(data.get("scenarios", {}))
    if "vo_noise" in sc:
        raise ConfigError("scenarios.vo_noise: give the calibrated table as its own [vo_noise] section")
    if "vo_noise" in data:
        sc["vo_noise"] = _apply(VONoiseTable, "vo_noise", data["vo_noise"])
    if "vehicle" in data:
        if not isinstance(data["vehicle"], Mapping):
            raise ConfigError(f"vehicle = {data['vehicle']!r}: expected a table of VehicleConfig fields")
        sc["vehicle_overrides"] = tuple(sorted(data["vehicle"].items()))
    return _apply(ScenarioConfig, "scenarios", sc)


def load_profile_law(path: str | Path | None) -> "LawConfig | None":
    """The ``[law]`` table of a scenario/vehicle-profile file (the law's structure for that vehicle, e.g. the
    ``max_step_ratio`` ``deploy.identify`` recommends), validated as LawConfig fields; None if it has none.
    ``sweeps/tune_thresholds.py`` takes it as the base law when ``--law`` is not given."""
    if path is None:
        return None
    data = _load_file(path)
    if "law" not in data:
        return None
    return _named(path, law_from_dict, data["law"])


def load_profile_objective(path: str | Path | None) -> dict:
    """The ``[objective]`` table of a scenario/vehicle-profile file: weights of the tuning objective for that vehicle
    (``diffscale.tune.ObjectiveWeights`` fields, e.g. ``amp_free_m``, which ``deploy.identify`` writes for velocity
    profiles); ``{}`` if it has none. Names and values are checked by ``ObjectiveWeights`` (``objective.KEY = …``)."""
    if path is None:
        return {}
    data = _load_file(path)
    obj = data.get("objective", {})
    if not isinstance(obj, Mapping):
        raise ConfigError(f"{path}: objective = {obj!r}: expected a table of objective weights")
    return dict(obj)


def load_scenarios(path: str | Path | None) -> ScenarioConfig:
    """Load a scenario TOML (or JSON); ``None`` gives the embedded default distribution."""
    if path is None:
        return ScenarioConfig()
    return _named(path, scenarios_from_dict, _load_file(path))


# --------------------------------------------------------------------------- law

@dataclass(frozen=True)
class LawConfig:
    """Parameters of the oscillation detector and the two-step adaptive law (eqs. 25–30).

    Continuous parameters (tuned): ``d_thr`` (eq. 25 threshold: m/s² in thrust mode, m/s in velocity
    mode), ``p_gain`` (eq. 29 ``P``), ``alpha`` (eq. 22/30, K_cr per unit scale), ``k0`` (initial
    gain), ``decrease_rate_per_s`` (relative rate of the slow decrease in step 2).
    Structural parameters (static shapes): ``window_samples`` = ``W``, ``n_windows`` = ``n``.
    """
    d_thr: float = 1.5
    p_gain: float = 0.3
    alpha: float = 20.0
    k0: float = 1.0
    decrease_rate_per_s: float = 0.05
    window_samples: int = 50
    n_windows: int = 4
    n_windows_stable: int = 2               # step 2: a window this many sub-windows long with D < D_thr ends it
    max_step_ratio: float = 1.0             # eq. 29 step limited to K <- K * (1 + max_step_ratio)
    k_up_weight: float = 0.5                # K_cr = w k_up + (1 - w) k_down (the paper's midpoint: 0.5)
    fall_boost: float = 0.0                 # step 2 decreases (1 + b·max(D/D_thr − 1, 0))× faster (0 = the paper)
    noise_floor_gain: float = 0.0           # κ: D − κ K ν̂ / m against D_thr (ν̂ = VO noise floor at K0; 0 = paper)
    noise_bias_gain: float = 0.0            # β: λ̂ = K_cr / α · exp(β ρ), ρ = K_cr ν̂ / (m D_thr) (calibrated; 0 = paper)
    noise_bias_alpha_gain: float = 0.0      # β_α: slope β + β_α ln α (α = α(N): changes with the delay; calibrated)
    noise_bias_quad: float = 0.0            # β₂: + β₂ ρ² in the exponent (calibrated)
    noise_bias_quad_alpha_gain: float = 0.0  # β₂α: the ρ² coefficient β₂ + β₂α ln α (calibrated; 0 = one β₂)
    noise_ratio_max: float = 0.0            # ρ at most this in the correction: the calibration episodes' largest (0 = no clamp)
    detector: str = "mean_abs"              # D from mean |u| (the paper's eq. 25) or "rms": √(mean u² − noise power)
    # step 2: "decrease" (the paper: slow decrease from the detected gain, k_down where a window is stable) or
    # "fallback": K returns to the last gain whose window showed no detection, settles there (the decrease and
    # stable window as in "decrease"), then rises at decrease_rate_per_s until D > D_thr again: k_down = that gain
    step2: str = "decrease"
    # step 2's stability test: "window" (the paper: once per window of n_windows_stable sub-windows, so k_down moves in
    # steps of exp(decrease_rate_per_s * window)) or "sliding": every tick, on the last n_windows_stable * W samples
    stable_check: str = "window"
    # step 2's stable test reads D below this fraction of D_thr (1 = the paper). "fallback": the settling at the
    # fall-back gain ends only once the oscillation is this far below the threshold, so the slow rise starts from
    # the noise and not from the settling's residual (a residual up to D_thr makes the next detection come early)
    stable_fraction: float = 1.0
    k_max: float = 1e4
    timeout_s: float = 45.0                 # no estimate by then -> failure
    # horizontal PID on unscaled X, Y (metric gains, scaled by the pseudo-scale, eq. 30)
    xy_kp_per_s2: float = 1.2
    xy_kd_per_s: float = 1.6
    # RTF mode: metric vertical hold (thrust mode: accelerations; velocity mode: velocity per metre)
    rtf_z_kp_per_s2: float = 4.0
    rtf_z_kd_per_s: float = 3.0
    rtf_z_kp_vel_per_s: float = 1.5
    rtf_settle_s: float = 3.0               # RTF RMSE is measured after this settling time

    def __post_init__(self):
        w = "law"
        for k in ("d_thr", "p_gain", "alpha", "k0", "max_step_ratio", "k_max", "timeout_s", "xy_kp_per_s2",
                  "xy_kd_per_s", "rtf_z_kp_per_s2", "rtf_z_kd_per_s", "rtf_z_kp_vel_per_s"):
            _check_number(w, k, getattr(self, k), lo=0.0, lo_open=True)
        for k in ("decrease_rate_per_s", "rtf_settle_s", "noise_floor_gain", "fall_boost", "noise_ratio_max"):
            _check_number(w, k, getattr(self, k), lo=0.0)
        _check_number(w, "k_up_weight", self.k_up_weight, lo=0.0, hi=1.0)
        _check_number(w, "stable_fraction", self.stable_fraction, lo=0.0, hi=1.0, lo_open=True)
        for k in ("noise_bias_gain", "noise_bias_alpha_gain", "noise_bias_quad", "noise_bias_quad_alpha_gain"):
            _check_number(w, k, getattr(self, k), lo=-10.0, hi=10.0)
        if self.detector not in DETECTORS:
            raise ConfigError(f"{w}.detector = {self.detector!r}: expected one of {', '.join(DETECTORS)}")
        if self.step2 not in STEP2_MODES:
            raise ConfigError(f"{w}.step2 = {self.step2!r}: expected one of {', '.join(STEP2_MODES)}")
        if self.stable_check not in STABLE_CHECKS:
            raise ConfigError(f"{w}.stable_check = {self.stable_check!r}: expected one of {', '.join(STABLE_CHECKS)}")
        for k in ("window_samples", "n_windows", "n_windows_stable"):
            _check_number(w, k, getattr(self, k), lo=1, integer=True)
        if self.k0 > self.k_max:
            raise ConfigError(f"{w}.k0 = {self.k0!r}: must not exceed k_max ({self.k_max})")


#: ``LawConfig.detector``: the paper's mean |u| (eq. 25), the RMS of u with the VO noise power removed, or the
#: delayed covariance of u at half the critical period (de Croon 2016; :func:`diffscale.law.detector_value`)
DETECTORS = ("mean_abs", "rms", "covariance")
#: ``LawConfig.step2``: the paper's slow decrease from the detected gain, or the fall back to the last gain without
#: detection and a slow rise to the next detection (velocity mode: the loop's oscillation must stay small, see
#: docs/sitl/velocity_mode.md)
STEP2_MODES = ("decrease", "fallback")
#: ``LawConfig.stable_check``: step 2's "stable again" test once per window (the paper) or on a sliding window every tick
#: (:func:`diffscale.law.quiet_update`)
STABLE_CHECKS = ("window", "sliding")
TUNABLE = ("d_thr", "p_gain", "alpha", "k0", "decrease_rate_per_s", "noise_floor_gain")
#: the thesis' law (its detector has no noise floor): ``TuneConfig(tuned=PAPER_TUNABLE)`` keeps κ at 0
PAPER_TUNABLE = TUNABLE[:5]


def law_from_dict(data: Mapping[str, Any], base: LawConfig | None = None) -> LawConfig:
    data = dict(data)
    for k in ("_meta", "meta", "provenance", "metrics"):
        data.pop(k, None)
    if "law" in data and isinstance(data["law"], Mapping):
        data = dict(data["law"])
    return _apply(LawConfig, "law", data, base)


def load_law(path: str | Path) -> LawConfig:
    """Load law parameters from a TOML / JSON law file (``[law]`` or bare LawConfig fields) or from the law
    of a tuned-parameters document (``tuned_params.json``, read and validated by
    :func:`diffscale.params.read_tuned`: for a delay-aware α model, ``alpha`` is α at the nominal delay)."""
    data = _load_file(path)
    if isinstance(data, Mapping) and "law" in data and ({"control", "rate_hz", "vehicle", "schema"} & set(data)):
        from .params import read_tuned
        return read_tuned(path).law
    return _named(path, law_from_dict, data)
