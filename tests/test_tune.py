"""Tuning: gradient through the MJX rollouts vs central finite differences, the objective, the
parameter space, tuned_params.json and resume-after-interrupt (small batches on CPU)."""
import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest

jax = pytest.importorskip("jax")
import jax.numpy as jnp  # noqa: E402

from diffscale import config, params, tune  # noqa: E402
from diffscale import law as L  # noqa: E402

LAW = config.LawConfig(alpha=10.0, window_samples=10, n_windows=2, n_windows_stable=2, timeout_s=3.0,
                       noise_floor_gain=0.8)
PAPER_LAW = dataclasses.replace(LAW, noise_floor_gain=0.0)
SC = config.ScenarioConfig(duration_s=3.0)
TC = dataclasses.replace(tune.SMOKE, iterations=4, val_episodes=4, test_episodes=8, eval_chunk=8, compare_episodes=8,
                         compare_delay_steps=(0, 6), baselines=(), temp_start=0.1, temp_end=0.05,
                         tuned=config.PAPER_TUNABLE)


@pytest.fixture(scope="module")
def runner():
    return tune.Runner(SC, PAPER_LAW, TC)


def test_space_roundtrip_and_bounds():
    sp = tune.make_space(SC, LAW, dataclasses.replace(TC, tuned=config.TUNABLE))
    th = sp.theta0(LAW)
    law = sp.law_config(th)
    for k in config.TUNABLE:
        assert math.isclose(getattr(law, k), getattr(LAW, k), rel_tol=1e-9)
    assert np.all(sp.lo < th) and np.all(th < sp.hi)
    lp = sp.law_params(th, np.array([3, 4, 5]), np)
    assert lp.alpha.shape == (3,) and np.allclose(lp.alpha, LAW.alpha)
    # κ = 0 (the paper's detector) cannot be a log value: θ starts at THETA_START_IF_ZERO, and the paper's
    # rows drop the entry so that they run with κ = 0 exactly
    paper = dataclasses.replace(LAW, noise_floor_gain=0.0)
    th0 = sp.theta0(paper)
    assert sp.law_config(th0).noise_floor_gain == pytest.approx(tune.THETA_START_IF_ZERO["noise_floor_gain"])
    sp2, th2 = dataclasses.replace(sp, base=paper).without("noise_floor_gain", th0)
    assert "noise_floor_gain" not in sp2.names and len(th2) == len(th0) - 1
    assert sp2.law_config(th2).noise_floor_gain == 0.0
    assert float(sp2.law_params(th2, np.array([3]), np).noise_floor_gain[0]) == 0.0


def _kcr_linear(m, tau, n_delay, h=0.005, dt=0.01):
    """Exact fixed-gain K_cr/λ of the discrete vertical loop: two Euler substeps of v' = a/m, a' = (u - a)/τ
    (MuJoCo's filter actuator), velocity measured at the tick and delayed n ticks, u = -K v (no drag)."""
    def radius(k):
        n = 3 + n_delay
        u = np.zeros(n)
        u[2 + n_delay if n_delay else 1] = -k
        A = np.eye(n)[:3]
        p, v, a = np.eye(n)[0], np.eye(n)[1], np.eye(n)[2]
        for _ in range(2):
            v = v + h * a / m
            p = p + h * v
            a = a + h * (u - a) / tau
        rows = [p, v, a] + ([np.eye(n)[1]] if n_delay else []) + [np.eye(n)[3 + j] for j in range(n_delay - 1)]
        return max(abs(np.linalg.eigvals(np.array(rows)))) - 1.0
    ks = np.linspace(1.0, 120.0, 2400)
    r = np.array([radius(k) for k in ks])
    return float(ks[np.argmax(r > 1e-7)])


def test_delay_alpha_model_is_the_measured_fixed_gain_boundary():
    """α_0(N) is MJX's fixed-gain K_cr/λ: it falls with the delay and equals the exact discrete loop with the
    vehicle's motor lag (which the old closed form α_theory(N + τ/T_s) got 1.45–2.3× wrong at N = 0–1)."""
    tab = tune.alpha_table(config.ScenarioConfig(), 12)
    assert np.all(np.diff(tab) <= 0) and tab[12] < 0.5 * tab[3]
    for n in (0, 1, 3):
        assert math.isclose(tab[n], _kcr_linear(0.42, 0.02, n), rel_tol=0.02), (n, tab[n])
    from diffscale.theory import alpha_prediction
    assert tab[0] > 2.0 * alpha_prediction(mass_kg=0.42, ts_s=0.01, delay_steps=2)
    sp = tune.make_space(config.ScenarioConfig(), LAW, dataclasses.replace(TC, alpha_model="delay"))
    lp = sp.law_params(np.log([1.5, 0.3, 2.0, 1.0, 0.05]), np.array([0, 3]), np)
    assert np.allclose(lp.alpha, 2.0 * tab[[0, 3]])


