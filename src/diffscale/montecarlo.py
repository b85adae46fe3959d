"""Monte-Carlo evaluation of the estimator law over a scenario distribution.

* :func:`evaluate` rolls out episodes ``start .. start+n`` of a seed's stream with the hard law.
* :func:`fit_alpha` is the paper's zero-intercept regression of K_cr on λ (Fig. 7) with the
  *centered* R² = 1 − Σ(K − α̂λ)² / Σ(K − K̄)².
* :func:`paper_law` gives the paper's choices: D_thr = 1.5 m/s² (Fig. 6; thrust mode), the
  remaining law constants as in :class:`~diffscale.config.LawConfig` (P = 0.3, W = 50 samples = 0.5 s,
  n = 4, K0 = 1, decrease 5 %/s), and α calibrated as the paper did: the zero-intercept regression
  over a calibration batch from the same distribution with a different seed.
* :func:`summarize` gives the headline statistics; crashed/NaN/unestimated episodes count as
  failures and are excluded from error statistics (they never poison them).
"""
from __future__ import annotations

import dataclasses
from typing import Callable

import numpy as np

from .config import LawConfig, ScenarioConfig, to_dict

# the paper's threshold is for thrust mode (m/s²); velocity mode's D is in m/s (eq. 28) — ours:
PAPER_D_THR = {"thrust": 1.5, "velocity": 0.3}
CALIBRATION_SEED_OFFSET = 1_000_003


def fit_alpha(k_cr, scale) -> tuple[float, float]:
    """Zero-intercept least squares ``K = α λ``; returns ``(α̂, centered R²)`` over finite pairs."""
    k, lam = np.asarray(k_cr, float), np.asarray(scale, float)
    ok = np.isfinite(k) & np.isfinite(lam)
    k, lam = k[ok], lam[ok]
    if len(k) < 2:
        return float("nan"), float("nan")
    alpha = float(np.sum(k * lam) / np.sum(lam * lam))
    ss_res = float(np.sum((k - alpha * lam) ** 2))
    ss_tot = float(np.sum((k - k.mean()) ** 2))
    return alpha, (1.0 - ss_res / ss_tot) if ss_tot > 0 else float("nan")


def evaluate(scenario: ScenarioConfig, law: LawConfig, episodes: int, seed: int, *, start: int = 0,
             chunk_size: int | None = None, progress: Callable[[int], None] | None = None,
             vehicle=None, overrides: dict | None = None, alpha_by_delay=None) -> dict[str, np.ndarray]:
    """Per-episode metrics of the hard law (numpy arrays, one entry per episode).

    ``alpha_by_delay``: a delay-aware calibration α(N) (table indexed by the episode's delay in ticks,
    from a tuned_params.json ``alpha_model``); each episode then uses its own α.
    """
    from . import law as L
    from . import rollout, scenarios
    env = rollout.make_env(scenario, law, vehicle=vehicle)
    ep = scenarios.sample(scenario, seed, episodes, start=start)
    if overrides:
        ep = scenarios.with_overrides(ep, **overrides)
    lp = law
    if alpha_by_delay is not None:
        tab = np.asarray(alpha_by_delay, float)
        d = np.asarray(ep.delay_steps, int)
        if d.max() >= len(tab):
            raise ValueError(f"delay_steps up to {int(d.max())}: the alpha(N) table covers 0..{len(tab) - 1}")
        base = L.params_from_config(law)
        lp = L.LawParams(*[np.full(d.shape, float(v)) for v in base])._replace(alpha=tab[d])
    return rollout.run_batch(env, ep, lp, chunk_size=chunk_size, progress=progress)


