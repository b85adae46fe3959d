"""The search space: θ (log units, boxed per parameter) to law parameters (:class:`Space`), the delay model's
fixed-gain table α_0(N) (:func:`alpha_table`), the scenario's smallest fixed-gain K_cr that bounds the starting
gain (:func:`smallest_critical_gain`), and the space of a calibrated law (:func:`calibrated_space`)."""
from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass

import numpy as np

from .. import law as L
from ..config import LawConfig, ScenarioConfig
from .config import TuneConfig

# the alpha(N) table covers the tuned delay range plus this many ticks (freeze refuses delays beyond it)
ALPHA_TABLE_MARGIN = 8
# box of each parameter (natural units; thrust-mode D_thr in m/s²); alpha's box is for "constant"
BOUNDS = {"d_thr": (0.1, 20.0), "p_gain": (0.02, 3.0), "alpha": (0.3, 1000.0), "k0": (0.05, 100.0),
          "decrease_rate_per_s": (0.002, 2.0), "noise_floor_gain": (0.05, 5.0)}
# where θ starts for a parameter whose base value is 0 (log units cannot hold it): κ = 1 removes the
# white-noise floor estimate once
THETA_START_IF_ZERO = {"noise_floor_gain": 1.0}
# velocity mode: D is mean |u| in m/s against a clamp of 2 m/s, and the loop must be caught while its oscillation is
# a few cm (above that the vertical velocity loop saturates and the oscillation outlives K_cr, see
# docs/sitl/velocity_mode.md): the threshold may go far below thrust mode's 0.1 m/s²
BOUNDS_BY_CONTROL = {"velocity": {"d_thr": (0.005, 2.0)}}
ALPHA_FACTOR_BOUNDS = (0.1, 10.0)    # the delay model's alpha_factor


def alpha_table(scenario: ScenarioConfig, n_max: int) -> np.ndarray:
    """``α_0(N)`` for ``N = 0..n_max``: the fixed-gain ``K_cr / λ`` of the scenario's closed loop, noise off,
    measured in MJX (:func:`diffscale.twin.critical_gain_ratio`; the delay-aware calibration's shape)."""
    # one measurement covers every caller of a run (tuning range + margin, the wide-delay comparison)
    return np.array(_alpha_table(_alpha_key(scenario), max(int(n_max), 20))[: int(n_max) + 1])


def _alpha_key(scenario: ScenarioConfig) -> ScenarioConfig:
    """The scenario with everything that does not change the noise-free fixed-gain boundary normalized
    (one cache entry for the train/val/test/compare variants of a run)."""
    return dataclasses.replace(scenario, scale=(1.0, 1.0), delay_steps=(0, 0), scene_distance_m=(4.0, 4.0),
                               duration_s=1.0, vo_noise=None, vo_velocity_noise_mps=0.0, vo_overestimation_mps=0.0,
                               vo_position_noise_m=0.0, dropout_rate_per_s=0.0, wind_mps=(0.0, 0.0),
                               vertical_wind_mps=(0.0, 0.0), gust_mps=0.0, scale_drift_per_min=(0.0, 0.0))


@functools.lru_cache(maxsize=8)
def _alpha_table(scenario: ScenarioConfig, n_max: int) -> tuple:
    from ..twin import critical_gain_ratio
    delays = np.arange(n_max + 1)
    tab = critical_gain_ratio(scenario, 1.0, delays, 4.0)
    if not np.all(np.isfinite(tab)):
        bad = delays[~np.isfinite(tab)].tolist()
        raise RuntimeError(f"alpha table: no fixed-gain stability boundary found at delay_steps {bad}")
    # more delay never makes the loop more stable: pool the (~1-2 %) probe errors into a non-increasing table
    return tuple(float(a) for a in _non_increasing(tab))


def _non_increasing(y: np.ndarray) -> np.ndarray:
    """Least-squares non-increasing fit (pool adjacent violators)."""
    blocks = []                         # [mean, weight]
    for v in np.asarray(y, float):
        blocks.append([v, 1.0])
        while len(blocks) > 1 and blocks[-2][0] < blocks[-1][0]:
            (m2, w2), (m1, w1) = blocks.pop(), blocks.pop()
            blocks.append([(m1 * w1 + m2 * w2) / (w1 + w2), w1 + w2])
    return np.concatenate([np.full(int(w), m) for m, w in blocks])


def smallest_critical_gain(scenario: ScenarioConfig) -> float:
    """``min K_cr = min_N α_0(N) · λ_min`` over the scenario's delay and scale ranges (noise-free fixed gain).

    The upper end of ``k0``'s box (:func:`make_space`): a law that starts above the boundary of the smallest
    scale oscillates from its first window, before the capped rise has measured anything, and the oscillation
    saturates (issue 12: at 25 fps / 100 ms the tuned k0 was 2× this, and the SITL flights of λ 0.35 aborted)."""
    n0, n1 = int(scenario.delay_steps[0]), int(scenario.delay_steps[1])
    tab = alpha_table(scenario, n1)
    return float(np.min(tab[n0:n1 + 1]) * float(scenario.scale[0]))