def test_k0_box_ends_at_the_scenario_smallest_critical_gain():
    """The tuned starting gain can never exceed the smallest fixed-gain K_cr of the scenario (λ_min at its longest
    delay): a law that starts above it oscillates from the first window (issue 12, 25 fps / 100 ms)."""
    from diffscale.tune.space import smallest_critical_gain
    sc = config.ScenarioConfig()
    tab = tune.alpha_table(sc, sc.delay_steps[1])
    k_min = smallest_critical_gain(sc)
    assert k_min == pytest.approx(min(tab[sc.delay_steps[0]:sc.delay_steps[1] + 1]) * sc.scale[0])
    assert k_min == pytest.approx(tab[sc.delay_steps[1]] * sc.scale[0])     # more delay, lower boundary
    hot = dataclasses.replace(LAW, k0=3.0 * k_min, alpha=2.0)
    sp = tune.make_space(sc, hot, dataclasses.replace(TC, alpha_model="delay", tuned=config.TUNABLE))
    i = sp.names.index("k0")
    assert math.exp(sp.hi[i]) == pytest.approx(k_min) and k_min < tune.BOUNDS["k0"][1]
    assert sp.law_config(sp.theta0(hot)).k0 <= k_min * (1 + 1e-9)            # the start is pulled inside
    # the bound follows the profile: a scale range reaching 3x lower, or a longer delay, lowers it
    wide = dataclasses.replace(sc, scale=(sc.scale[0] / 3.0, sc.scale[1]))
    assert smallest_critical_gain(wide) == pytest.approx(k_min / 3.0)
    late = dataclasses.replace(sc, delay_steps=(sc.delay_steps[0], sc.delay_steps[1] + 4))
    assert smallest_critical_gain(late) < k_min
    # a space that does not tune k0 keeps the fixed box
    sp_p = tune.make_space(sc, hot, dataclasses.replace(TC, alpha_model="delay", tuned=("d_thr", "alpha")))
    assert sp_p.k0_max == tune.BOUNDS["k0"][1]


def test_hard_objective_counts_failures():
    w = tune.ObjectiveWeights()
    m = {"estimated": np.array([1, 1, 0, 1], bool), "crashed": np.array([0, 0, 0, 1], bool),
         "scale_error": np.array([0.1, -0.1, np.nan, 0.0]), "t_est_s": np.array([10.0, 20.0, np.nan, 5.0]),
         "peak_amp_m": np.array([0.01, 0.02, 0.03, 0.5])}
    j, parts = tune.hard_objective(m, w, 40.0)
    assert parts["fail"] == 0.5
    le = math.log(1.1) ** 2 + math.log(0.9) ** 2
    assert math.isclose(parts["err"], le / 4, rel_tol=1e-9)
    assert math.isclose(parts["time"], (10 + 20 + 40 + 40) / 40 / 4)
    assert math.isclose(j, parts["err"] + w.failure * 0.5 + w.time * parts["time"] + w.amp * parts["amp"])


def test_a_fixed_law_is_evaluated_as_through_a_search_space(runner):
    """Runner.evaluate_law (a fixed LawConfig, no search space: the paper's row, the α-model comparison) runs the
    law that hard_eval runs at θ0 of a one-parameter space around it: the same per-episode parameters (constant α,
    and α(N) = factor · table[N]) and identical metrics on the same episodes."""
    law = dataclasses.replace(PAPER_LAW, d_thr=1.5)
    ep = runner.episodes("test", TC.test_episodes)
    sp = tune.Space(base=law, names=("d_thr",), alpha_model="constant", table=())
    f32 = lambda lp: [np.asarray(v, np.float32) for v in lp]
    fixed, spaced = f32(tune.fixed_law_params(law, ep.delay_steps)), f32(sp.law_params(sp.theta0(law), ep.delay_steps))
    for a, b in zip(fixed, spaced):
        np.testing.assert_array_equal(a, b)
    tab = np.linspace(20.0, 5.0, 16)
    sp_d = tune.Space(base=law, names=("alpha",), alpha_model="delay", table=tuple(tab))
    fixed, spaced = (f32(tune.fixed_law_params(law, ep.delay_steps, 1.3 * tab)),
                     f32(sp_d.law_params(np.log([1.3]), ep.delay_steps)))
    for a, b in zip(fixed, spaced):
        np.testing.assert_array_equal(a, b)
    m_law, m_space = runner.evaluate_law(law, ep), runner.hard_eval(sp.theta0(law), ep, space=sp)
    assert set(m_law) == set(m_space)
    for k in m_law:
        np.testing.assert_array_equal(m_law[k], m_space[k], err_msg=k)


def test_gradient_matches_central_differences(runner):
    """d J_soft / dθ_i from backprop through the checkpointed MJX scan vs central differences of the same
    smoothed objective (float32, step 0.02 in log units): relative error <= 10 % per component."""
    g_fn = runner.grad_fn()
    th = jnp.asarray(runner.space.theta0(PAPER_LAW), jnp.float32)
    ep = runner.episodes("train", TC.episodes)
    temp = jnp.float32(0.3)
    (j0, _), g = g_fn(th, ep, temp)
    compiled = g_fn._cache_size()
    g = np.asarray(g, float)
    assert np.all(np.isfinite(g))
    h = 0.02
    checked = 0
    for i, name in enumerate(runner.space.names):
        if abs(g[i]) < 1e-3 * np.abs(g).max():
            continue   # a (near-)zero component: FD is pure round-off there
        e = jnp.zeros_like(th).at[i].set(h)
        jp = float(g_fn(th + e, ep, temp)[0][0])
        jm = float(g_fn(th - e, ep, temp)[0][0])
        fd = (jp - jm) / (2 * h)
        assert abs(fd - g[i]) <= 0.10 * abs(fd), f"{name}: backprop {g[i]:.6g} vs central FD {fd:.6g}"
        checked += 1
    assert checked >= 3
    g_fn(th, ep, jnp.float32(0.2))            # another temperature (annealing) is a traced value too
    assert g_fn._cache_size() == compiled, "the gradient recompiled for new parameter or temperature values"