def paper_law(scenario: ScenarioConfig, seed: int, *, calibration_episodes: int = 256, base: LawConfig | None = None,
              chunk_size: int | None = None, progress=None, cache_dir=None,
              run_key: str | None = None) -> tuple[LawConfig, dict]:
    """The paper's parameters with α fitted on a calibration batch (seed + offset). Returns (law, info).

    ``info`` names the calibration ``calibration_alpha_fit``, ``calibration_r2_zero_intercept``,
    ``calibration_episodes``, ``calibration_seed`` and ``calibration_wall_s`` (0 when reused): the test
    episodes' own fit is :func:`summarize`'s ``alpha_fit``. ``cache_dir``: the calibration episodes are kept
    there (``calibration_<hash>.npz``, keyed by scenario, law, count, seed and the run folder's ``run_key``
    from :mod:`diffscale.outputs`, i.e. the code), so a resumed run reuses them.
    """
    import time
    from pathlib import Path
    from . import io as dio
    from .config import to_dict
    base = base or LawConfig()
    law = dataclasses.replace(base, d_thr=PAPER_D_THR[scenario.control])
    cal_seed = seed + CALIBRATION_SEED_OFFSET
    t0 = time.time()
    f = None
    if cache_dir is not None:
        key = dio.config_hash({"scenarios": scenario.to_dict(), "law": to_dict(law), "episodes": calibration_episodes,
                               "seed": cal_seed, "what": "paper alpha calibration",
                               **({"run_key": run_key} if run_key is not None else {})})
        f = Path(cache_dir) / f"calibration_{key}.npz"
    from .distributed import cached
    cal, reused = cached(f, _load_npz, lambda: evaluate(scenario, law, calibration_episodes, cal_seed,
                                                       chunk_size=chunk_size, progress=progress), _save_npz)
    wall = 0.0 if reused else time.time() - t0
    if reused and progress is not None:
        progress(calibration_episodes)
    ok = cal["estimated"].astype(bool)
    alpha, r2 = fit_alpha(cal["k_cr_est"][ok], cal["scale"][ok])
    if not np.isfinite(alpha) or alpha <= 0:
        raise RuntimeError(f"alpha calibration failed: only {int(ok.sum())} of {len(ok)} calibration "
                           "episodes produced an estimate")
    return dataclasses.replace(law, alpha=alpha), {"calibration_alpha_fit": alpha, "calibration_r2_zero_intercept": r2,
                                                   "calibration_episodes": calibration_episodes,
                                                   "calibration_seed": cal_seed, "calibration_wall_s": wall}


def _load_npz(f) -> dict[str, np.ndarray]:
    with np.load(f) as z:
        return {k: z[k] for k in z.files}


def _save_npz(f, arrays: dict) -> None:
    from io import BytesIO
    from . import io as dio
    buf = BytesIO()
    np.savez(buf, **arrays)
    dio.write_bytes_atomic(f, buf.getvalue())


def valid_estimates(ep: dict[str, np.ndarray]) -> np.ndarray:
    """Per episode: an estimate was made, without a crash, and it is finite (else: a failure)."""
    return ep["estimated"].astype(bool) & ~ep["crashed"].astype(bool) & np.isfinite(ep["scale_error"])


def summarize(ep: dict[str, np.ndarray]) -> dict:
    """Headline statistics of an :func:`evaluate` result."""
    n = len(ep["scale"])
    ok = valid_estimates(ep)
    err = np.abs(ep["scale_error"][ok])
    alpha, r2 = fit_alpha(ep["k_cr_est"][ok], ep["scale"][ok])
    q = lambda a, p: float(np.percentile(a, p)) if len(a) else float("nan")
    return {
        "episodes": int(n),
        "valid_episodes": int(ok.sum()),
        "failure_rate": float(1.0 - ok.mean()) if n else float("nan"),
        "crash_rate": float(np.mean(ep["crashed"])) if n else float("nan"),
        "median_abs_scale_error": q(err, 50),
        "mean_abs_scale_error": float(err.mean()) if len(err) else float("nan"),
        "p90_abs_scale_error": q(err, 90),
        "median_scale_error": q(ep["scale_error"][ok], 50),
        "r2_zero_intercept": r2,
        "alpha_fit": alpha,
        "median_t_est_s": q(ep["t_est_s"][ok], 50),
        "median_peak_amp_m": q(ep["peak_amp_m"][ok], 50),
        "median_drift_xy_m": q(ep["drift_xy_m"][ok], 50),
        "median_rtf_rmse_m": q(ep["rtf_rmse_m"][ok & np.isfinite(ep["rtf_rmse_m"])], 50),
    }


def abs_errors_with_failures(ep: dict[str, np.ndarray]) -> np.ndarray:
    """Per-episode ``|scale error|``, with ``inf`` for a failure (no estimate, crash, NaN), so that
    medians over the same episodes compare methods fairly (a failure counts as the worst error)."""
    ok = valid_estimates(ep)
    return np.where(ok, np.abs(np.nan_to_num(ep["scale_error"], nan=0.0)), np.inf)


