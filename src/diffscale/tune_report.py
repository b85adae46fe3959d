"""HTML report of a tuning run (reads the results of :func:`diffscale.tune.run`; never under ``jit``).

Figures: loss curves, parameter trajectories, before/after scale-error distributions per delay and per
scene distance, the α-model comparison; tables: the baselines at equal rollout budget and the
per-distance medians. Figures are embedded as PNG so the HTML is one self-contained file.
"""
from __future__ import annotations

import base64
import html
import io
from pathlib import Path

import numpy as np

from . import io as dio
from .tune.config import BASELINES

# units of the tuned parameters (thrust mode; velocity mode: D_thr in m/s, alpha in 1/s)
PARAM_UNITS = {"d_thr": "m/s²", "p_gain": "–", "alpha": "N·s/m", "alpha_factor": "–", "k0": "N·s / VO unit",
               "decrease_rate_per_s": "1/s", "noise_floor_gain": "–"}

METHOD_LABEL = {"paper": "paper defaults (D_thr 1.5, α regression)",
                "paper_delay": "paper defaults + α(N) (alpha_factor by regression)", "random": "random search",
                "cma": "CMA-ES", "gradient": "gradient (surrogate, optax)",
                "cma_gradient": "CMA-ES → gradient (half the budget each)",
                "cma_covariance": "CMA-ES, covariance detector (de Croon 2016, at the critical half period)"}
#: the comparison table's rows, the gradient last (its paired column compares every other row with it)
TABLE_ORDER = ("paper", "paper_delay") + tuple(b for b in BASELINES if b != "paper") + ("gradient",)


def _png(fig, alt: str, caption: str = "") -> str:
    """The figure as an embedded PNG with alt text and a caption."""
    import matplotlib.pyplot as plt
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100, bbox_inches="tight")
    plt.close(fig)
    return ("<figure><img src='data:image/png;base64," + base64.b64encode(buf.getvalue()).decode()
            + f"' alt='{html.escape(alt, quote=True)}' style='max-width:100%'/>"
            + (f"<figcaption>{caption}</figcaption>" if caption else "") + "</figure>")


def loss_figure(result: dict):
    import matplotlib.pyplot as plt
    g = result["res"]["gradient"]
    h = g["history"]
    fig, ax = plt.subplots(1, 2, figsize=(11, 3.6))
    if h:
        ep = np.array([r["episodes_seen"] for r in h])
        ax[0].plot(ep, [r["loss_soft"] for r in h], "o-", label="gradient: soft train loss")
    c = g["candidates"]
    ax[0].plot([x["it"] * result["config"]["tune"]["episodes"] for x in c], [x["val"] for x in c], "s--",
               label="gradient: hard validation")
    if "cma" in result["res"]:
        tr = result["res"]["cma"]["trace"]
        per = result["config"]["tune"]["baseline_episodes"] * result["config"]["tune"]["cma_popsize"]
        ax[0].plot([t["gen"] * per for t in tr], [t["best_f"] for t in tr], "^:", label="CMA-ES: generation best (hard)")
    ax[0].set_xlabel("training episodes used [episodes]")
    ax[0].set_ylabel("objective J [–]")
    ax[0].set_yscale("log")
    ax[0].legend(fontsize=8)
    if h:
        ax[1].plot([r["iteration"] for r in h], [r["temperature"] for r in h], label="temperature τ")
        ax[1].plot([r["iteration"] for r in h], [r["grad_norm"] for r in h], label="|grad|")
        ax[1].set_yscale("log")
        ax[1].set_xlabel("iteration [–]")
        ax[1].set_ylabel("τ, |∇J| in log-parameter space [–]")
        ax[1].legend(fontsize=8)
    return fig


