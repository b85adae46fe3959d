"""``[imu]`` and ``[altimeter]`` tables of a scenario TOML: the distributions the sensor models draw from.

Ranges are ``[low, high]`` (a scalar is a degenerate range); noise densities and bias walks are
log-uniform (a sensor grade spans decades), the rest uniform. Validation like :mod:`diffscale.config`:
a :class:`~diffscale.config.ConfigError` names the key and the bad value. Absent tables mean no sensor:
the scenario's episode stream is the same with or without these tables (the sensors draw their random
numbers from their own ``fold_in`` stream, :mod:`diffscale.sensors`).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from .config import ConfigError, _apply, _check_number, _check_range, _load_file, _named, to_dict


@dataclass(frozen=True)
class ImuConfig:
    """Accelerometer (vertical axis, world frame: the autopilot's attitude rotates it; tilt error ignored).

    Measured specific force ``f = a_z + g + b + n`` sampled at the control rate (the mean over each tick,
    as an IMU's anti-alias/integrating front end reports it); ``n`` white with density
    ``accel_noise_density`` (per sample ``N √rate``), ``b`` a random walk of density ``accel_bias_walk``
    from ``N(0, accel_bias_initial²)``; the estimator subtracts the nominal ``gravity_mps2``.
    Consumer MEMS ≈ 2–4e-3 m/s²/√Hz (200–400 µg/√Hz), tactical ≈ 5e-4 (50 µg/√Hz)."""
    accel_noise_density_mps2_per_sqrt_hz: tuple = (5e-4, 4e-3)
    accel_bias_walk_mps3_per_sqrt_hz: tuple = (1e-5, 1e-3)
    accel_bias_initial_mps2: float = 0.05
    gravity_mps2: float = 9.81                  # the true gravity; the estimator removes 9.81

    def __post_init__(self):
        w = "imu"
        for k in ("accel_noise_density_mps2_per_sqrt_hz", "accel_bias_walk_mps3_per_sqrt_hz"):
            object.__setattr__(self, k, _check_range(w, k, getattr(self, k), lo=0.0, lo_open=True))
        _check_number(w, "accel_bias_initial_mps2", self.accel_bias_initial_mps2, lo=0.0)
        _check_number(w, "gravity_mps2", self.gravity_mps2, lo=9.7, hi=9.9)


@dataclass(frozen=True)
class AltimeterConfig:
    """Sonar or barometer height: ``h = z + b + n`` at ``rate_hz`` (held between samples), ``n ~ N(0, σ²)``
    with ``σ`` uniform in ``noise_m`` per episode, ``b`` a random walk of density ``bias_walk``
    (barometric drift; 0 for a sonar), each sample lost with probability ``dropout_prob`` (invalid then).
    Sonar ≈ 0.005–0.02 m; barometer ≈ 0.1–0.5 m with drift."""
    noise_m: tuple = (0.005, 0.02)
    bias_walk_m_per_sqrt_s: float = 0.0
    rate_hz: float = 25.0
    dropout_prob: float = 0.0

    def __post_init__(self):
        w = "altimeter"
        object.__setattr__(self, "noise_m", _check_range(w, "noise_m", self.noise_m, lo=0.0, lo_open=True))
        _check_number(w, "bias_walk_m_per_sqrt_s", self.bias_walk_m_per_sqrt_s, lo=0.0)
        _check_number(w, "rate_hz", self.rate_hz, lo=0.0, lo_open=True)
        _check_number(w, "dropout_prob", self.dropout_prob, lo=0.0, hi=0.99)


@dataclass(frozen=True)
class SensorConfig:
    imu: ImuConfig | None = None
    altimeter: AltimeterConfig | None = None

    def to_dict(self) -> dict:
        return {"imu": None if self.imu is None else to_dict(self.imu),
                "altimeter": None if self.altimeter is None else to_dict(self.altimeter)}


def sensors_from_dict(data) -> SensorConfig:
    """The ``[imu]`` / ``[altimeter]`` tables of a parsed scenario document (other tables are ignored here)."""
    imu = _apply(ImuConfig, "imu", data["imu"]) if "imu" in data else None
    alt = _apply(AltimeterConfig, "altimeter", data["altimeter"]) if "altimeter" in data else None
    return SensorConfig(imu=imu, altimeter=alt)


def load_sensors(path: str | Path | None, *, default: SensorConfig | None = None) -> SensorConfig:
    """Sensor tables of a scenario file; ``None`` (no file) gives ``default`` (or no sensors)."""
    if path is None:
        return default if default is not None else SensorConfig()
    return _named(path, sensors_from_dict, _load_file(path))


def rate_check(alt: AltimeterConfig, control_rate_hz: float) -> None:
    if alt.rate_hz > control_rate_hz:
        raise ConfigError(f"altimeter.rate_hz = {alt.rate_hz!r}: expected <= the control rate {control_rate_hz:g}")
