"""SITL realism: effects of the real world that the study's vehicle and measurement model do not have.

The SITL stands in for the real vehicle, so by default it carries them (``RealismConfig()``);
:meth:`RealismConfig.off` (``fly.py --sim-realism off``) turns every one off and gives the study's
twin. Each effect has its own switch (``fly.py --sim-no-<effect>``) for diagnosis:

* ``thrust_curve``: a rotor commanded to the fraction ``x`` of its maximum produces
  ``f = f_max ((1-κ) x + κ x²)`` (PX4 ``THR_MDL_FAC``-like), while the autopilot's mixer is linear
  through zero and its hover setting: the hover thrust the autopilot was set to (the curve's true
  hover at take-off, as ``MPC_THR_HOVER``) is right at first, the local thrust slope is not.
* ``battery_sag``: the available thrust falls by ``battery_thrust_loss_per_min`` (fraction of the
  initial thrust per minute armed), so the hover thrust drifts over a flight.
* ``rotor_drag``: ``F = -R diag(k_xy, k_xy, k_z) Rᵀ v_rel`` (N; ``v_rel`` the velocity relative to the
  air, body axes through ``R``), on top of the study's quadratic drag.
* camera ``motion_blur`` (``blur_samples`` renders averaged over ``exposure_s``), ``rolling_shutter``
  (rows read out over ``rolling_shutter_readout_s`` in ``rolling_shutter_bands`` bands, each
  rendered at its own time) and ``frame_jitter`` (capture times ± ``frame_jitter_sigma_s``, Gaussian).
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

#: the effect switches, in the order of the ``--sim-no-<effect>`` flags (underscores become dashes)
EFFECTS = ("thrust_curve", "battery_sag", "rotor_drag", "motion_blur", "rolling_shutter", "frame_jitter")


class RealismError(ValueError):
    """A realism setting is out of range (the message names the key and the value)."""


@dataclass(frozen=True)
class RealismConfig:
    """SITL realism effects (all on by default) and their sizes; units in the field names."""
    thrust_curve: bool = True
    thrust_curve_kappa: float = 0.4            # 0 = linear; PX4 THR_MDL_FAC-like
    battery_sag: bool = True
    battery_thrust_loss_per_min: float = 0.01  # fraction of the initial max thrust lost per minute armed
    rotor_drag: bool = True
    rotor_drag_xy_n_per_mps: float = 0.07      # body x/y, for the 0.42 kg AR.Drone class
    rotor_drag_z_n_per_mps: float = 0.01       # body z
    motion_blur: bool = True
    exposure_s: float = 0.008
    blur_samples: int = 3                      # renders averaged over the exposure
    rolling_shutter: bool = True
    rolling_shutter_readout_s: float = 0.020
    rolling_shutter_bands: int = 8             # bands of rows, each rendered at its own time
    frame_jitter: bool = True
    frame_jitter_sigma_s: float = 0.001

    def __post_init__(self):
        for k in EFFECTS:
            if not isinstance(getattr(self, k), bool):
                raise RealismError(f"realism.{k} = {getattr(self, k)!r}: expected true or false")
        ranges = {"thrust_curve_kappa": (0.0, 0.9), "battery_thrust_loss_per_min": (0.0, 0.2),
                  "rotor_drag_xy_n_per_mps": (0.0, 5.0), "rotor_drag_z_n_per_mps": (0.0, 5.0),
                  "exposure_s": (0.0, 0.05), "rolling_shutter_readout_s": (0.0, 0.05),
                  "frame_jitter_sigma_s": (0.0, 0.01)}
        for k, (lo, hi) in ranges.items():
            v = getattr(self, k)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or not lo <= v <= hi:
                raise RealismError(f"realism.{k} = {v!r}: expected a number in [{lo}, {hi}]")
        for k, (lo, hi) in {"blur_samples": (1, 16), "rolling_shutter_bands": (1, 64)}.items():
            v = getattr(self, k)
            if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
                raise RealismError(f"realism.{k} = {v!r}: expected an integer in [{lo}, {hi}]")

    @classmethod
    def off(cls) -> "RealismConfig":
        """Every effect off: the SITL is the study's twin (today's SITL step, bit for bit)."""
        return cls(**{k: False for k in EFFECTS})

    def without(self, *effects: str) -> "RealismConfig":
        """This config with the named effects switched off."""
        bad = sorted(set(effects) - set(EFFECTS))
        if bad:
            raise RealismError(f"realism effect {bad[0]!r} is unknown (known: {', '.join(EFFECTS)})")
        return dataclasses.replace(self, **{k: False for k in effects})

    @property
    def any_on(self) -> bool:
        return any(getattr(self, k) for k in EFFECTS)

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


# --------------------------------------------------------------------------- vehicle effects (pure functions)

def thrust_curve(x, kappa: float):
    """Thrust as a fraction of ``f_max`` for the commanded fraction ``x``: ``(1-κ) x + κ x²``."""
    return (1.0 - kappa) * x + kappa * x * x


def curve_hover_fraction(f_hover_frac: float, kappa: float) -> float:
    """The command fraction ``x`` at which :func:`thrust_curve` gives ``f_hover_frac`` (the true hover)."""
    if kappa <= 0:
        return float(f_hover_frac)
    a, b = kappa, 1.0 - kappa
    return float((-b + math.sqrt(b * b + 4 * a * f_hover_frac)) / (2 * a))


def rotor_forces(f_cmd_n, *, f_max_n: float, f_hover_n: float, kappa: float, thrust_scale: float):
    """Rotor thrusts (N) produced for the mixer's commanded thrusts ``f_cmd_n`` (N).

    The mixer maps force to the command fraction linearly through zero and the hover setting
    (``x = x_hover · f / f_hover``, ``x_hover`` the curve's true hover fraction), the rotor follows
    :func:`thrust_curve` and the battery scales it by ``thrust_scale`` (1 = full).
    """
    x_h = curve_hover_fraction(f_hover_n / f_max_n, kappa)
    x = np.clip(np.asarray(f_cmd_n, float) * (x_h / f_hover_n), 0.0, 1.0)
    return f_max_n * thrust_scale * thrust_curve(x, kappa)


def battery_thrust_scale(armed_s: float, loss_per_min: float) -> float:
    """Fraction of the initial thrust left after ``armed_s`` seconds armed (floored at 0.5)."""
    return max(1.0 - loss_per_min * armed_s / 60.0, 0.5)


def rotor_drag_force(R_wb, v_rel_w, k_xy_n_per_mps: float, k_z_n_per_mps: float) -> np.ndarray:
    """Linear rotor drag (N, world frame): ``-R diag(k_xy, k_xy, k_z) Rᵀ v_rel``."""
    R = np.asarray(R_wb, float)
    vb = R.T @ np.asarray(v_rel_w, float)
    return -(R @ (np.array([k_xy_n_per_mps, k_xy_n_per_mps, k_z_n_per_mps]) * vb))


def parse_realism_flags(mode: str, no_effects) -> RealismConfig:
    """``fly.py --sim-realism on|off`` and ``--sim-no-<effect>`` to a :class:`RealismConfig`."""
    if mode not in ("on", "off"):
        raise RealismError(f"--sim-realism {mode!r}: expected on or off")
    cfg = RealismConfig() if mode == "on" else RealismConfig.off()
    return cfg.without(*no_effects) if no_effects else cfg