def params_figure(result: dict):
    import matplotlib.pyplot as plt
    h = result["res"]["gradient"]["history"]
    sp = result["space"]
    # the delay model's multiplier is alpha_factor, not alpha (a run that started before that name: names)
    names = list(getattr(sp, "labels", sp.names))
    fig, axs = plt.subplots(1, len(names), figsize=(3.0 * len(names), 2.8))
    axs = np.atleast_1d(axs)
    for i, (ax, n) in enumerate(zip(axs, names)):
        its = [0] + [r["iteration"] for r in h]
        th0 = result["res"]["gradient"]["candidates"][0]["theta"][i]
        ax.plot(its, [float(np.exp(th0))] + [r[n] for r in h], "o-", ms=3)
        for k, sty in (("cma", "r--"), ("random", "g:")):
            if k in result["res"]:
                ax.axhline(float(np.exp(result["res"][k]["theta"][i])), color=sty[0], ls=sty[1:], label=k)
        factor = n == "alpha_factor" or (n == "alpha" and sp.alpha_model == "delay")
        unit = PARAM_UNITS.get("alpha_factor" if factor else n, "")
        ax.set_title(("alpha_factor (α(N) = alpha_factor·α_0(N))" if factor else n) + (f" [{unit}]" if unit else ""),
                     fontsize=9)
        ax.set_xlabel("iteration [–]")
        ax.set_yscale("log")
    if axs[0].get_legend_handles_labels()[0]:
        axs[0].legend(fontsize=7)
    fig.tight_layout()
    return fig


def error_figure(result: dict):
    import matplotlib.pyplot as plt
    tests = result["tests"]
    methods = [m for m in ("paper", "gradient") if m in tests]
    fig, ax = plt.subplots(1, 2, figsize=(11, 3.6))
    delays = sorted(set(np.asarray(tests["paper"]["delay_steps"]).astype(int).tolist()))
    bands = [tuple(b["band"]) for b in result["summaries"]["paper"]["distance_bands"]]   # the scenario's range
    for j, m in enumerate(methods):
        t = tests[m]
        ok = t["estimated"].astype(bool) & np.isfinite(t["scale_error"])
        e = 100 * np.abs(t["scale_error"])
        dd = np.asarray(t["delay_steps"]).astype(int)
        data = [e[ok & (dd == d)] for d in delays]
        pos = np.arange(len(delays)) * 3 + j
        ax[0].boxplot(data, positions=pos, widths=0.8, showfliers=False, patch_artist=True,
                      boxprops=dict(facecolor=("C0" if m == "paper" else "C1"), alpha=0.6))
        dist = np.asarray(t["scene_distance_m"])
        data = [e[ok & (dist >= lo) & (dist <= hi)] for lo, hi in bands]
        pos = np.arange(len(bands)) * 3 + j
        ax[1].boxplot(data, positions=pos, widths=0.8, showfliers=False, patch_artist=True,
                      boxprops=dict(facecolor=("C0" if m == "paper" else "C1"), alpha=0.6))
    ax[0].set_xticks(np.arange(len(delays)) * 3 + 0.5, [str(d) for d in delays])
    ax[0].set_xlabel("delay N [control ticks]")
    ax[1].set_xticks(np.arange(len(bands)) * 3 + 0.5, [f"{a:.3g}-{b:.3g}" for a, b in bands])
    ax[1].set_xlabel("scene distance [m]")
    for a in ax:
        a.set_ylabel("|scale error| [%]")
        a.axhline(5.0, color="k", lw=0.8, ls=":")
    ax[0].set_title("blue: paper defaults, orange: tuned (test episodes, hard law)", fontsize=9)
    return fig