def bootstrap_median(a: np.ndarray, b: np.ndarray | None = None, *, n_boot: int = 2000, seed: int = 0) -> tuple:
    """95 % percentile-bootstrap interval of ``median(a)``, or of ``median(a) − median(b)`` resampling
    the same episodes for both (paired: ``a``, ``b`` per episode). Fixed seed: same data, same interval."""
    a = np.asarray(a, float)
    if b is not None and len(b) != len(a):
        raise ValueError(f"bootstrap_median: paired samples differ in length ({len(a)} vs {len(b)})")
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(a), (n_boot, len(a)))
    stat = np.median(a[idx], axis=1)
    if b is not None:
        with np.errstate(invalid="ignore"):
            stat = stat - np.median(np.asarray(b, float)[idx], axis=1)
        stat = np.where(np.isnan(stat), 0.0, stat)       # both medians failures (inf − inf): tied
    lo, hi = np.percentile(stat, [2.5, 97.5], method="nearest")   # sample values: no inf − inf interpolation
    return float(lo), float(hi)


def resolve_law(spec: str | None, scenario: ScenarioConfig, seed: int, *, calibration_episodes: int = 256,
                chunk_size: int | None = None, progress=None, cache_dir=None,
                run_key: str | None = None) -> tuple[LawConfig, dict]:
    """``spec`` = ``"paper"`` (or None), a ``tuned_params.json`` (:func:`diffscale.params.read_tuned`; its
    control mode and rate must be the scenario's) or a law TOML (:func:`diffscale.config.load_law`).
    Returns (law, info); a delay-aware document puts its α(N) table in ``info["alpha_by_delay"]``."""
    from .config import ConfigError, load_law
    from .params import read_tuned
    if spec in (None, "paper"):
        return paper_law(scenario, seed, calibration_episodes=calibration_episodes, chunk_size=chunk_size,
                         progress=progress, cache_dir=cache_dir, run_key=run_key)
    info = {"params_file": str(spec)}
    if not str(spec).endswith(".json"):
        return load_law(spec), info
    tp = read_tuned(spec)
    for k in ("control", "rate_hz"):
        if getattr(tp, k) != getattr(scenario, k):
            raise ConfigError(f"{spec}: {k} = {getattr(tp, k)!r} but the scenario has {k} = "
                              f"{getattr(scenario, k)!r}")
    if tp.alpha_model is not None and tp.alpha_model.mode == "delay":
        from .scenarios import max_delay_steps
        tab = list(tp.alpha_model.alpha_by_delay_steps)
        if max_delay_steps(scenario) >= len(tab):      # every episode's delay needs its α (refused before any work)
            raise ConfigError(f"{spec}: alpha_model.alpha_by_delay_steps has {len(tab)} entries (delays "
                              f"0..{len(tab) - 1}) but the scenario's delays reach {max_delay_steps(scenario)} ticks")
        info["alpha_by_delay"] = tab
    return tp.law, info


def run_to_dir(out, scenario: ScenarioConfig, law: LawConfig, *, episodes: int, seed: int, chunk_size: int = 512,
               law_info: dict | None = None, argv: list[str] | None = None, progress_factory=None,
               started_at: float | None = None, n_traces: int = 8, run=None, overwrite: bool = False,
               allow_code_change: bool = False) -> dict:
    """Evaluate ``episodes`` episodes in resumable chunks and write ``out``.

    ``out`` receives ``episodes.csv``, ``summary.json``, figures, ``report.html``, ``config.json`` and
    ``provenance.json``. Finished chunks are kept in ``out/chunks/`` (atomic ``.npz``), keyed by the
    config and the run folder's code (:mod:`diffscale.outputs`), so an interrupted run picks up where it
    stopped; same seed, same numbers. ``run``: the folder already claimed by the caller (the CLI claims it
    before the α calibration); else it is claimed here on this config (``overwrite``, ``allow_code_change``:
    :func:`diffscale.outputs.claim`). ``started_at`` (``time.time()`` when the job began, e.g. before the α
    calibration) makes ``wall_s`` the whole invocation's; ``n_traces`` episodes are recorded tick by tick for
    Fig. 6 and Fig. 9. Several processes (:mod:`diffscale.distributed`): every process calls this with the
    same arguments; the episodes are sharded over all their devices and process 0 alone reads and writes ``out``.
    """
    import time
    from . import distributed
    started_at = time.time() if started_at is None else started_at
    config = {"scenarios": scenario.to_dict(), "law": to_dict(law), "episodes": episodes, "seed": seed,
              "chunk_size": chunk_size, "law_info": {k: v for k, v in (law_info or {}).items()
                                                     if k != "calibration_wall_s"}}
    kw = dict(episodes=episodes, seed=seed, chunk_size=chunk_size, law_info=law_info, argv=argv,
              progress_factory=progress_factory, started_at=started_at, n_traces=n_traces)
    if run is not None:
        return _run_to_dir(run, config, scenario, law, **kw)
    with distributed.claim(out, "monte_carlo", config, overwrite=overwrite, allow_code_change=allow_code_change,
                           argv=argv) as rf:
        return _run_to_dir(rf, config, scenario, law, **kw)


