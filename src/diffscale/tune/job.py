"""The whole tuning job (:func:`run`): the stages in order, timed per phase, and the run folder's outputs."""
from __future__ import annotations

import contextlib
import threading
import time
from typing import Callable

import numpy as np

from .. import io as dio
from .. import outputs
from ..config import LawConfig, ScenarioConfig, to_dict
from ..montecarlo import abs_errors_with_failures, bootstrap_median
from ..params import AlphaModel, write_tuned
from .calibration import calibrate_stage
from .checkpoints import Stages
from .config import TuneConfig
from .evaluation import alpha_model_stage, test_law_stage, test_stage
from .methods import cma_gradient_stage, cma_stage, gradient_stage, paper_stage, random_stage
from .results import (TUNED_METHODS, _alpha_cmp_summary, band_summary, law_tuned_params, make_tuned_params,
                      method_summary, select_method)
from .runner import Runner
from .space import calibrated_space


class PhaseClock:
    """Wall time and rollout episodes per phase of a tuning run (``timings.json``'s ``phases``): where a
    user waits, and whether each phase keeps the device busy (episodes/s)."""

    def __init__(self, runners: list):
        self.runners, self.rows = runners, {}      # the job's Runner and those of other detectors, added as made

    def episodes(self) -> dict:
        """Rollout episodes of every runner so far, by kind (train / eval)."""
        out = {}
        for rn in self.runners:
            for k, v in rn.rollout_episodes.items():
                out[k] = out.get(k, 0) + v
        return out

    @contextlib.contextmanager
    def __call__(self, name: str):
        t0, n0 = time.perf_counter(), sum(self.episodes().values())
        try:
            yield
        finally:
            row = self.rows.setdefault(name, {"wall_s": 0.0, "episodes": 0})
            row["wall_s"] += time.perf_counter() - t0
            row["episodes"] += sum(self.episodes().values()) - n0
            row["episodes_per_s"] = row["episodes"] / row["wall_s"] if row["wall_s"] > 0 else float("nan")


def run(scenario: ScenarioConfig, tc: TuneConfig, out, *, base: LawConfig | None = None, resume: bool = False,
        overwrite: bool = False, allow_code_change: bool = False, argv=None, progress: bool = True,
        stop_after: int | None = None, log: Callable[[str], None] = print, report: bool = True,
        compile_ahead: bool | None = None) -> dict:
    """The whole tuning job; writes ``out/`` (see ``sweeps/tune_thresholds.py``). Returns the results.

    ``out`` is claimed first (:func:`diffscale.outputs.claim`): a folder another process writes, or one
    holding another run, is refused before anything is written; ``resume`` continues the run of the same
    configuration and code in it (``allow_code_change``: also after a code change); ``overwrite`` moves
    what the folder holds aside.

    Several processes (:mod:`diffscale.distributed`): every process runs the whole job on the same inputs,
    the hard-law batches sharded over all their devices (the gradient is computed on each process's own);
    process 0 owns ``out``, the others work in a scratch copy of its ``state/`` and write no report.

    ``compile_ahead``: a fresh run compiles its programs in two background threads while the device works
    (:meth:`Runner.compile_ahead`); the same executables, the same results. Default: ``$DIFFSCALE_COMPILE_AHEAD``
    (1 / 0) where set, else on unless the backend is the CPU (there compiles and rollouts share the cores)."""
    from .. import distributed
    base = base or LawConfig()
    cfg = {"scenarios": scenario.to_dict(), "law_base": to_dict(base), "tune": tc.to_dict()}
    with distributed.claim(out, "tune", cfg, mirror="state", resume=resume, overwrite=overwrite,
                           allow_code_change=allow_code_change, argv=argv) as rf:
        with _ahead(compile_ahead, resume) as submit:
            return _run(scenario, tc, rf, base, cfg, resume=resume, argv=argv, progress=progress,
                        stop_after=stop_after, log=log, report=report and distributed.is_writer(), submit=submit)


class CompileCounter:
    """XLA compiles of this process (count, seconds summed over threads; a persistent-cache hit counts, briefly), from
    JAX's compile event: ``timings.json``'s ``compiles`` / ``compile_s`` are a run's difference."""
    EVENT = "/jax/core/compile/backend_compile_duration"
    count, seconds, _on = 0, 0.0, False
    _lock = threading.Lock()

    @classmethod
    def read(cls) -> tuple[int, float]:
        if not cls._on:
            import jax
            jax.monitoring.register_event_duration_secs_listener(cls._event)
            cls._on = True
        return cls.count, cls.seconds

    @classmethod
    def _event(cls, event: str, duration: float, **_):
        if event == cls.EVENT:
            with cls._lock:
                cls.count += 1
                cls.seconds += float(duration)


#: background threads that compile ahead (Runner.compile_ahead): the gradient and the first evaluation program
#: at once, then the rest
AHEAD_THREADS = 2