def test_gradient_through_the_noise_floor_matches_central_differences():
    """The same check with the noise-floor detector tuned (κ = noise_floor_gain in θ), on noisy VO where the
    floor matters: every component that is not (near) zero, κ's included, within 10 % of central FD."""
    sc = config.ScenarioConfig(duration_s=6.0, vo_velocity_noise_mps=0.05)
    law = dataclasses.replace(LAW, timeout_s=6.0, noise_floor_gain=0.5)
    tc = dataclasses.replace(TC, tuned=config.TUNABLE, train_duration_s=6.0, eval_duration_s=6.0)
    r = tune.Runner(sc, law, tc)
    g_fn = r.grad_fn()
    th = jnp.asarray(r.space.theta0(law), jnp.float32)
    ep = r.episodes("train", tc.episodes)
    temp = jnp.float32(0.3)
    (_, _), g = g_fn(th, ep, temp)
    g = np.asarray(g, float)
    assert np.all(np.isfinite(g))
    i_k = r.space.names.index("noise_floor_gain")
    assert abs(g[i_k]) >= 1e-3 * np.abs(g).max(), "the objective does not depend on κ"
    h = 0.02
    for i, name in enumerate(r.space.names):
        if abs(g[i]) < 1e-3 * np.abs(g).max():
            continue
        e = jnp.zeros_like(th).at[i].set(h)
        fd = (float(g_fn(th + e, ep, temp)[0][0]) - float(g_fn(th - e, ep, temp)[0][0])) / (2 * h)
        assert abs(fd - g[i]) <= 0.10 * abs(fd), f"{name}: backprop {g[i]:.6g} vs central FD {fd:.6g}"


def _read_history(out):
    from diffscale.io import read_csv
    return read_csv(Path(out) / "history.csv")


@pytest.fixture(scope="module")
def ref_run(tmp_path_factory):
    """One uninterrupted tiny tuning run with its report (the resume test's reference, the browser test's page)."""
    out = tmp_path_factory.mktemp("tune_ref")
    return out, tune.run(SC, TC, out, base=PAPER_LAW, progress=False, log=lambda s: None, report=True)


def test_tuning_report_in_a_browser(ref_run, open_in_browser, assert_clean):
    out, _ = ref_run
    res = open_in_browser(out / "report.html", "tuning_report")
    assert_clean(res)
    assert len(res["images"]) == 3             # loss curves, parameters, error distributions (no α comparison here)


def test_resume_after_interrupt_gives_the_same_run(tmp_path, ref_run):
    ref_dir, ref = ref_run
    with pytest.raises(KeyboardInterrupt):
        tune.run(SC, TC, tmp_path / "cut", base=PAPER_LAW, progress=False, stop_after=2, log=lambda s: None,
                 report=False)
    assert not (tmp_path / "cut" / "tuned_params.json").exists()
    ck = tune.Stages(tmp_path / "cut", True, json.loads((tmp_path / "cut" / "provenance.json").read_text())
                     ["run_key"]).get("gradient_ckpt")
    assert ck["it"] == 2                       # work before the interruption was kept
    res = tune.run(SC, TC, tmp_path / "cut", base=PAPER_LAW, resume=True, progress=False, log=lambda s: None,
                   report=False)
    np.testing.assert_array_equal(res["res"]["gradient"]["theta"], ref["res"]["gradient"]["theta"])
    h_ref, h_cut = _read_history(ref_dir), _read_history(tmp_path / "cut")
    for k in ("loss_soft", "d_thr", "alpha", "val_hard"):
        np.testing.assert_array_equal(h_cut[k], h_ref[k])
    # tuned_params.json loads as a LawConfig with the tuned values and carries held-out metrics
    doc = json.loads((tmp_path / "cut" / "tuned_params.json").read_text())
    law = config.load_law(tmp_path / "cut" / "tuned_params.json")
    th = res["res"]["gradient"]["theta"]
    assert math.isclose(law.d_thr, float(np.exp(th[0])), rel_tol=1e-6)
    assert {"git_rev", "config_hash", "created"} <= set(doc["provenance"])
    assert doc["metrics"]["episodes"] == TC.test_episodes
    tp = params.read_tuned(tmp_path / "cut" / "tuned_params.json")       # the one reader of the document
    assert tp.law == law and tp.alpha_model.mode == "constant" and tp.scenario_config() == SC
    assert tp.camera == {"rate_hz": SC.frame_rate_hz, "latency_s": tp.alpha_model.nominal_delay_steps / SC.rate_hz}
    assert params.read_tuned(tmp_path / "cut" / "params_paper.json").method == "paper"
    assert (tmp_path / "cut" / "config.json").exists()
    # the baseline comparison carries paired bootstrap intervals (the same test episodes for all methods)
    summ = json.loads((tmp_path / "cut" / "summary.json").read_text())["methods"]
    g = summ["gradient"]
    lo, hi = [math.inf if v is None else v for v in g["median_abs_scale_error_ci95"]]   # JSON: inf -> null
    assert lo <= hi           # (failures count as infinite errors in the interval, so it may be open above)
    assert "gradient_minus_this_median_ci95" in summ["paper"] and "gradient_minus_this_median_ci95" not in g