def alpha_figure(result: dict):
    import matplotlib.pyplot as plt
    a = result["alpha_models"]
    fig, ax = plt.subplots(1, 1, figsize=(6, 3.4))
    for k, c in (("constant", "C0"), ("delay", "C1")):
        t = a[k]
        ok = t["estimated"].astype(bool) & np.isfinite(t["scale_error"])
        dd = np.asarray(t["delay_steps"]).astype(int)
        ds = sorted(set(dd.tolist()))
        med = [100 * np.median(np.abs(t["scale_error"][ok & (dd == d)])) if (ok & (dd == d)).any() else np.nan
               for d in ds]
        n = [int((ok & (dd == d)).sum()) for d in ds]
        ax.plot(ds, med, "o-", color=c, label=f"{k} α")
        for x, y, m in zip(ds, med, n):
            if np.isfinite(y):
                ax.annotate(f"n={m}", (x, y), textcoords="offset points", xytext=(0, 5), ha="center", fontsize=7,
                            color=c)
    ax.set_xlabel("delay N [control ticks]")
    ax.set_ylabel("median |scale error| [%]")
    ax.set_yscale("log")
    ax.legend()
    return fig


def _fmt(v, pct=False):
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return "–"
    if pct:
        return f"{100 * v:.1f} %"
    if isinstance(v, float):
        return f"{v:.4g}"
    return html.escape(str(v))


def baseline_table(summaries: dict) -> str:
    rows = ["<tr><th>method</th><th>training episodes</th><th>median |err|</th><th>95 % CI (bootstrap)</th>"
            "<th>gradient − this (paired, 95 % CI)</th><th>mean |err|</th>"
            "<th>p90 |err|</th><th>failure</th><th>median t_est (s)</th><th>J (test)</th><th>J (val)</th>"
            "<th>parameters</th></tr>"]
    for k in TABLE_ORDER:
        if k not in summaries:
            continue
        s = summaries[k]
        ps = ", ".join(f"{n}={v:.4g}" for n, v in s["params"].items())
        rows.append(f"<tr><td>{METHOD_LABEL[k]}</td><td>{s['budget_episodes']}</td>"
                    f"<td>{_fmt(s['median_abs_scale_error'], True)}</td><td>{_ci(s.get('median_abs_scale_error_ci95'))}</td>"
                    f"<td>{_ci(s.get('gradient_minus_this_median_ci95'), diff=True)}</td>"
                    f"<td>{_fmt(s['mean_abs_scale_error'], True)}</td>"
                    f"<td>{_fmt(s['p90_abs_scale_error'], True)}</td><td>{_fmt(s['failure_rate'], True)}</td>"
                    f"<td>{_fmt(s['median_t_est_s'])}</td><td>{_fmt(s['objective'])}</td>"
                    f"<td>{_fmt(s.get('val_objective'))}</td><td><code>{html.escape(ps)}</code></td></tr>")
    return "<table border=1 cellspacing=0 cellpadding=3>" + "".join(rows) + "</table>"


def _ci(v, diff: bool = False) -> str:
    """A (lo, hi) interval as text: percent, or signed percentage points for a difference."""
    if not v:
        return "–"
    lo, hi = v
    return f"[{100 * lo:+.2f}, {100 * hi:+.2f}] pp" if diff else f"{100 * lo:.2f}–{100 * hi:.2f} %"


def markdown_table(summaries: dict) -> str:
    """The baseline table as Markdown (for the README)."""
    lines = ["| method | training episodes | median abs err (95 % CI) | p90 abs err | failure | median t_est (s) "
             "| J (test) | gradient − this, median (95 % CI) |",
             "|---|---|---|---|---|---|---|---|"]
    for k in TABLE_ORDER:
        if k in summaries:
            s = summaries[k]
            lines.append(f"| {METHOD_LABEL[k]} | {s['budget_episodes']} | {_fmt(s['median_abs_scale_error'], True)} "
                         f"({_ci(s.get('median_abs_scale_error_ci95'))}) | "
                         f"{_fmt(s['p90_abs_scale_error'], True)} | {_fmt(s['failure_rate'], True)} | "
                         f"{_fmt(s['median_t_est_s'])} | {_fmt(s['objective'])} | "
                         f"{_ci(s.get('gradient_minus_this_median_ci95'), diff=True)} |")
    return "\n".join(lines)