def _run_to_dir(rf, config: dict, scenario: ScenarioConfig, law: LawConfig, *, episodes: int, seed: int,
                chunk_size: int, law_info: dict | None, argv, progress_factory, started_at: float,
                n_traces: int) -> dict:
    import logging
    import time
    from . import io as dio
    from .distributed import cached, is_writer, share
    log = logging.getLogger(__name__)
    # several processes (diffscale.distributed): all compute every chunk together and hold the same results;
    # process 0 alone reads and writes the folder (rf is its claim; the others' names the same run_key)
    writer = is_writer()
    out = rf.path
    t0 = time.time()
    key = dio.config_hash({"config": config, "run_key": rf.run_key})
    chunk_dir = out / "chunks"
    if writer:
        chunk_dir.mkdir(parents=True, exist_ok=True)
    parts, done_new = [], 0
    bar = progress_factory(episodes) if progress_factory else None
    for lo in range(0, episodes, chunk_size):
        n = min(chunk_size, episodes - lo)
        f = chunk_dir / f"{key}_{lo:08d}_{n}.npz"
        res, reused = cached(f, _load_npz, lambda: evaluate(scenario, law, n, seed, start=lo, alpha_by_delay=(
            law_info or {}).get("alpha_by_delay")), _save_npz)
        parts.append(res)
        done_new += 0 if reused else n
        if bar is not None:
            bar.update(n)
    if bar is not None:
        bar.close()
    elapsed = time.time() - t0
    ep = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    summary = summarize(ep)
    from .distributed import default_devices, process_count
    summary.update({"episodes_per_s": done_new / elapsed if done_new else None, "episodes_wall_s": elapsed,
                    "processes": process_count(), "devices": len(default_devices()),
                    "alpha_used": law.alpha, "alpha_model": "delay" if (law_info or {}).get("alpha_by_delay") else "constant",
                    **{k: v for k, v in (law_info or {}).items() if k not in ("params_file", "alpha_by_delay")}})
    # the first n_traces episodes of the stream, tick by tick: Fig. 6 (episode 0) and Fig. 9 (VO error by distance)
    t1 = time.time()
    def record():
        log.info("recording %d episodes tick by tick for Fig. 6 and Fig. 9 ...", n_traces)
        from . import rollout, scenarios as scn
        env = rollout.make_env(scenario, law)
        tr_ep = scn.sample(scenario, seed, n_traces)
        _, tr = rollout.run_batch(env, tr_ep, law, record=True)
        traces = {k: np.asarray(v) for k, v in tr.items()}
        traces.update(delay_steps=np.asarray(tr_ep.delay_steps), scene_distance_m=np.asarray(tr_ep.scene_distance_m),
                      scale=np.asarray(tr_ep.scale))
        return traces
    traces, _ = cached(chunk_dir / f"{key}_traces_{n_traces}.npz", _load_npz, record, _save_npz)
    trace = {k: np.asarray(v)[0] for k, v in traces.items()}
    summary["traces_wall_s"] = time.time() - t1
    log.info("  traces: %.1f s", summary["traces_wall_s"])
    if not writer:           # process 0's summary (its wall times), as every process returns
        return share(None)
    dio.write_csv_atomic(out / "episodes.csv", ep)
    prov = dio.write_resolved_config(out, config, argv, run=rf)
    summary["wall_s"] = time.time() - started_at
    from .report import write_montecarlo_report
    write_montecarlo_report(out, ep, summary, trace, law, scenario, meta={"git_rev": prov["git_rev"],
                                                                          "config_hash": prov["config_hash"]},
                            law_info=law_info, traces=traces)
    dio.write_json_atomic(out / "summary.json", summary)
    return share(summary)