@contextlib.contextmanager
def _ahead(on: bool | None, resume: bool):
    """``submit`` of a thread pool for compiles ahead, or None (off, or a resumed run: its stages may be done)."""
    import os

    import jax
    if on is None:
        env = os.environ.get("DIFFSCALE_COMPILE_AHEAD", "").strip()
        on = env not in ("0", "false", "no", "off") if env else jax.default_backend() != "cpu"
    if not on or resume:
        yield None
        return
    from concurrent.futures import ThreadPoolExecutor
    pool = ThreadPoolExecutor(AHEAD_THREADS, thread_name_prefix="compile-ahead")
    try:
        yield pool.submit
    finally:
        from .. import rollout
        pool.shutdown(wait=False, cancel_futures=True)     # one still compiling finishes into JAX's cache
        rollout.clear_ahead()


def _run(scenario: ScenarioConfig, tc: TuneConfig, rf: "outputs.RunFolder", base: LawConfig, cfg: dict, *,
         resume: bool, argv, progress: bool, stop_after: int | None, log: Callable[[str], None],
         report: bool, submit=None) -> dict:
    t_start = time.perf_counter()
    c0 = CompileCounter.read()
    out = rf.path
    prov = dio.write_resolved_config(out, cfg, argv, run=rf)
    stages = Stages(out, resume, rf.run_key)
    r = Runner(scenario, base, tc, submit=submit)
    covariance = "cma_covariance" in tc.baselines and r.base.detector != "covariance"
    rc = None
    if covariance and submit is not None:      # its programs too, long before its phase
        rc = r.with_detector("covariance")
        rc.compile_ahead(submit, paper=False, grad=False)
    stamps = {}
    phase = PhaseClock([r])

    log("[1/6] paper defaults: alpha calibration (zero-intercept regression)")
    with phase("paper"):
        paper = paper_stage(r, stages)
    log(f"      alpha_fit = {paper['alpha_fit']:.3f}, R^2 = {paper['r2_zero_intercept']:.3f}")
    theta0 = paper["theta"]
    log(f"[2/6] gradient descent ({tc.surrogate_mode}, alpha model {tc.alpha_model}): "
        f"{tc.iterations} x {tc.episodes} episodes of {tc.train_duration_s:g} s")
    with phase("gradient"):
        grad = gradient_stage(r, stages, theta0, progress=progress, stop_after=stop_after, log=log)
    stamps["tuned_params_s"] = time.perf_counter() - t_start
    budget = int(grad["budget_episodes"])
    res = {"paper": paper, "gradient": grad}
    if "random" in tc.baselines:
        log(f"[3/6] random search, {budget} episodes")
        with phase("random"):
            res["random"] = random_stage(r, stages, theta0, budget)
    if "cma" in tc.baselines:
        log(f"[4/6] CMA-ES, {budget} episodes")
        with phase("cma"):
            res["cma"] = cma_stage(r, stages, theta0, budget,   # cma_half is a prefix of this search
                                   also={"cma_half": max(budget // 2, 1)} if "cma_gradient" in tc.baselines else None)
    if "cma_gradient" in tc.baselines:
        log(f"      CMA-ES on {budget // 2} episodes, then the gradient from its law on the rest")
        with phase("cma_gradient"):
            res["cma_gradient"] = cma_gradient_stage(r, stages, theta0, budget, progress=progress, log=log)
    runners = {}                # methods that run another detector than the job's: their own Runner
    if covariance:
        log(f"      CMA-ES with the covariance detector, {budget} episodes")
        rc = runners["cma_covariance"] = rc or r.with_detector("covariance")
        phase.runners.append(rc)
        th0 = rc.space.theta0(r.space.law_config(theta0), r.space.natural(theta0).get("alpha_factor", 1.0))
        with phase("cma_covariance"):
            res["cma_covariance"] = cma_stage(rc, stages, th0, budget, key="cma_covariance")
    spaces = {k: runners.get(k, r).space for k in res}
    if tc.calibrate:
        log(f"      calibration of alpha(N) and noise_bias_gain on {tc.calibration_episodes} episodes per method")
        for name in TUNED_METHODS:
            if name in res:
                rn = runners.get(name, r)
                with phase("calibration"):
                    cal = calibrate_stage(rn, stages, name, res[name]["theta"])
                spaces[name], res[name]["theta"] = calibrated_space(rn.space, res[name]["theta"], cal)
                res[name]["val_uncalibrated"], res[name]["val"] = res[name]["val"], cal["val"]
                res[name]["calibration"] = cal
    log(f"[5/6] hard-law test on {tc.test_episodes} held-out episodes")
    with phase("test"):
        tests = {"paper": test_law_stage(r, stages, "paper", paper["law"])}
    if r.space.alpha_model == "delay":   # separates the α model's share of the gain from the tuning's
        pd_space, pd_theta = r.space.without("noise_floor_gain", paper["theta"])   # the paper's detector: κ = 0
        with phase("test"):
            tests["paper_delay"] = test_stage(r, stages, "paper_delay", pd_theta, pd_space, env=r.paper_env)
        res["paper_delay"] = {"theta": pd_theta, "val": float("nan"), "budget_episodes": tc.calibration_episodes}
        spaces["paper_delay"] = pd_space
    for name in TUNED_METHODS:
        if name in res:
            with phase("test"):
                tests[name] = test_stage(runners.get(name, r), stages, name, res[name]["theta"], spaces[name])
    t_sum = time.perf_counter()
    summaries = {k: method_summary(r, m) for k, m in tests.items()}
    errs = {k: abs_errors_with_failures(m) for k, m in tests.items()}
    for k, s in summaries.items():
        # paired bootstrap over the same test episodes: is a method's median |error| really different?
        s["median_abs_scale_error_ci95"] = bootstrap_median(errs[k], seed=tc.seed)
        if k != "gradient" and "gradient" in errs:
            s["gradient_minus_this_median_ci95"] = bootstrap_median(errs["gradient"], errs[k], seed=tc.seed)
        s.update(band_summary(scenario, tests[k], seed=tc.seed))
        s["budget_episodes"] = res[k]["budget_episodes"] if k not in ("paper", "paper_delay") else \
            tc.calibration_episodes
        s["params"] = ({"d_thr": paper["law"].d_thr, "alpha": paper["alpha_fit"]} if k == "paper"
                       else spaces[k].natural(res[k]["theta"]))
        if k not in ("paper", "paper_delay"):
            s["val_objective"] = res[k]["val"]
    t_sum_wall = time.perf_counter() - t_sum      # summaries + bootstrap intervals (host work)
    alpha_cmp = None
    if tc.compare_alpha_models:
        log(f"[6/6] alpha model comparison on delay_steps = {list(tc.compare_delay_steps)}")
        with phase("alpha_models"):
            alpha_cmp = alpha_model_stage(r, stages, r.space.law_config(grad["theta"]))
    wall = time.perf_counter() - t_start
    n_ep = phase.episodes()
    c1 = CompileCounter.read()           # one reading: a compile ahead may still be counting
    timings = {"wall_s": wall, "wall_to_tuned_params_s": stamps["tuned_params_s"],
               "gradient_wall_s": grad["wall_s"],
               "episodes_simulated_this_process": dict(n_ep),
               "episodes_per_s": (n_ep["train"] + n_ep["eval"]) / wall if wall > 0 else float("nan"),
               "phases": phase.rows, "summaries_wall_s": t_sum_wall,
               "compiles": c1[0] - c0[0], "compile_s": c1[1] - c0[1],
               "compile_ahead": submit is not None,
               "resumed": bool(resume), "devices": _devices(), "peak_device_bytes": _peak_bytes()}
    prev = stages.get("timings")
    if prev is not None:        # a resumed run that had already finished: keep the original timings
        timings = prev
    stages.put("timings", timings)
    # outputs
    ship, vals = select_method(res, tc.ship)
    if ship != "gradient":
        log(f"shipping {ship}: its validation objective {vals[ship]:.4g} is below the gradient's "
            f"{vals['gradient']:.4g} (--ship {tc.ship})")
    metrics = {k: v for k, v in summaries[ship].items()}
    paper_med = summaries["paper"]["median_abs_scale_error"]
    metrics["reduction_vs_paper"] = 1.0 - metrics["median_abs_scale_error"] / paper_med if paper_med else None
    metrics["test_episodes"] = tc.test_episodes
    metrics["selected_by"] = tc.ship
    metrics["validation_objectives"] = vals
    write_tuned(out / "tuned_params.json", make_tuned_params(scenario, spaces[ship], res[ship]["theta"], metrics,
                                                             prov, method=ship, objective="see diffscale.tune"))
    for k in TUNED_METHODS[1:]:
        if k in res:
            write_tuned(out / f"params_{k}.json", make_tuned_params(scenario, spaces[k], res[k]["theta"],
                                                                    summaries[k], prov, method=k))
    paper_am = AlphaModel(mode="constant", nominal_delay_steps=r.space.n_nominal)
    write_tuned(out / "params_paper.json", law_tuned_params(scenario, paper["law"], paper_am, summaries["paper"], prov,
                                                            method="paper"))
    hist = grad["history"]
    if hist:
        dio.write_csv_atomic(out / "history.csv", {k: np.array([h[k] for h in hist]) for k in hist[0]})
    for k, m in tests.items():
        dio.write_csv_atomic(out / f"test_episodes_{k}.csv", {kk: np.asarray(v) for kk, v in m.items()})
    summary = {"methods": summaries, "timings": timings,
               "alpha_models": None if alpha_cmp is None else _alpha_cmp_summary(alpha_cmp)}
    dio.write_json_atomic(out / "summary.json", summary)
    dio.write_json_atomic(out / "timings.json", timings)
    result = {"res": res, "tests": tests, "summaries": summaries, "alpha_models": alpha_cmp, "timings": timings,
              "ship": ship,
              "space": r.space, "config": cfg, "provenance": prov}
    if report:
        from ..tune_report import write_report
        write_report(out, result)
    return result


def _peak_bytes():
    """Peak bytes in use on device 0 (GPU backends report it; None on CPU)."""
    import jax
    try:
        return (jax.local_devices()[0].memory_stats() or {}).get("peak_bytes_in_use")
    except Exception:  # noqa: BLE001 - backends without memory stats
        return None


def _devices() -> list[str]:
    import jax
    return [str(d.device_kind) for d in jax.local_devices()]