@dataclass(frozen=True)
class Space:
    """Map between the optimizer's vector θ (log units, ``names`` order) and law parameters."""
    base: LawConfig
    names: tuple
    alpha_model: str
    table: tuple          # α_0(N), fixed-gain K_cr/λ per delay N (delay model)
    n_nominal: int = 0    # the delay whose α goes into LawConfig.alpha (delay model)
    calibrated: bool = False   # table = calibrated α(N) / alpha_factor (calibrate_stage), not the fixed-gain α_0
    control: str = "thrust"    # BOUNDS_BY_CONTROL
    k0_max: float = BOUNDS["k0"][1]   # upper end of k0's box (make_space: the scenario's smallest_critical_gain)

    def __post_init__(self):
        if "k0" in self.names and not self.bounds("k0")[0] < self.k0_max:
            raise ValueError(f"k0_max = {self.k0_max!r}: the smallest critical gain of the scenario is below k0's "
                             f"lower bound {self.bounds('k0')[0]} (scale range or delay out of the law's reach)")

    def bounds(self, name: str) -> tuple:
        return BOUNDS_BY_CONTROL.get(self.control, {}).get(name, BOUNDS[name])

    def _box(self, name: str) -> tuple:
        if name == "alpha" and self.alpha_model == "delay":
            return ALPHA_FACTOR_BOUNDS
        if name == "k0":
            lo, hi = self.bounds("k0")
            return lo, min(hi, self.k0_max)
        return self.bounds(name)

    @property
    def lo(self) -> np.ndarray:
        return np.log([self._box(n)[0] for n in self.names])

    @property
    def hi(self) -> np.ndarray:
        return np.log([self._box(n)[1] for n in self.names])

    @property
    def labels(self) -> tuple:
        """What each θ entry is: ``names``, with the delay model's ``alpha`` slot as ``alpha_factor``."""
        return tuple("alpha_factor" if (n == "alpha" and self.alpha_model == "delay") else n for n in self.names)

    def natural(self, theta) -> dict:
        """θ → {label: value} (:attr:`labels`: the delay model's multiplier is ``alpha_factor``, never ``alpha``)."""
        return {n: float(np.exp(t)) for n, t in zip(self.labels, np.asarray(theta, float))}

    def without(self, name: str, theta) -> tuple:
        """``(space, θ)`` with ``name`` fixed at the base's value (e.g. the paper's rows: κ = 0)."""
        keep = [i for i, n in enumerate(self.names) if n != name]
        sp = dataclasses.replace(self, names=tuple(self.names[i] for i in keep))
        return sp, np.asarray(theta, float)[keep]

    def law_config(self, theta) -> LawConfig:
        """The LawConfig of θ. Delay model: ``alpha`` = α at the table's middle delay (the JSON also
        carries ``alpha_model`` with ``alpha_factor`` and the table)."""
        nat = self.natural(theta)
        if "alpha_factor" in nat:
            nat["alpha"] = nat.pop("alpha_factor") * float(self.table[self.n_nominal])
        return dataclasses.replace(self.base, **nat)

    def theta0(self, law: LawConfig, alpha_factor: float = 1.0) -> np.ndarray:
        vals = []
        for n in self.names:
            v = alpha_factor if (n == "alpha" and self.alpha_model == "delay") else getattr(law, n)
            vals.append(math.log(v if v > 0 else THETA_START_IF_ZERO[n]))
        return np.clip(np.array(vals), self.lo, self.hi)

    def law_params(self, theta, delay_steps, xp=np) -> L.LawParams:
        """Per-episode LawParams (leading axis = episodes) for θ; differentiable under jax.numpy."""
        delay_steps = xp.asarray(delay_steps)
        n = delay_steps.shape[0]
        vals = {k: getattr(self.base, k) for k in L.LawParams._fields}
        for i, name in enumerate(self.names):
            vals[name] = xp.exp(theta[i])
        out = {k: xp.zeros(n) + v for k, v in vals.items()}
        if self.alpha_model == "delay":
            factor = vals["alpha"] if "alpha" in self.names else 1.0     # the θ slot "alpha" is alpha_factor here
            out["alpha"] = factor * xp.asarray(np.asarray(self.table))[delay_steps]
        return L.LawParams(**out)


def make_space(scenario: ScenarioConfig, base: LawConfig, tc: TuneConfig, *, n_max: int | None = None) -> Space:
    n_max = int(scenario.delay_steps[1]) if n_max is None else n_max
    table = tuple(alpha_table(scenario, n_max + ALPHA_TABLE_MARGIN).tolist()) if tc.alpha_model == "delay" else ()
    n_nom = int(round(0.5 * (scenario.delay_steps[0] + scenario.delay_steps[1])))
    # the starting gain stays at or below the smallest K_cr the scenario holds (λ_min at the longest delay)
    k0_max = smallest_critical_gain(scenario) if "k0" in tc.tuned else BOUNDS["k0"][1]
    return Space(base=base, names=tuple(tc.tuned), alpha_model=tc.alpha_model, table=table, n_nominal=n_nom,
                 control=scenario.control, k0_max=k0_max)


def calibrated_space(space: Space, theta, cal: dict) -> tuple:
    """``(space, θ)`` whose law uses the calibrated α(N) (or α) and β."""
    nb = cal.get("noise_bias") or {"noise_bias_gain": cal["beta"]}     # checkpoints from before the two terms
    base = dataclasses.replace(space.base, **{k: float(v) for k, v in nb.items()})
    if space.alpha_model == "delay":
        factor = space.natural(theta).get("alpha_factor", 1.0)
        return dataclasses.replace(space, base=base, table=tuple(np.asarray(cal["table"]) / factor),
                                   calibrated=True), theta
    i = list(space.names).index("alpha") if "alpha" in space.names else None
    th = np.asarray(theta, float).copy()
    if i is not None:
        th[i] = math.log(cal["table"][0])
    else:
        base = dataclasses.replace(base, alpha=float(cal["table"][0]))
    return dataclasses.replace(space, base=base, calibrated=True), th
