"""What defines a tuning run: :class:`TuneConfig` (validated on construction), its :data:`PRESETS` and the
disjoint episode streams' seeds (:func:`seeds`)."""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

from ..config import PAPER_TUNABLE, TUNABLE
from ..montecarlo import CALIBRATION_SEED_OFFSET
from .objectives import ObjectiveWeights

SEED_MAX = 2 ** 31 - 1               # seeds(): seed * 10_007 + offsets stays a valid PRNG seed


#: the comparison's rows besides the gradient: cma_gradient is CMA-ES then the gradient, cma_covariance CMA-ES with the
#: covariance detector (its own environments)
BASELINES = ("paper", "random", "cma", "cma_gradient", "cma_covariance")


#: fields added after runs were first recorded, with the value those runs used (to_dict omits them at that value)
ADDED_LATER = {"calibration_tail_episodes": 0, "calibration_quad_alpha": False}
WEIGHTS_ADDED_LATER = {"amp_free_m": 0.0}


@dataclass(frozen=True)
class TuneConfig:
    """Everything that defines a tuning run (saved in ``config.json``)."""
    seed: int = 0
    episodes: int = 48                 # training episodes per gradient iteration
    iterations: int = 24                # 24 x 48: make demo ~4 min on 2 CPU cores (README); 16 left the median at 5.2 %
    train_duration_s: float = 25.0     # training episodes (the law's timeout there = this)
    eval_duration_s: float = 35.0      # validation/test episodes (hard law); no estimate by then = failure
    val_episodes: int = 128            # = eval_chunk: validation and test share one compiled shape
    test_episodes: int = 1024
    calibration_episodes: int = 256    # the paper's α regression batch
    # the noise correction's calibration (calibrate_stage) sees the top of the noise range: this many more episodes
    # with vo_noise_factor at its upper end (own stream), and the rho^2 term's ln alpha gain (calibration_quad_alpha);
    # 0 / False: as before (config.json leaves them out then, so earlier runs keep their hash)
    calibration_tail_episodes: int = 0
    calibration_quad_alpha: bool = False
    eval_chunk: int = 128              # episodes per compiled hard-evaluation call
    tuned: tuple = PAPER_TUNABLE        # TUNABLE: also the noise floor's κ (sweeps/tune_thresholds.py --detector floor)
    alpha_model: str = "delay"         # α(N) = alpha_factor α_0(N) (alpha_table), or "constant" (the paper's)
    ship: str = "best_validation"      # which tuned law tuned_params.json carries (select_method)
    surrogate_mode: str = "soft"       # or "st"
    temp_start: float = 0.1
    temp_end: float = 0.02
    lr: float = 0.1                    # adam, in log-parameter units
    warmup_iterations: int = 2
    clip_norm: float = 1.0
    val_every: int = 4
    patience: int = 3                  # validation checks without improvement before stopping
    checkpoint_every: int = 2
    remat_ticks: int = 250             # ticks per jax.checkpoint chunk
    cma_sigma: float = 0.3
    cma_popsize: int = 8
    baseline_episodes: int = 12        # episodes per candidate for random search / CMA-ES
    rs_box: float = 1.4                # random search: θ0 ± rs_box (log units, ×/÷ 4)
    baselines: tuple = BASELINES       # every comparison row (BASELINES); a subset runs fewer
    compare_alpha_models: bool = True  # α(N) vs constant α on a wide-delay distribution
    calibrate: bool = True             # per-delay α(N) and noise_bias_gain calibrated after each search
    compare_delay_steps: tuple = (0, 12)
    compare_episodes: int = 128
    weights: ObjectiveWeights = field(default_factory=ObjectiveWeights)

    def __post_init__(self):
        bad = [k for k in self.tuned if k not in TUNABLE]
        if bad or not self.tuned:
            raise ValueError(f"tuned = {self.tuned!r}: expected a non-empty subset of {TUNABLE}")
        if self.alpha_model not in ("constant", "delay"):
            raise ValueError(f"alpha_model = {self.alpha_model!r}: expected 'constant' or 'delay'")
        if self.surrogate_mode not in ("soft", "st"):
            raise ValueError(f"surrogate_mode = {self.surrogate_mode!r}: expected 'soft' or 'st'")
        bad = [k for k in self.baselines if k not in BASELINES]
        if bad:
            raise ValueError(f"baselines = {self.baselines!r}: {bad[0]!r} is not one of {BASELINES}")
        if self.ship not in ("best_validation", "gradient"):
            raise ValueError(f"ship = {self.ship!r}: expected 'best_validation' or 'gradient'")
        if isinstance(self.calibration_tail_episodes, bool) or int(self.calibration_tail_episodes) < 0:
            raise ValueError(f"calibration_tail_episodes = {self.calibration_tail_episodes!r}: expected >= 0")
        for k in ("episodes", "iterations", "val_episodes", "test_episodes", "calibration_episodes",
                  "eval_chunk", "val_every", "checkpoint_every", "remat_ticks", "cma_popsize",
                  "baseline_episodes"):
            if int(getattr(self, k)) < 1:
                raise ValueError(f"{k} = {getattr(self, k)!r}: expected >= 1")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or not 0 <= self.seed <= SEED_MAX:
            raise ValueError(f"seed = {self.seed!r}: expected an integer 0..{SEED_MAX}")
        for k in ("train_duration_s", "eval_duration_s", "temp_start", "temp_end", "lr", "clip_norm", "cma_sigma",
                  "rs_box"):
            v = getattr(self, k)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise ValueError(f"{k} = {v!r}: expected a finite number > 0")

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        for k, v in ADDED_LATER.items():
            if d[k] == v:
                del d[k]
        for k, v in WEIGHTS_ADDED_LATER.items():
            if d["weights"].get(k) == v:
                del d["weights"][k]
        d["tuned"], d["baselines"] = list(self.tuned), list(self.baselines)
        d["compare_delay_steps"] = list(self.compare_delay_steps)
        return d