def band_table(summaries: dict, key: str = "distance_bands", unit: str = "m", scale: float = 1.0) -> str:
    """One row per method, one column per band: median |error| (95 % CI), signed median, failures, n."""
    ref = summaries["paper"][key]
    rows = ["<tr><th>method</th>" + "".join(f"<th>{b['band'][0] * scale:.3g}–{b['band'][1] * scale:.3g} {unit}</th>"
                                          for b in ref) + "</tr>"]
    for k, s in summaries.items():
        rows.append(f"<tr><td>{METHOD_LABEL[k]}</td>" + "".join(
            f"<td>{_fmt(b['median_abs_scale_error'], True)} ({_ci(b.get('median_abs_scale_error_ci95'))}); "
            f"signed {_fmt(b['median_scale_error'], True)}; fail {_fmt(b['failure_rate'], True)}; n = {b['episodes']}</td>"
            for b in s[key]) + "</tr>")
    return "<table border=1 cellspacing=0 cellpadding=3>" + "".join(rows) + "</table>"


def band_markdown(summaries: dict, key: str = "distance_bands", unit: str = "m", scale: float = 1.0) -> str:
    """:func:`band_table` as markdown (README, console)."""
    ref = summaries["paper"][key]
    head = "| method | " + " | ".join(f"{b['band'][0] * scale:.3g}–{b['band'][1] * scale:.3g} {unit}" for b in ref) + " |"
    lines = [head, "|---" * (len(ref) + 1) + "|"]
    for k, s in summaries.items():
        lines.append(f"| {METHOD_LABEL[k]} | " + " | ".join(
            f"{_fmt(b['median_abs_scale_error'], True)} ({_ci(b.get('median_abs_scale_error_ci95'))}), "
            f"signed {_fmt(b['median_scale_error'], True)}, fail {_fmt(b['failure_rate'], True)}"
            for b in s[key]) + " |")
    return "\n".join(lines)


