"""Velocity-command mode (issue 12 item 6): the shipped SITL velocity artifact's law estimates on its own profile.

The profile (``deploy/calibration/sitl_velocity_profile.toml``) is what ``make sitl-artifact-velocity`` identified
and tuned on; the law and its α(N) are those of ``deploy/estimator_sitl_velocity.json`` (the pipeline's output).
Before ``LawConfig.step2 = "fallback"`` the study's law timed out in 56 % of this profile's episodes: the
paper's slow decrease from the detected gain lets the velocity loop saturate, and the saturated oscillation outlives
K_cr (docs/sitl/velocity_mode.md). The same law with the paper's step 2 is the contrast: it must do much worse here,
or the check would not be about the fall back.
"""
import dataclasses
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("jax")

from deploy.artifact import load_artifact  # noqa: E402
from diffscale import config, montecarlo  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
PROFILE = ROOT / "deploy" / "calibration" / "sitl_velocity_profile.toml"
ARTIFACT = ROOT / "deploy" / "estimator_sitl_velocity.json"
EPISODES = 8
#: the shipped law on this profile: 2.3 % median, p90 5.7 %, 0.2 % failures on 1024 test episodes (the tuning's own
#: test, docs/sitl/velocity_mode.md, session 14); a regression that breaks the velocity law (time-outs, k_down far below K_cr) lands
#: far beyond: median within MEDIAN_TOL and at most MAX_BEYOND of the episodes beyond WIDE_TOL
MEDIAN_TOL = 0.08
WIDE_TOL = 0.15
MAX_BEYOND = 2


def _run(law, alpha_by_delay):
    sc = config.load_scenarios(PROFILE)
    m = montecarlo.evaluate(sc, law, EPISODES, seed=4321, alpha_by_delay=alpha_by_delay)
    ok = m["estimated"].astype(bool)
    err = np.where(ok, np.abs(np.nan_to_num(m["scale_error"], nan=1.0)), 1.0)   # a failure counts as 100 %
    return ok, err, m


def test_velocity_artifact_estimates_on_its_profile_and_needs_the_fall_back():
    art = load_artifact(ARTIFACT)
    assert art.control == "velocity" and art.law.step2 == "fallback"
    table = art.provenance["alpha_model"]["alpha_by_delay_steps"]
    ok, err, m = _run(art.law, table)
    assert ok.all(), f"{int((~ok).sum())} of {EPISODES} episodes without an estimate"
    assert np.median(err) <= MEDIAN_TOL and np.sum(err > WIDE_TOL) <= MAX_BEYOND, (np.round(err, 3), m["scale"])
    assert np.nanmax(m["t_est_s"]) <= art.law.timeout_s
    ok_p, err_p, _ = _run(dataclasses.replace(art.law, step2="decrease"), table)
    assert np.median(err_p) > 2 * max(np.median(err), 0.05), (np.round(err_p, 3), ok_p)