PRESETS = {
    # fits <= 15 min on a 2-core CPU (measured; see README)
    "cpu": TuneConfig(),
    # one H100: thousands of episodes
    "gpu": TuneConfig(episodes=1024, iterations=30, train_duration_s=30.0, eval_duration_s=45.0, val_episodes=1024,
                      test_episodes=4096, calibration_episodes=1024, eval_chunk=1024, baseline_episodes=128,
                      cma_popsize=8, val_every=5, patience=3, checkpoint_every=5, compare_episodes=1024,
                      remat_ticks=300),
    # one H100, ten times the gpu preset's training budget (30 x 10 240 episodes per method, 1280 per CMA-ES / random
    # candidate): the GPU is launch-bound at 1024 episodes a call, so ten times the episodes cost far less than ten
    # times the wall; validation and test 4x larger
    "gpu_x10": TuneConfig(episodes=10240, iterations=30, train_duration_s=30.0, eval_duration_s=45.0,
                          val_episodes=4096, test_episodes=16384, calibration_episodes=4096, eval_chunk=4096,
                          baseline_episodes=1280, cma_popsize=8, val_every=5, patience=3, checkpoint_every=5,
                          compare_episodes=4096, remat_ticks=300),
}

# seconds, every phase but the baselines' comparison table: checks that a job runs end to end (benchmark --quick, the
# multi-process test), never a measurement
SMOKE = TuneConfig(episodes=4, iterations=2, train_duration_s=3.0, eval_duration_s=3.0, val_episodes=8, test_episodes=16,
                   calibration_episodes=16, eval_chunk=16, baseline_episodes=2, cma_popsize=4, val_every=2,
                   checkpoint_every=1, remat_ticks=100, baselines=("paper", "random", "cma"),
                   compare_alpha_models=False, alpha_model="constant")


def seeds(seed: int) -> dict:
    """Disjoint episode streams of one run."""
    return {"train": seed * 10_007 + 101, "val": seed * 10_007 + 202, "test": seed * 10_007 + 303,
            "baseline": seed * 10_007 + 404, "calibration": seed + CALIBRATION_SEED_OFFSET,
            "calibration_tail": seed + 2 * CALIBRATION_SEED_OFFSET - 3}