def test_tuned_params_carry_the_delay_model(tmp_path):
    sc = config.ScenarioConfig()
    sp = tune.make_space(sc, LAW, dataclasses.replace(TC, alpha_model="delay"))
    th = np.log([2.0, 0.25, 1.1, 1.5, 0.07])
    assert sp.natural(th)["alpha_factor"] == pytest.approx(1.1) and "alpha" not in sp.natural(th)
    tp = tune.make_tuned_params(sc, sp, th, {"median_abs_scale_error": 0.05},
                                {"git_rev": "abc", "config_hash": "def", "created": "now"}, method="gradient")
    p = params.write_tuned(tmp_path / "tuned_params.json", tp)
    assert params.read_tuned(p) == tp
    law = config.load_law(p)                 # a constant-α runtime gets α at the nominal delay
    tab = tune.alpha_table(sc, 12)
    assert math.isclose(law.alpha, 1.1 * tab[4], rel_tol=1e-9) and math.isclose(law.d_thr, 2.0, rel_tol=1e-9)
    doc = json.loads(p.read_text())
    assert doc["alpha_model"]["alpha_factor"] == pytest.approx(1.1) and "c" not in doc["alpha_model"]
    assert doc["camera"] == {"rate_hz": sc.frame_rate_hz, "latency_s": pytest.approx(4 / sc.rate_hz)}
    assert params.read_tuned(p).scenario_config() == sc
    lp = params.law_params(params.read_tuned(p), [3, 5])
    np.testing.assert_allclose(lp.alpha, 1.1 * tab[[3, 5]], rtol=1e-9)
    np.testing.assert_allclose(lp.d_thr, [2.0, 2.0], rtol=1e-9)


def test_cma_then_gradient_spends_the_same_budget_and_refines_cma_pick(tmp_path):
    """The combined method: CMA-ES on half the budget, the gradient from its pick on the other half; its total
    training budget equals every other method's, and its pick on validation is never worse than CMA-ES's half
    (the starting law is the refinement's validated iteration 0)."""
    tc = dataclasses.replace(TC, baselines=("paper", "cma", "cma_gradient"))
    res = tune.run(SC, tc, tmp_path / "t", base=PAPER_LAW, progress=False, log=lambda s: None, report=False)
    cg, grad = res["res"]["cma_gradient"], res["res"]["gradient"]
    assert cg["budget_episodes"] == grad["budget_episodes"] == tc.iterations * tc.episodes
    np.testing.assert_allclose(cg["candidates"][0]["theta"], cg["cma_half"]["theta"])
    assert cg["candidates"][0]["val"] == pytest.approx(cg["cma_half"]["val"])
    assert cg["val_uncalibrated"] <= cg["cma_half"]["val"] + 1e-12
    assert len(cg["history"]) == tc.iterations // 2
    summ = json.loads((tmp_path / "t" / "summary.json").read_text())["methods"]
    assert {"cma", "cma_gradient", "gradient"} <= set(summ)
    assert params.read_tuned(tmp_path / "t" / "params_cma_gradient.json").method == "cma_gradient"


class _MemStages:
    """Stages in memory: what the methods cache, without a run folder."""

    def __init__(self):
        self.d = {}

    def get(self, k):
        return self.d.get(k)

    def put(self, k, v):
        self.d[k] = v