def write_report(out, result: dict) -> Path:
    import matplotlib
    matplotlib.use("Agg")
    out = Path(out)
    s = result["summaries"]
    tc = result["config"]["tune"]
    t = result["timings"]
    parts = ["<!doctype html><html lang='en'><head><meta charset='utf-8'><title>diffscale tuning</title>"
             "<style>body{font-family:sans-serif;max-width:1100px;margin:2em auto;line-height:1.4}"
             "figcaption{font-size:0.9em;color:#333}td,th{text-align:right}</style></head><body>",
             "<h1>Tuning D_thr, P, α (diffscale)</h1>",
             f"<p>git {html.escape(result['provenance']['git_rev'])}, config {result['provenance']['config_hash']}, "
             f"created {result['provenance']['created']}. Devices: {html.escape(', '.join(t['devices']))}. "
             f"Wall {t['wall_s']:.0f} s (to tuned parameters {t['wall_to_tuned_params_s']:.0f} s), "
             f"{t['episodes_per_s']:.1f} episodes/s.</p>",
             f"<p>Surrogate mode <b>{tc['surrogate_mode']}</b>, α model <b>{tc['alpha_model']}</b>, "
             f"{tc['iterations']} iterations × {tc['episodes']} training episodes of {tc['train_duration_s']:g} s; "
             f"selection on {tc['val_episodes']} validation episodes, test on {tc['test_episodes']} held-out "
             f"episodes of {tc['eval_duration_s']:g} s (hard law, disjoint seeds).</p>",
             "<h2>Baselines at equal rollout budget (test episodes, hard law)</h2>", baseline_table(s),
             "<p>Errors are |λ̂/λ − 1| in percent over the test episodes that gave an estimate; failures (no "
             "estimate, crash, NaN) in percent of all test episodes; J is the hard objective (dimensionless).</p>",
             "<h2>Median |scale error| per scene distance (thesis per-band table)</h2>",
             "<p>Test episodes, hard law: median |scale error| (95 % bootstrap interval, failures counted as "
             "infinite errors); signed median (+ = λ̂ too large); failures; episodes per band.</p>", band_table(s),
             "<h2>Median |scale error| per VO noise level</h2>",
             "<p>Bands of the episodes' metric VO velocity noise σ at their scene distance (quantiles: equal "
             "counts), same columns as above.</p>", band_table(s, "noise_bands", "mm/s", 1000.0),
             "<h2>Loss curves</h2>", _png(loss_figure(result),
                                           "Objective J against the training episodes used, log scale, for the gradient "
                                           "and CMA-ES; temperature and gradient norm per iteration.",
                                           "Left: the gradient's soft training loss and hard validation objective, "
                                           "CMA-ES's best per generation, against the training episodes used. Right: "
                                           "the surrogate's temperature τ and the gradient norm per iteration."),
             "<h2>Parameter trajectories</h2>", _png(params_figure(result),
                                                      "One small plot per tuned parameter showing its value per "
                                                      "gradient iteration, with the random-search and CMA-ES results as "
                                                      "horizontal lines.",
                                                      "Tuned parameters per gradient iteration (log scale); dashed: "
                                                      "CMA-ES's, dotted: random search's final value."),
             "<h2>Scale-error distributions before/after (thesis Fig. 8)</h2>", _png(
                 error_figure(result),
                 "Box plots of the absolute scale error in percent per delay and per scene-distance band, paper "
                 "defaults in blue and the tuned law in orange.",
                 "|scale error| of the held-out test episodes (hard law) per delay and per scene-distance band, paper "
                 "defaults (blue) against the gradient-tuned law (orange); boxes: quartiles, whiskers 1.5 IQR, outliers "
                 "hidden; dotted: 5 %.")]
    a = result.get("alpha_models")
    if a is not None:
        from .montecarlo import summarize
        sc, sd = summarize(a["constant"]), summarize(a["delay"])
        parts += [f"<h2>Delay-aware α(N) vs constant α, delay_steps = {a['delay_steps']}</h2>",
                  f"<p>Both calibrated by the zero-intercept regression on the same calibration batch "
                  f"(constant α = {a['alpha_const']:.3g}, R² {a['r2_const']:.3f}; α(N) = alpha_factor·α_0(N) "
                  f"with α_0 the fixed-gain K_cr/λ, alpha_factor = {a.get('alpha_factor', a.get('c')):.3g}, "
                  f"R² {a['r2_delay']:.3f}), "
                  "tuned D_thr/P/K0/decrease, held-out episodes.</p>",
                  "<table border=1 cellspacing=0 cellpadding=3><tr><th>α model</th><th>median |err|</th>"
                  "<th>p90 |err|</th><th>failure</th></tr>"
                  f"<tr><td>constant</td><td>{_fmt(sc['median_abs_scale_error'], True)}</td>"
                  f"<td>{_fmt(sc['p90_abs_scale_error'], True)}</td><td>{_fmt(sc['failure_rate'], True)}</td></tr>"
                  f"<tr><td>delay-aware</td><td>{_fmt(sd['median_abs_scale_error'], True)}</td>"
                  f"<td>{_fmt(sd['p90_abs_scale_error'], True)}</td><td>{_fmt(sd['failure_rate'], True)}</td></tr>"
                  "</table>", _png(alpha_figure(result),
                                   "Median absolute scale error in percent per delay for one constant alpha and the "
                                   "delay-aware alpha, log scale.",
                                   "Median |scale error| per delay N (n = valid episodes per point), constant α against "
                                   "α(N).")]
    parts += ["<h2>Markdown (README)</h2><pre>", html.escape(markdown_table(s)), "</pre></body></html>"]
    path = out / "report.html"
    dio.write_text_atomic(path, "\n".join(parts))
    return path
