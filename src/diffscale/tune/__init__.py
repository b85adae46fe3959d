r"""Tuning the estimator law: objective, gradient descent through MJX rollouts, baselines, checkpoints.

**Parameters and reparametrization.** The tuned parameters are a subset of
``config.TUNABLE = (d_thr, p_gain, alpha, k0, decrease_rate_per_s, noise_floor_gain)`` (``PAPER_TUNABLE``: the
first five, the thesis' detector with κ = 0); all are positive, so the optimizer
works on ``θ = log x`` (``x = exp θ``), projected onto a box ``[log lo, log hi]`` per parameter
(:data:`BOUNDS`) after each step. With ``alpha_model="delay"`` the ``alpha`` slot holds the
dimensionless multiplier ``alpha_factor`` (:data:`ALPHA_FACTOR_BOUNDS`; named so in ``Space.natural``, the
history, ``summary.json`` and ``tuned_params.json``) and each episode uses
``α(N) = alpha_factor · α_0(N)`` (:func:`alpha_table`): ``α_0(N)``
is the *fixed-gain* critical gain per unit scale of this scenario's closed loop (vehicle, motor lag,
camera rate, the VO's velocity filter) at a camera-to-command delay of ``N`` control ticks, measured in
MJX by :mod:`diffscale.twin`; ``alpha_factor`` absorbs only where the detector fires relative to it. ``N`` is
the vehicle's identified latency (``deploy.identify``). An earlier closed form, ``α_theory(N + τ_motor/T_s)``,
counted the motor lag as dead time and was 1.45–2.3× low at N = 0–1 (README, twin agreement).

**Calibration** (``TuneConfig.calibrate``): after each search, the method's α(N) and ``noise_bias_gain`` β are
fitted on the calibration episodes (:func:`calibrate_stage`: ``log(K_cr/λ) = log α(N) − β ρ``, ρ the law's measured
noise-to-threshold ratio), as the thesis calibrates α, but per delay and with the noise level; every method is
re-validated and tested with its calibration.

**Objective** (per episode ``i``, averaged over the scenario distribution):

.. math::

    J = \frac{1}{n}\sum_i \Big[ e_i \min\big(\log^2(\hat\lambda_i/\lambda_i),\,c_{e}\big)
        + (1-e_i)\,w_f \Big]
        + w_t \frac{1}{n}\sum_i \frac{t_{est,i}}{t_{max}}
        + w_a \frac{1}{n}\sum_i \frac{\max(A_i - A_{free},\,0)}{A_{ref}}

``e_i`` = 1 if the episode produced an estimate without crashing (else a failure: crash, NaN or no
detection within the time limit ``t_max``; failed episodes count ``t_est = t_max``), ``A_i`` the peak
vertical oscillation amplitude while adapting (m), ``A_free`` 0 unless a vehicle profile's ``[objective]`` table
sets it (``amp_free_m``). Weights: :class:`ObjectiveWeights`. The *hard*
objective evaluates this on the hard law; the *soft* objective on the surrogate (:mod:`surrogate`),
where ``λ̂``, ``t_est`` and ``A`` are smooth in θ and ``e_i`` comes from the hard skeleton (no gradient).

**Gradient.** ``jax.value_and_grad`` of the soft objective through the whole closed loop, the time
loop rematerialized in chunks of ``remat_ticks`` (``jax.checkpoint``); the physics step's reverse-mode
derivative is the closed form of :mod:`diffscale.freebody` (the forward pass is ``mjx.step``). Measured
for 4096 episodes × 60 s on one H100: 4.4 s, peak 1.21 GiB (README, Performance).

**Protocol.** Train, validation, test and calibration episodes come from disjoint seeds
(:func:`seeds`). Every method (paper defaults, random search, CMA-ES, gradient) gets the same budget
of training episode-rollouts, proposes a few candidates, the one with the best *hard* objective on the
validation episodes is kept, and all kept candidates are evaluated with the hard law on the same test
episodes. Everything is deterministic given the seed; a run interrupted at any point resumes from its
last checkpoint (:func:`run`) with the same numbers.

**Modules** (the data flow, in the order of a run): :mod:`.config` (:class:`TuneConfig`, :data:`PRESETS`,
:func:`seeds`), :mod:`.objectives` (:class:`ObjectiveWeights`, the hard and soft objectives), :mod:`.space`
(:class:`Space`, :func:`alpha_table`, :func:`calibrated_space`), :mod:`.runner` (:class:`Runner`: episodes,
hard evaluations, the gradient), :mod:`.checkpoints` (:class:`Stages`), :mod:`.methods` (paper, gradient, random
search, CMA-ES), :mod:`.calibration`, :mod:`.evaluation` (test episodes, α models), :mod:`.results` (summaries,
the shipped method, ``tuned_params.json``) and :mod:`.job` (:func:`run`).
"""
from .calibration import (CAL_MIN_EPISODES, CALIBRATED_NOTE, NOISE_BIAS_MAX, RHO_SPREAD_MIN, NoiseBias, calibrate_stage,
                          fit_delay_calibration)
from .checkpoints import Stages
from .config import PRESETS, SEED_MAX, SMOKE, TuneConfig, seeds
from .evaluation import alpha_model_stage, test_law_stage, test_stage
from .job import PhaseClock, run
from .methods import cma_stage, gradient_stage, lr_schedule, paper_stage, random_stage
from .objectives import ObjectiveWeights, hard_objective, soft_objective_fn, weights_with
from .results import SHIP_RULES, band_summary, law_tuned_params, make_tuned_params, method_summary, select_method
from .runner import Runner, _grad_fn, fixed_law_params
from .space import (ALPHA_FACTOR_BOUNDS, ALPHA_TABLE_MARGIN, BOUNDS, THETA_START_IF_ZERO, Space, alpha_table,
                    calibrated_space, make_space)

__all__ = ["ALPHA_FACTOR_BOUNDS", "ALPHA_TABLE_MARGIN", "BOUNDS", "CALIBRATED_NOTE", "CAL_MIN_EPISODES", "PRESETS", "SMOKE",
           "SEED_MAX", "SHIP_RULES", "THETA_START_IF_ZERO", "ObjectiveWeights", "PhaseClock", "Runner", "Space",
           "Stages", "TuneConfig", "alpha_model_stage", "alpha_table", "band_summary", "calibrate_stage",
           "NOISE_BIAS_MAX", "NoiseBias", "RHO_SPREAD_MIN", "calibrated_space", "cma_stage", "fit_delay_calibration", "fixed_law_params", "gradient_stage",
           "hard_objective", "law_tuned_params", "weights_with", "lr_schedule", "make_space", "make_tuned_params", "method_summary",
           "paper_stage", "random_stage", "run", "seeds", "select_method", "soft_objective_fn", "test_law_stage",
           "test_stage"]