def test_cma_half_is_the_prefix_of_the_full_search(runner):
    """The combined method's CMA-ES half, taken from the full CMA-ES run as it passes half the generations, is the
    search the half would have run on its own (same seed, episodes, candidates and validation), so the job does not
    search it twice."""
    from diffscale.tune.methods import cma_generations, cma_stage
    theta0 = runner.space.theta0(PAPER_LAW)
    budget = 4 * TC.baseline_episodes * TC.cma_popsize
    shared = _MemStages()
    full = cma_stage(runner, shared, theta0, budget, also={"cma_half": budget // 2})
    alone = cma_stage(runner, _MemStages(), theta0, budget // 2, key="cma_half")
    half = shared.get("cma_half")
    assert cma_generations(TC, budget // 2) == 2 and len(full["trace"]) == 4
    assert half["budget_episodes"] == alone["budget_episodes"] == budget // 2
    np.testing.assert_array_equal(half["theta"], alone["theta"])
    assert half["val"] == alone["val"] and half["trace"] == alone["trace"] == full["trace"][:2]


def test_covariance_row_runs_cma_es_with_the_covariance_detector_on_the_same_episodes(tmp_path):
    """``cma_covariance``: the comparison gets a CMA-ES row with the covariance detector, on its own environments
    (the detector is LawStatic structure) but the same seeds and budget as the others; its tuned document flies that
    detector, the others keep the run's; an unknown baseline is refused by name."""
    tc = dataclasses.replace(TC, baselines=("paper", "cma", "cma_covariance"))
    res = tune.run(SC, tc, tmp_path / "t", base=PAPER_LAW, progress=False, log=lambda s: None, report=False)
    cc, cm = res["res"]["cma_covariance"], res["res"]["cma"]
    assert cc["budget_episodes"] == cm["budget_episodes"]
    summ = json.loads((tmp_path / "t" / "summary.json").read_text())["methods"]
    assert {"cma", "cma_covariance", "gradient"} <= set(summ)
    assert summ["cma_covariance"]["episodes"] == summ["cma"]["episodes"] == tc.test_episodes
    # its own Runner's rollouts count in the job's timings (the phase is not reported as zero episodes/s)
    ph = res["timings"]["phases"]
    assert ph["cma_covariance"]["episodes"] == cc["budget_episodes"] + 2 * tc.val_episodes
    assert ph["cma"]["episodes"] == cm["budget_episodes"] + 2 * tc.val_episodes
    assert params.read_tuned(tmp_path / "t" / "params_cma_covariance.json").law.detector == "covariance"
    assert params.read_tuned(tmp_path / "t" / "params_cma.json").law.detector == "mean_abs"
    # the two rows differ in the detector only: not the same test numbers
    assert res["tests"]["cma_covariance"]["k_cr_est"].tolist() != res["tests"]["cma"]["k_cr_est"].tolist()
    with pytest.raises(ValueError, match="'covar' is not one of"):
        tune.TuneConfig(baselines=("paper", "covar"))


def test_cma_candidates_stay_in_the_search_box():
    """CMA-ES's mean can leave the box (the samples are mapped into it, the mean is not): the candidate that is
    validated and may ship is clipped to it, the best sample is kept as it is."""
    from diffscale.tune.methods import cma_candidates
    sp = tune.make_space(SC, PAPER_LAW, TC)
    best = 0.5 * (sp.lo + sp.hi)
    out = sp.hi + 0.3
    got = cma_candidates(best, out, sp)
    np.testing.assert_array_equal(got[0], best)
    np.testing.assert_array_equal(got[1], sp.hi)
    assert np.all(got[1] <= sp.hi) and np.all(got[1] >= sp.lo)


def test_shipped_method_is_the_best_validated_one():
    from diffscale.tune import TuneConfig, select_method
    res = {"gradient": {"val": 0.124}, "random": {"val": 0.0125}, "cma": {"val": 0.0136}}
    assert select_method(res) == ("random", {"gradient": 0.124, "random": 0.0125, "cma": 0.0136})
    assert select_method(res, "gradient")[0] == "gradient"
    assert select_method({"gradient": {"val": 0.01}, "random": {"val": 0.01}})[0] == "gradient"     # ties
    assert select_method({"gradient": {"val": 0.02}, "cma": {"val": float("nan")}})[0] == "gradient"
    with pytest.raises(ValueError, match="ship"):
        TuneConfig(ship="test")


def test_delay_calibration_recovers_alpha_per_delay_and_the_noise_slope():
    """Synthetic estimates K_cr = α(N) λ exp(−β ρ) · noise, with 5 % outliers: the fit returns α(N) within 1 %
    and the noise correction's coefficients (β, β_α, β₂) near the truth; a delay without enough episodes follows the
    base table's shape from its nearest calibrated neighbour; no estimate at all leaves the base table and β = 0."""
    rng = np.random.default_rng(5)
    n = 2000
    alpha = np.array([40.0, 30.0, 20.0, 15.0, 12.0, 10.0, 9.0, 8.0])
    base = 1.1 * alpha * np.linspace(1.0, 1.2, alpha.size)       # another shape: the calibration must fix it
    d = rng.integers(2, 7, n)                                    # delays 2..6 only
    lam = np.exp(rng.uniform(np.log(0.2), np.log(8.0), n))
    rho = rng.uniform(0.0, 1.5, n)
    beta, beta_a, beta_q = 0.4, -0.15, 0.1                        # slope 0.4 - 0.15 ln α(N), and a ρ² term
    k = alpha[d] * lam * np.exp(-(beta + beta_a * np.log(alpha[d])) * rho - beta_q * rho ** 2) \
        * np.exp(0.03 * rng.standard_normal(n))
    k[:100] *= 3.0                                               # outliers (a missed detection)
    ok = np.ones(n, bool)
    ok[100:130] = False                                          # failures are left out
    tab, nb = tune.fit_delay_calibration(k, lam, d, rho, ok, base)
    np.testing.assert_allclose(tab[2:7], alpha[2:7], rtol=0.01)
    assert abs(nb.noise_bias_gain - beta) < 0.05 and abs(nb.noise_bias_alpha_gain - beta_a) < 0.02
    assert abs(nb.noise_bias_quad - beta_q) < 0.03
    assert tab[7] == pytest.approx(base[7] * tab[6] / base[6])   # no episodes at delay 7
    assert tab[0] == pytest.approx(base[0] * tab[2] / base[2])
    # the law's estimate with the fitted coefficients undoes the bias (law.scale_estimate's formula)
    lp = L.LawParams(d_thr=1.0, p_gain=0.1, alpha=tab[d], k0=1.0, decrease_rate_per_s=0.1, **nb._asdict())
    slope = lp.noise_bias_gain + lp.noise_bias_alpha_gain * np.log(lp.alpha)
    est = k / lp.alpha * np.exp(slope * rho + lp.noise_bias_quad * rho ** 2)
    assert np.median(np.abs(est[130:] / lam[130:] - 1)) < 0.03
    tab1, nb1 = tune.fit_delay_calibration(k, lam, np.full(n, 3), rho, ok, base)    # one delay: no β_α
    assert nb1.noise_bias_alpha_gain == 0.0 and abs(nb1.noise_bias_gain - (beta + beta_a * np.log(tab1[3]))) < 0.05
    tab0, nb0 = tune.fit_delay_calibration(k, lam, d, rho, np.zeros(n, bool), base)
    np.testing.assert_array_equal(tab0, base)
    assert nb0 == tune.NoiseBias()
    # ρ ~ 1e-3 on every episode (a SITL profile's VO noise): no noise term is identifiable, α(N) alone
    tiny = 1e-3 * (1.0 + 0.5 * rng.standard_normal(n))
    tab2, nb2 = tune.fit_delay_calibration(alpha[d] * lam * np.exp(0.03 * rng.standard_normal(n)), lam, d, tiny, ok,
                                           base)
    assert nb2 == tune.NoiseBias()
    np.testing.assert_allclose(tab2[2:7], alpha[2:7], rtol=0.01)


def test_delay_calibration_drops_a_noise_term_beyond_the_laws_range():
    """A fit whose ρ² coefficient leaves LawConfig's ±10 (ρ spread just above the floor, an outlying curvature)
    drops that term and keeps the slope: every coefficient the calibration returns is a valid LawConfig."""
    rng = np.random.default_rng(2)
    n = 600
    alpha = np.array([40.0, 30.0, 20.0, 15.0, 12.0])
    d = rng.integers(2, 5, n)
    lam = np.exp(rng.uniform(np.log(0.3), np.log(5.0), n))
    rho = rng.uniform(0.0, 0.12, n)
    k = alpha[d] * lam * np.exp(-0.5 * rho + 40.0 * rho ** 2) * np.exp(0.01 * rng.standard_normal(n))
    tab, nb = tune.fit_delay_calibration(k, lam, d, rho, np.ones(n, bool), alpha)
    assert nb.noise_bias_quad == 0.0 and all(abs(v) <= tune.NOISE_BIAS_MAX for v in nb)
    config.LawConfig(**nb._asdict())                        # validates


def test_paper_row_keeps_the_thesis_detector_when_the_run_tunes_rms():
    """``--detector rms``: the paper's row (α calibration and its test) runs mean |u| (eq. 25), not the run's
    RMS detector, which is environment structure (LawStatic), not a per-episode law parameter."""
    r = tune.Runner(SC, dataclasses.replace(PAPER_LAW, detector="rms"), TC)
    assert r.eval_env.ls.detector == L.RMS
    assert r.paper_env.ls.detector == L.MEAN_ABS and r.paper_env is not r.eval_env
    assert r.paper_env.law_cfg.timeout_s == r.eval_env.law_cfg.timeout_s
    plain = tune.Runner(SC, PAPER_LAW, TC)
    assert plain.paper_env is plain.eval_env          # no second environment (no second compile) for the paper


ALPHA_9 = np.array([60.0, 30.0, 16.0, 12.0, 9.6, 8.0, 7.1, 6.0, 5.3])     # a synthetic α(N) table, N 0..8


def _calibration_draws(rng, n, rho_hi):
    """Synthetic calibration episodes: delays 2..8, λ log-uniform 0.2..8, ρ uniform 0..rho_hi."""
    d = rng.integers(2, 9, n)
    lam = np.exp(rng.uniform(np.log(0.2), np.log(8.0), n))
    return d, lam, rng.uniform(0.0, rho_hi, n)


def _estimate_at_rho(nb, alpha, rho, k):
    """The law's λ̂ (law.scale_estimate) at critical gain ``k`` with the correction ``nb`` and ν̂ chosen so that
    noise_ratio(K) = K ν̂ / (m D_thr) is ``rho``."""
    lp = L.LawParams(d_thr=1.0, p_gain=0.1, alpha=alpha, k0=1.0, decrease_rate_per_s=0.1, **nb._asdict())
    st = L.LawState(*([None] * len(L.LawState._fields)))._replace(fl_sum=np.sqrt(2.0) * rho * 0.42 / k,
                                                                   fl_n=np.ones_like(rho))
    static = L.static_from_config(config.LawConfig(), control="thrust", dt_s=0.01, mass_kg=0.42,
                                  max_thrust_n=1e6, max_tilt_rad=0.35)
    return L.scale_estimate(lp, static, st, k)


def test_delay_calibration_fits_a_quad_term_that_changes_with_the_delay():
    """Synthetic estimates whose ρ² bias changes sign with ln α(N) (low at short delays, high at long ones, as the
    envelope's 0.05 m/s episodes): ``quad_alpha=True`` recovers β₂ and β₂α and the law's own estimate
    (law.scale_estimate) undoes the bias at every delay; the default fit keeps β₂α = 0 and leaves the short delay
    biased."""
    rng = np.random.default_rng(11)
    n = 3000
    alpha = ALPHA_9
    d, lam, rho = _calibration_draws(rng, n, 0.9)
    beta, beta_a, beta_q, beta_qa = -0.3, 0.0, -1.5, 0.8
    la = np.log(alpha[d])
    k = alpha[d] * lam * np.exp(-(beta + beta_a * la) * rho - (beta_q + beta_qa * la) * rho ** 2) \
        * np.exp(0.02 * rng.standard_normal(n))
    ok = np.ones(n, bool)
    tab, nb = tune.fit_delay_calibration(k, lam, d, rho, ok, alpha, quad_alpha=True)
    np.testing.assert_allclose(tab[2:9], alpha[2:9], rtol=0.02)
    assert abs(nb.noise_bias_quad - beta_q) < 0.1 and abs(nb.noise_bias_quad_alpha_gain - beta_qa) < 0.05
    law_cfg = config.LawConfig(**nb._asdict())                 # a valid law
    assert law_cfg.noise_bias_quad_alpha_gain == pytest.approx(nb.noise_bias_quad_alpha_gain)

    def errors(tab, nb):
        return _estimate_at_rho(nb, tab[d], rho, k) / lam - 1.0

    e = errors(tab, nb)
    for n_ in (2, 8):
        assert abs(np.median(e[d == n_])) < 0.01
    tab3, nb3 = tune.fit_delay_calibration(k, lam, d, rho, ok, alpha)   # the default: one β₂ for every delay
    assert nb3.noise_bias_quad_alpha_gain == 0.0
    tail = (d == 2) & (rho > 0.6)
    assert abs(np.median(errors(tab3, nb3)[tail])) > 3 * abs(np.median(e[tail]))


@pytest.mark.parametrize("bad", [-0.001, float("nan"), float("inf")])
def test_amp_weight_flag_reaches_the_objective_and_bad_weights_name_the_key(bad, tmp_path, capsys, sweeps_script):
    """``--amp-weight`` replaces only w_a of the preset's weights; a negative or non-finite weight is refused
    before any work, naming the weight and its value."""
    tune_thresholds = sweeps_script("tune_thresholds")
    a = tune_thresholds.parse_args(["--amp-weight", "0.002"])
    assert a.amp_weight == 0.002
    w = dataclasses.replace(tune.PRESETS["cpu"].weights, amp=0.002)
    assert (w.amp, w.time, w.failure) == (0.002, tune.PRESETS["cpu"].weights.time, tune.PRESETS["cpu"].weights.failure)
    rc = tune_thresholds.main(["--amp-weight", str(bad), "--out", str(tmp_path / "t")])
    assert rc == 2 and f"weights.amp = {bad!r}" in capsys.readouterr().err
    assert not (tmp_path / "t").exists()


def test_amp_free_counts_only_the_peak_above_it_and_stays_out_of_old_configs():
    """``amp_free_m``: the amplitude term counts max(A − A_free, 0) / A_ref; 0 (the default) counts every peak and
    leaves config.json as before."""
    m = {"estimated": np.ones(4, bool), "crashed": np.zeros(4, bool), "scale_error": np.zeros(4),
         "t_est_s": np.full(4, 10.0), "peak_amp_m": np.array([0.01, 0.04, 0.15, 0.3])}
    _, p0 = tune.hard_objective(m, tune.ObjectiveWeights(), 40.0)
    _, p1 = tune.hard_objective(m, tune.ObjectiveWeights(amp_free_m=0.1), 40.0)
    assert math.isclose(p0["amp"], (0.01 + 0.04 + 0.15 + 0.3) / 0.05 / 4)
    assert math.isclose(p1["amp"], (0.05 + 0.2) / 0.05 / 4)
    assert "amp_free_m" not in tune.TuneConfig().to_dict()["weights"]
    w = tune.weights_with(tune.ObjectiveWeights(), {"amp_free_m": 0.1})
    assert w.amp_free_m == 0.1 and w.amp == tune.ObjectiveWeights().amp
    assert dataclasses.replace(tune.TuneConfig(), weights=w).to_dict()["weights"]["amp_free_m"] == 0.1


def test_a_profiles_objective_table_reaches_the_run_and_bad_entries_name_the_key(tmp_path, capsys, sweeps_script):
    """A scenario file's ``[objective]`` table replaces the preset's weights it names; an unknown name or a bad value
    is refused before any work, naming the file, the key and the value."""
    from diffscale import config
    src = (Path(__file__).parents[1] / "sweeps" / "scenarios" / "envelope.toml").read_text()
    good = tmp_path / "good.toml"
    good.write_text(src + "\n[objective]\namp_free_m = 0.1\n")
    assert config.load_profile_objective(good) == {"amp_free_m": 0.1}
    config.load_scenarios(good)                       # the scenario reader accepts (and ignores) the table
    assert config.load_profile_objective(None) == {}
    tune_thresholds = sweeps_script("tune_thresholds")
    for body, want in (("amp_free_m = -0.1", "objective.amp_free_m = -0.1"), ("amp_fre_m = 0.1", "objective.amp_fre_m")):
        bad = tmp_path / "bad.toml"
        bad.write_text(src + f"\n[objective]\n{body}\n")
        rc = tune_thresholds.main(["--scenarios", str(bad), "--out", str(tmp_path / "t")])
        err = capsys.readouterr().err
        assert rc == 2 and want in err and str(bad) in err, err
        assert not (tmp_path / "t").exists()


def test_calibration_tail_options_stay_out_of_old_configs_and_pin_the_noise_top():
    """The noise tail's options leave config.json (and so earlier runs' hashes) unchanged at their defaults and are
    recorded when set; noise_tail pins vo_noise_factor at the scenario's upper end and changes nothing else; its
    episodes come from a stream of their own."""
    d = tune.TuneConfig().to_dict()
    assert "calibration_tail_episodes" not in d and "calibration_quad_alpha" not in d
    d2 = dataclasses.replace(tune.TuneConfig(), calibration_tail_episodes=64, calibration_quad_alpha=True).to_dict()
    assert d2["calibration_tail_episodes"] == 64 and d2["calibration_quad_alpha"] is True
    with pytest.raises(ValueError):
        tune.TuneConfig(calibration_tail_episodes=-1)
    sc = dataclasses.replace(SC, vo_noise_factor=(0.5, 2.5))
    from diffscale.tune.calibration import noise_tail
    t = noise_tail(sc)
    assert t.vo_noise_factor == (2.5, 2.5) and dataclasses.replace(t, vo_noise_factor=sc.vo_noise_factor) == sc
    s = tune.seeds(0)
    assert len(set(s.values())) == len(s)


def test_calibrate_stage_adds_the_noise_tail_episodes_and_the_quad_term(tmp_path, monkeypatch):
    """``calibration_tail_episodes`` / ``calibration_quad_alpha``: the calibration fits the calibration batch plus that
    many episodes at the top VO noise (their noise is the scenario's highest) with the ln α gain on ρ², and the
    calibrated law carries the fitted β₂α."""
    from diffscale.tune import calibration as C
    sc = dataclasses.replace(SC, vo_noise_factor=(0.5, 2.5))
    tc = dataclasses.replace(TC, alpha_model="constant", calibration_episodes=8, calibration_tail_episodes=8,
                             calibration_quad_alpha=True)
    r = tune.Runner(sc, PAPER_LAW, tc)
    seen = {}
    real = C.fit_delay_calibration

    def spy(k_cr, scale, delay, rho, ok, base, **kw):
        seen.update(n=len(k_cr), **kw)
        tab, nb = real(k_cr, scale, delay, rho, ok, base, **kw)
        return tab, nb._replace(noise_bias_quad_alpha_gain=0.125)     # a marker the calibrated law must carry
    monkeypatch.setattr(C, "fit_delay_calibration", spy)
    theta = r.space.theta0(PAPER_LAW)
    got = C.calibrate_stage(r, tune.Stages(tmp_path, False, "x"), "m", theta)
    assert seen == {"n": 16, "quad_alpha": True}
    assert got["noise_bias"]["noise_bias_quad_alpha_gain"] == 0.125
    sp, th = tune.calibrated_space(r.space, theta, got)
    assert sp.law_config(th).noise_bias_quad_alpha_gain == 0.125
    tail = r.episodes("calibration_tail", 8, scenario=C.noise_tail(sc))
    cal = r.episodes("calibration", 8)
    from diffscale import scenarios
    factor = lambda ep: np.asarray(ep.vel_sigma_mps) / scenarios.noise_at_distance(sc, np.asarray(ep.scene_distance_m))[0]
    np.testing.assert_allclose(factor(tail), 2.5, rtol=1e-5)          # every tail episode at the top of the range
    assert factor(cal).min() < 2.0                                     # the calibration batch spans the range


def test_delay_calibration_records_its_rho_range_and_the_law_holds_rho_there():
    """The fit records the largest ρ of the episodes it kept (``noise_ratio_max``); the law's estimate holds ρ at
    that edge (a ρ beyond it reads as the edge: the fitted polynomial is not extrapolated), and 0 leaves ρ free."""
    rng = np.random.default_rng(5)
    n = 2000
    alpha = ALPHA_9
    d, lam, rho = _calibration_draws(rng, n, 0.8)
    k = alpha[d] * lam * np.exp(0.3 * rho - 0.5 * rho ** 2) * np.exp(0.02 * rng.standard_normal(n))
    tab, nb = tune.fit_delay_calibration(k, lam, d, rho, np.ones(n, bool), alpha)
    assert nb.noise_bias_quad != 0.0
    assert 0.79 < nb.noise_ratio_max <= float(rho.max())
    assert tune.fit_delay_calibration(k, lam, d, np.zeros(n), np.ones(n, bool), alpha)[1].noise_ratio_max == 0.0

    def estimate(rho_now, rho_max):
        return float(_estimate_at_rho(nb._replace(noise_ratio_max=rho_max), 10.0, np.float64(rho_now), 5.0))
    edge = nb.noise_ratio_max
    assert estimate(1.5, edge) == pytest.approx(estimate(edge, edge), rel=1e-12)
    assert estimate(0.5 * edge, edge) == pytest.approx(estimate(0.5 * edge, 0.0), rel=1e-12)
    assert estimate(1.5, 0.0) != pytest.approx(estimate(1.5, edge), rel=1e-3)
    with pytest.raises(config.ConfigError, match="noise_ratio_max"):
        config.LawConfig(noise_ratio_max=-1.0)


def test_later_phases_reuse_the_hard_law_programs_of_the_first(tmp_path, monkeypatch):
    """The tuning job compiles each hard-law rollout program once: once the paper stage has run the evaluation
    program, the validation, the wide-delay α comparison (its delay line is the evaluation environment's), the
    calibration and the test trace no new rollout (each trace is a compile: ~8 s on an H100 at gpu_x10)."""
    from diffscale import rollout
    tc = dataclasses.replace(TC, compare_alpha_models=True, alpha_model="delay")
    r = tune.Runner(SC, PAPER_LAW, tc)
    stages = tune.Stages(tmp_path, False, "reuse")
    traces = []
    real = rollout.run_episode
    monkeypatch.setattr(rollout, "run_episode", lambda env, *a, **k: (traces.append(env), real(env, *a, **k))[1])
    paper = tune.paper_stage(r, stages)
    first = len(traces)
    theta = paper["theta"]
    r.hard_eval(theta, r.episodes("val", tc.val_episodes))
    got = tune.alpha_model_stage(r, stages, r.space.law_config(theta))
    assert np.isfinite(got["constant"]["k_cr_est"]).any()
    assert set(np.asarray(got["delay"]["delay_steps"]).tolist()) <= set(range(0, 7))
    tune.calibrate_stage(r, stages, "paper_theta", theta)
    tune.test_stage(r, stages, "paper_theta", theta)
    assert len(traces) == first, [e.scenario.delay_steps for e in traces[first:]]


def test_compile_ahead_compiles_the_runs_hard_law_programs_off_the_main_thread(tmp_path, monkeypatch):
    """With compile_ahead the job's hard-law programs (evaluation, random search's training batch) are traced and
    compiled in the background threads while the main thread works; each call then finds its executable (a call
    whose arguments did not match the one compiled ahead would trace it again on the main thread)."""
    import threading

    from diffscale import rollout
    traces = []
    real = rollout.run_episode

    def spy(env, ep, lp, record=False):
        traces.append((threading.current_thread().name, record, env.n_steps))
        return real(env, ep, lp, record)
    monkeypatch.setattr(rollout, "run_episode", spy)
    # durations of their own: programs no other test has compiled in this process
    tc = dataclasses.replace(TC, baselines=("random",), train_duration_s=2.9, eval_duration_s=3.1)
    res = tune.run(SC, tc, tmp_path / "ahead", base=PAPER_LAW, progress=False, log=lambda s: None, report=False,
                   compile_ahead=True)
    assert np.isfinite(res["summaries"]["random"]["median_abs_scale_error"])
    t = res["timings"]
    assert t["compile_ahead"] and t["compiles"] >= 2 and t["compile_s"] > 0      # at least these two programs
    hard = [t for t in traces if not t[1]]                   # record=True: the α_0(N) table's probes
    assert {n for _, _, n in hard} == {290, 310}             # the training and the evaluation program
    assert all(name.startswith("compile-ahead") for name, _, _ in hard), hard
