"""Figures and the HTML report of a Monte-Carlo run. Reads saved arrays; never runs under ``jit``.

Figures follow the thesis (Seong Hun Lee, "Stability-based Scale Estimation of Monocular SLAM for
Autonomous Quadrotor Navigation", MSc thesis, TU Delft, 2017): Fig. 3 (root locus, from
:mod:`diffscale.theory`), Fig. 6 (one episode's K, D against D_thr and height), Fig. 7 (K_cr against λ
with the zero-intercept fit and R² of the plotted test episodes next to the calibration), Fig. 8 (scale
error against delay and scene distance, with the episodes per bin), Fig. 9 (the VO's vertical velocity
error by scene distance) and the per-distance-band table.

Compute functions (:func:`vo_velocity_errors`, :func:`distance_bands`, :func:`fig7_fit`) return data;
``*_plot`` functions return ``(fig, ax)``. Every number the page prints is computed from the same
``episodes.csv`` columns the run writes (``tests/test_report.py`` recomputes them).
"""
from __future__ import annotations

import base64
import html
import io
from pathlib import Path

import numpy as np

from .io import write_text_atomic

PHASE_COLOURS = ((1, "#fde0c5", "step 2: K decreasing"), (2, "#d5f5d5", "RTF (estimate made)"))


def units(control: str) -> dict:
    """Units of the law's quantities in a control mode (thesis eqs. 5, 25, 28, 37).

    Thrust mode ``u = K (0 − V_z^v)`` is a thrust offset in N on a VO velocity in VO units/s, so K is
    N·s per VO unit, D = Σ|u| / (m W) is in m/s² and α = K_cr/λ in N·s/m. Velocity mode
    ``u = K (Z* − Z^v)`` is a velocity command in m/s on a VO position: K in m/s per VO unit, D in m/s,
    α in 1/s.
    """
    if control == "thrust":
        return {"K": "N·s / VO unit", "D": "m/s²", "alpha": "N·s/m", "u": "N"}
    return {"K": "m/s per VO unit", "D": "m/s", "alpha": "1/s", "u": "m/s"}


def _plt():
    import matplotlib
    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    return plt


# --------------------------------------------------------------------------- compute

def fig7_fit(ep: dict) -> dict:
    """The zero-intercept fit of Fig. 7 over the valid test episodes: ``{alpha, r2, n}``."""
    from .montecarlo import fit_alpha, valid_estimates
    ok = valid_estimates(ep)
    alpha, r2 = fit_alpha(np.asarray(ep["k_cr_est"])[ok], np.asarray(ep["scale"])[ok])
    return {"alpha": alpha, "r2": r2, "n": int(ok.sum())}


def bands(ep: dict, key: str, edges, *, ci: bool = False, seed: int = 0) -> list[dict]:
    """Per band ``[lo, hi)`` of episode field ``key`` (the last band closed): the episode count, the valid
    estimates, the failure fraction and the median / p90 of |scale error| and the median signed error (fractions,
    not percent); ``ci``: the 95 % bootstrap interval of the median |error| with failures counted as infinite
    (:func:`diffscale.montecarlo.bootstrap_median`)."""
    from .montecarlo import abs_errors_with_failures, bootstrap_median, valid_estimates
    x = np.asarray(ep[key], float)
    ok = valid_estimates(ep)
    err = np.asarray(ep["scale_error"], float)
    err_f = abs_errors_with_failures(ep)
    rows = []
    for i, (lo, hi) in enumerate(zip(edges[:-1], edges[1:])):
        inb = (x >= lo) & ((x <= hi) if i == len(edges) - 2 else (x < hi))
        e = err[inb & ok]
        n = int(inb.sum())
        row = {"band": (float(lo), float(hi)), "episodes": n, "valid": int(len(e)),
               "failure_rate": float(1 - len(e) / n) if n else float("nan"),
               "median_abs_scale_error": float(np.median(np.abs(e))) if len(e) else float("nan"),
               "p90_abs_scale_error": float(np.percentile(np.abs(e), 90)) if len(e) else float("nan"),
               "median_scale_error": float(np.median(e)) if len(e) else float("nan")}
        if ci:
            row["median_abs_scale_error_ci95"] = bootstrap_median(err_f[inb], seed=seed) if n else (np.nan, np.nan)
        rows.append(row)
    return rows


def distance_bands(ep: dict, edges, **kw) -> list[dict]:
    """The thesis's per-distance table (:func:`bands` of the scene distance; ``band_m`` = the band in metres)."""
    return [r | {"band_m": r["band"]} for r in bands(ep, "scene_distance_m", edges, **kw)]


def noise_band_edges(ep: dict, n_bins: int = 4) -> np.ndarray:
    """``n_bins`` bands of the episodes' metric VO velocity noise σ (at their scene distance), split at its
    quantiles so that every band holds about as many episodes (one band when σ is the same everywhere)."""
    v = np.asarray(ep["vel_sigma_mps"], float)
    if np.ptp(v) <= 1e-12:
        return np.array([v.min(), v.max()])
    return np.unique(np.quantile(v, np.linspace(0.0, 1.0, n_bins + 1)))


def band_edges(scenario, ep: dict, n_bins: int = 4) -> np.ndarray:
    """``n_bins`` equal scene-distance bands over the scenario's range (the data's when it is degenerate)."""
    lo, hi = (float(x) for x in scenario.scene_distance_m)
    if hi <= lo:
        d = np.asarray(ep["scene_distance_m"], float)
        lo, hi = float(d.min()) - 0.5, float(d.max()) + 0.5
    return np.linspace(lo, hi, n_bins + 1)


def vo_velocity_errors(trace: dict, delay_steps: int) -> np.ndarray:
    """Metric vertical VO velocity error of one recorded episode (thesis Fig. 9), m/s.

    ``λ(t) · V_z^v(t) − V_z(t − N T_s)``: the VO velocity made metric with the episode's true (drifting)
    scale, against the true velocity at the instant the measurement was taken (``N`` ticks of delay; the
    trace's ``vz_mps`` is the velocity after each tick, so the state a tick starts from is the previous
    entry). Samples flagged invalid (tracking lost) are left out. With a camera slower than the control rate
    the held frames add their age to the error.
    """
    vz = np.asarray(trace["vz_mps"], float)
    vo = np.asarray(trace["vz_vo"], float) * np.asarray(trace["scale_t"], float)
    valid = np.asarray(trace["valid"]).astype(bool)
    n = int(delay_steps) + 1
    if len(vz) <= n:
        return np.zeros(0)
    err = vo[n:] - vz[:-n]
    return err[valid[n:] & np.isfinite(err)]


# --------------------------------------------------------------------------- figures

def episode_plot(trace: dict, d_thr: float, *, title: str = "", control: str = "thrust"):
    """Fig. 6: gain K, detector D against D_thr, and height over time for one episode."""
    from matplotlib.patches import Patch
    plt = _plt()
    u = units(control)
    t = np.asarray(trace["t_s"])
    fig, ax = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
    ax[0].plot(t, trace["k"], label="K")
    ax[0].set_ylabel(f"gain K [{u['K']}]")
    ax[1].plot(t, trace["d"], label="D")
    ax[1].axhline(d_thr, color="r", ls="--", label=f"D_thr = {d_thr:.3g} {u['D']}")
    ax[1].set_ylabel(f"detector D [{u['D']}]")
    ax[2].plot(t, trace["z_m"], label="z (true)")
    ax[2].set_ylabel("height z [m]")
    ax[2].set_xlabel("time since the episode's start [s]")
    phase = np.asarray(trace["phase"])
    for a in ax:
        for p, c, _ in PHASE_COLOURS:
            on = phase == p
            if on.any():
                a.axvspan(t[on][0], t[on][-1], color=c, alpha=0.6, lw=0)
    key = [Patch(color="white", ec="#999", label="step 1: K rising")] + [
        Patch(color=c, alpha=0.6, label=lab) for p, c, lab in PHASE_COLOURS if (phase == p).any()]
    ax[0].legend(handles=key, loc="upper left", fontsize=8)
    ax[1].legend(loc="upper left", fontsize=8)
    if title:
        ax[0].set_title(title, fontsize=9)
    fig.tight_layout()
    return fig, ax


def kcr_vs_scale_plot(ep: dict, alpha: float, r2: float, *, calibration: dict | None = None,
                      control: str = "thrust"):
    """Fig. 7: estimated critical gain against the true scale with the zero-intercept fit of the plotted
    (valid test) episodes, ``alpha``/``r2``; ``calibration`` (``alpha``, ``r2``, ``episodes``) adds the line
    the law used."""
    from .montecarlo import valid_estimates
    plt = _plt()
    u = units(control)
    ok = valid_estimates(ep)
    fig, ax = plt.subplots(figsize=(6.5, 4.8))
    ax.scatter(ep["scale"][ok], ep["k_cr_est"][ok], s=6, alpha=0.5, label=f"test episodes (n = {int(ok.sum())})")
    lam = np.linspace(0, np.nanmax(ep["scale"]) * 1.05, 50)
    ax.plot(lam, alpha * lam, "r-", label=f"fit to these: K_cr = {alpha:.4g} λ  (R² = {r2:.3f})")
    if calibration and np.isfinite(calibration.get("alpha", np.nan)):
        c = calibration
        r2c = f", R² = {c['r2']:.3f}" if c.get("r2") is not None and np.isfinite(c["r2"]) else ""
        src = f" on {c['episodes']} calibration episodes" if c.get("episodes") else ""
        ax.plot(lam, c["alpha"] * lam, "k--", lw=1, label=f"α used by the law: {c['alpha']:.4g}{src}{r2c}")
    ax.set_xlabel("true scale λ [m / VO unit]")
    ax.set_ylabel(f"estimated critical gain K_cr [{u['K']}]")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig, ax


def error_breakdown_plot(ep: dict, edges):
    """Fig. 8: |scale error| in percent against delay (box per delay) and against scene distance (median and
    90th percentile per band); each box and band is annotated with its number of valid episodes."""
    from .montecarlo import valid_estimates
    plt = _plt()
    ok = valid_estimates(ep)
    err = 100 * np.abs(ep["scale_error"][ok])
    fig, ax = plt.subplots(1, 2, figsize=(10.5, 4.2))
    delays = ep["delay_steps"][ok].astype(int)
    ud = np.unique(delays)
    if len(ud):
        ax[0].boxplot([err[delays == d] for d in ud], positions=list(ud), widths=0.6, showfliers=False)
        ax[0].set_xticks(list(ud), [f"{d}\nn={int((delays == d).sum())}" for d in ud])
    ax[0].set_xlabel("measurement delay N [control ticks]")
    ax[0].set_ylabel("|scale error| [%]")
    rows = distance_bands({k: np.asarray(v)[ok] for k, v in ep.items()}, edges)
    mid = np.array([0.5 * (r["band_m"][0] + r["band_m"][1]) for r in rows])
    med = np.array([100 * r["median_abs_scale_error"] for r in rows])
    p90 = np.array([100 * r["p90_abs_scale_error"] for r in rows])
    ax[1].plot(mid, med, "o-", label="median")
    ax[1].plot(mid, p90, "s--", label="90th percentile")
    for x, y, r in zip(mid, p90, rows):
        ax[1].annotate(f"n={r['valid']}", (x, y if np.isfinite(y) else 0.0), textcoords="offset points",
                       xytext=(0, 6), ha="center", fontsize=8)
    ax[1].set_xticks(mid, [f"{r['band_m'][0]:g}–{r['band_m'][1]:g}" for r in rows])
    ax[1].legend(fontsize=8)
    ax[1].set_xlabel("scene distance band [m]")
    ax[1].set_ylabel("|scale error| [%]")
    for a in ax:
        a.grid(alpha=0.3)
        a.set_ylim(bottom=0)
    fig.tight_layout()
    return fig, ax


def vo_error_plot(errors: list[tuple[float, np.ndarray]]):
    """Fig. 9: distributions of the metric vertical VO velocity error, one per scene distance (m, errors)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 4))
    allv = np.concatenate([e for _, e in errors]) if errors else np.zeros(1)
    lim = float(np.percentile(np.abs(allv), 99.5)) if allv.size else 1.0
    bins = np.linspace(-lim, lim, 61) if lim > 0 else 61
    for i, (d, e) in enumerate(sorted(errors, key=lambda x: x[0])):
        ax.hist(e, bins=bins, histtype="step", density=True, color=f"C{i % 10}",
                label=f"d = {d:.3f} m: mean {e.mean():+.4f}, std {e.std():.4f} m/s (n = {len(e)})")
    ax.set_xlabel("metric VO velocity error λ·V_z^v − V_z [m/s]")
    ax.set_ylabel("probability density [1/(m/s)]")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig, ax


def fig_to_png(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100, bbox_inches="tight")    # tight: no clipped axis labels
    _plt().close(fig)
    return buf.getvalue()


def save_figure(fig, path: Path) -> bytes:
    from .io import write_bytes_atomic
    data = fig_to_png(fig)
    write_bytes_atomic(path, data)
    return data


# --------------------------------------------------------------------------- HTML

class Figure:
    """A figure section: PNG bytes, its file name beside the report, alt text and a caption (HTML)."""

    def __init__(self, png: bytes, name: str, alt: str, caption: str):
        self.png, self.name, self.alt, self.caption = png, name, alt, caption

    def html(self) -> str:
        return (f"<figure><img src='data:image/png;base64,{base64.b64encode(self.png).decode()}' "
                f"alt='{html.escape(self.alt, quote=True)}'/><figcaption>{self.caption}"
                f" (<a href='{html.escape(self.name)}'>{html.escape(self.name)}</a>)</figcaption></figure>")


STYLE = ("body{font-family:sans-serif;max-width:1000px;margin:2em auto;line-height:1.4}"
         "table{border-collapse:collapse;margin:0.5em 0}td,th{border:1px solid #ccc;padding:3px 8px;text-align:right}"
         "th{text-align:left}img{max-width:100%}figure{margin:1em 0}figcaption{font-size:0.9em;color:#333}"
         ".unit{color:#666}")


def html_report(title: str, sections: list[tuple[str, str | bytes | Figure]], *, meta: dict | None = None,
                intro: str = "") -> str:
    """A self-contained HTML page: ``sections`` are (heading, HTML string, :class:`Figure` or PNG bytes)."""
    parts = [f"<!doctype html><html lang='en'><head><meta charset='utf-8'><title>{html.escape(title)}</title>",
             f"<style>{STYLE}</style></head><body>", f"<h1>{html.escape(title)}</h1>"]
    if intro:
        parts.append(intro)
    if meta:
        parts.append(dict_table(meta))
    for head, body in sections:
        parts.append(f"<h2>{html.escape(head)}</h2>")
        if isinstance(body, Figure):
            parts.append(body.html())
        elif isinstance(body, bytes):
            parts.append(f"<img src='data:image/png;base64,{base64.b64encode(body).decode()}' "
                         f"alt='{html.escape(head, quote=True)}'/>")
        else:
            parts.append(body)
    parts.append("</body></html>")
    return "\n".join(parts)


def dict_table(d: dict) -> str:
    rows = "".join(f"<tr><th>{html.escape(str(k))}</th><td>{_fmt(v)}</td></tr>" for k, v in d.items())
    return f"<table>{rows}</table>"


def rows_table(rows: list[dict]) -> str:
    if not rows:
        return "<p>(none)</p>"
    cols = list(rows[0])
    head = "".join(f"<th>{html.escape(c)}</th>" for c in cols)
    body = "".join("<tr>" + "".join(f"<td>{_fmt(r.get(c))}</td>" for c in cols) + "</tr>" for r in rows)
    return f"<table><tr>{head}</tr>{body}</table>"


def unit_table(rows: list[tuple[str, object, str]]) -> str:
    """(name, value, unit) rows; values that are fractions should already be percent."""
    body = "".join(f"<tr><th>{html.escape(k)}</th><td>{_fmt(v)}</td><td class='unit'>{html.escape(u)}</td></tr>"
                   for k, v, u in rows)
    return f"<table><tr><th>quantity</th><th>value</th><th>unit</th></tr>{body}</table>"


def _fmt(v) -> str:
    if v is None:
        return "–"
    if isinstance(v, (float, np.floating)):
        return "–" if not np.isfinite(v) else f"{float(v):.4g}"
    if isinstance(v, (list, tuple)):
        return html.escape(", ".join(_plain(x) for x in v))
    return html.escape(str(v))


def _plain(x) -> str:
    return f"{x:.4g}" if isinstance(x, float) else str(x)


def _pct(v):
    return None if v is None or not np.isfinite(v) else 100.0 * float(v)


# units of the scenario/law fields the settings tables show (names without a unit suffix)
_FIELD_UNITS = {"scale": "m / VO unit, log-uniform", "delay_steps": "control ticks, integer-uniform",
                "scene_distance_m": "m, uniform", "rate_hz": "Hz", "vo_rate_hz": "Hz (0: the control rate)",
                "duration_s": "s", "scale_drift_per_min": "1/min, uniform", "wind_mps": "m/s, uniform",
                "vertical_wind_mps": "m/s, uniform", "p_gain": "–", "window_samples": "samples",
                "n_windows": "sub-windows", "n_windows_stable": "sub-windows", "max_step_ratio": "–",
                "noise_distance_exponent": "–", "overestimation_distance_exponent": "–",
                "vo_filter_accel_density": "VO units / s^1.5", "vo_filter_meas_sigma": "VO units"}


def _unit_of(key: str, u: dict) -> str:
    if key in _FIELD_UNITS:
        return _FIELD_UNITS[key]
    if key == "d_thr":
        return u["D"]
    if key in ("k0", "k_max"):
        return u["K"]
    if key == "alpha":
        return u["alpha"]
    for suf, name in (("_per_s2", "1/s²"), ("_per_s", "1/s"), ("_mps", "m/s"), ("_m", "m"), ("_s", "s"),
                      ("_hz", "Hz")):
        if key.endswith(suf):
            return name
    return ""


def settings_tables(scenario, law, law_info: dict | None) -> str:
    """The scenario distribution and the law's settings as two tables with units."""
    u = units(scenario.control)
    sd = scenario.to_dict()
    rows = []
    for k, v in sd.items():
        if k == "vo_noise":
            v = "calibrated table (see config.json)" if v else "none (parametric model)"
        elif k == "vehicle_overrides":
            v = ", ".join(f"{a} = {b}" for a, b in v.items()) if v else "none"
        rows.append((k, v, _unit_of(k, u)))
    from .config import to_dict
    lrows = [(k, v, _unit_of(k, u)) for k, v in to_dict(law).items()]
    info = law_info or {}
    src = (f"parameters from {info['params_file']}" if info.get("params_file") else
           "the thesis's choices: D_thr by control mode, α by the zero-intercept regression on a calibration batch")
    if info.get("alpha_by_delay"):
        src += "; α per episode from its delay, α(N) table " + ", ".join(f"{a:.4g}" for a in info["alpha_by_delay"])
    return (f"<h3>Scenario distribution</h3>{unit_table(rows)}"
            f"<h3>Estimator law</h3><p>{html.escape(src)}.</p>{unit_table(lrows)}")


def summary_rows(summary: dict, control: str) -> list[tuple[str, object, str]]:
    """The summary table of the report: fractions shown as percent, every quantity with its unit."""
    u = units(control)
    s = summary
    rows = [("episodes (test)", s["episodes"], "episodes"), ("valid estimates", s["valid_episodes"], "episodes"),
            ("failures (no estimate, crash or NaN)", _pct(s["failure_rate"]), "%"),
            ("crashes", _pct(s["crash_rate"]), "%"),
            ("median |scale error|", _pct(s["median_abs_scale_error"]), "%"),
            ("mean |scale error|", _pct(s["mean_abs_scale_error"]), "%"),
            ("90th percentile |scale error|", _pct(s["p90_abs_scale_error"]), "%"),
            ("median scale error (bias; + = λ̂ too large)", _pct(s["median_scale_error"]), "%"),
            ("Fig. 7 fit on the test episodes: α̂", s["alpha_fit"], u["alpha"]),
            ("Fig. 7 fit on the test episodes: R² (centered)", s["r2_zero_intercept"], "–")]
    if s.get("calibration_alpha_fit") is not None:
        rows += [("calibration: α̂", s["calibration_alpha_fit"], u["alpha"]),
                 ("calibration: R² (centered)", s.get("calibration_r2_zero_intercept"), "–"),
                 ("calibration episodes (seed)", f"{s.get('calibration_episodes')} ({s.get('calibration_seed')})", "")]
    rows += [("α used by the law", s.get("alpha_used"), u["alpha"] + (" (constant)" if s.get("alpha_model") ==
                                                                       "constant" else " (at the nominal delay)")),
             ("median estimation time", s["median_t_est_s"], "s"),
             ("median peak oscillation while adapting", s["median_peak_amp_m"], "m"),
             ("median horizontal drift while adapting", s["median_drift_xy_m"], "m"),
             ("median RTF hover RMSE", s["median_rtf_rmse_m"], "m")]
    if s.get("wall_s") is not None:
        rows.append(("wall time of this invocation", s["wall_s"], "s"))
    return rows


def write_montecarlo_report(out: Path, ep: dict, summary: dict, trace: dict | None, law, scenario,
                            meta: dict, *, law_info: dict | None = None, traces: dict | None = None) -> None:
    """Figures (PNG) and ``report.html`` of a Monte-Carlo run into ``out``.

    ``trace``: one recorded episode for Fig. 6; ``traces``: recorded episodes (leading axis) with their
    ``delay_steps`` and ``scene_distance_m`` for Fig. 9 (the VO velocity error by distance).
    """
    from . import theory
    out = Path(out)
    u = units(scenario.control)
    s = summary
    n_valid = s["valid_episodes"]
    sections: list = [("Summary", unit_table(summary_rows(s, scenario.control)))]
    if trace is not None:
        title = (f"episode 0: λ = {float(trace['scale']):.3g} m/VO, N = {int(trace['delay_steps'])} ticks, "
                 f"wall at {float(trace['scene_distance_m']):.2f} m") if "scale" in trace else ""
        fig, _ = episode_plot(trace, law.d_thr, title=title, control=scenario.control)
        sections.append(("Time evolution of one episode (thesis Fig. 6)", Figure(
            fig_to_png(fig), "fig6_episode.png",
            "Three stacked time plots of one episode: the gain K rising then falling, the detector D crossing "
            "the threshold, and the true height.",
            f"Reproduces thesis Fig. 6 for the first episode of the stream. Top: the adaptive gain K; middle: "
            f"the detector D against D_thr = {law.d_thr:.3g} {u['D']}; bottom: the true height. White: step 1 (K "
            f"rising), orange: step 2 (K decreasing after the first detection), green: RTF after the estimate.")))
    calib = None
    if s.get("calibration_alpha_fit") is not None:
        calib = {"alpha": s["calibration_alpha_fit"], "r2": s.get("calibration_r2_zero_intercept"),
                 "episodes": s.get("calibration_episodes")}
    elif s.get("alpha_model") == "constant" and s.get("alpha_used") is not None:
        calib = {"alpha": s["alpha_used"], "r2": None, "episodes": None}
    fig, _ = kcr_vs_scale_plot(ep, s["alpha_fit"], s["r2_zero_intercept"], calibration=calib,
                               control=scenario.control)
    cal_txt = (f" The dashed line is the α the law used ({calib['alpha']:.4g} {u['alpha']}"
               + (f", fitted on {calib['episodes']} calibration episodes of another seed, R² {calib['r2']:.4f}"
                  if calib.get("episodes") else "") + ").") if calib else ""
    sections.append(("Critical gain against scale (thesis Fig. 7)", Figure(
        fig_to_png(fig), "fig7_kcr_vs_scale.png",
        f"Scatter of the estimated critical gain against the true scale for {n_valid} test episodes with a "
        f"straight line through the origin of slope {s['alpha_fit']:.4g}.",
        f"Reproduces thesis Fig. 7: K_cr = (k_up + k_down)/2 of the {n_valid} valid test episodes against their "
        f"true λ. Zero-intercept least squares on these episodes: <b>α̂ = {s['alpha_fit']:.6g} {u['alpha']}, "
        f"centered R² = {s['r2_zero_intercept']:.6f}</b> (R² = 1 − Σ(K − α̂λ)² / Σ(K − K̄)²).{cal_txt}")))
    edges = band_edges(scenario, ep)
    fig, _ = error_breakdown_plot(ep, edges)
    sections.append(("Scale error against delay and scene distance (thesis Fig. 8)", Figure(
        fig_to_png(fig), "fig8_scale_error.png",
        "Left: box plots of the absolute scale error in percent per measurement delay; right: median and 90th "
        "percentile of the absolute scale error per scene-distance band, each with its episode count.",
        "Reproduces thesis Fig. 8 over the valid test episodes: |λ̂/λ − 1| in percent. Left: one box per "
        "measurement delay (box: quartiles, whiskers: 1.5 IQR, outliers hidden; n = valid episodes under each "
        "box). Right: per scene-distance band, the median and the 90th percentile (n = valid episodes of the band).")))
    bands = distance_bands(ep, edges)
    brows = [{"band [m]": f"{r['band_m'][0]:.3g}–{r['band_m'][1]:.3g}", "episodes": r["episodes"],
              "valid": r["valid"], "failures [%]": _pct(r["failure_rate"]),
              "median |err| [%]": _pct(r["median_abs_scale_error"]), "p90 |err| [%]": _pct(r["p90_abs_scale_error"]),
              "median err [%]": _pct(r["median_scale_error"])} for r in bands]
    sections.append(("Scale error per scene-distance band (thesis table)",
                     "<p>Test episodes per scene-distance band (the last band includes its upper edge); errors "
                     "over the valid estimates, failures over all episodes of the band; signed error + = λ̂ too "
                     "large.</p>" + rows_table(brows)))
    if traces is not None and len(np.atleast_1d(traces["delay_steps"])):
        errs = [(float(traces["scene_distance_m"][i]),
                 vo_velocity_errors({k: np.asarray(v)[i] for k, v in traces.items()
                                     if np.ndim(v) == 2}, int(traces["delay_steps"][i])))
                for i in range(len(traces["delay_steps"]))]
        errs = [(d, e) for d, e in errs if len(e)]
        if errs:
            fig, _ = vo_error_plot(errs)
            sections.append(("VO velocity error by scene distance (thesis Fig. 9)", Figure(
                fig_to_png(fig), "fig9_vo_velocity_error.png",
                f"Histograms of the metric vertical VO velocity error for {len(errs)} recorded episodes at "
                "different scene distances.",
                "Reproduces thesis Fig. 9 with the study's VO measurement model: per recorded episode (the first "
                f"{len(errs)} of the stream), λ(t)·V_z^v − V_z at the measurement's capture instant, m/s, over "
                "the valid samples of the whole episode. The thesis measured ORB-SLAM against motion capture; "
                "here the spread grows with distance as the scenario's noise model says (noise σ and the "
                "one-sided over-estimation tail).")))
    veh = scenario.vehicle_config()
    n_mid = int(round(0.5 * sum(scenario.delay_steps)))
    locus = theory.root_locus_map(1.0, mass_kg=veh.mass_kg, ts_s=veh.ctrl_dt_s, delay_steps=n_mid,
                                  mode=scenario.control)
    fig, _ = theory.root_locus_plot(locus)
    sections.append((f"Root locus at N = {n_mid} (thesis Fig. 3)", Figure(
        fig_to_png(fig), "fig3_root_locus.png",
        f"Root locus of the delayed vertical loop in the z-plane with the unit circle; the branches leave the "
        f"circle at the critical gain {locus.k_cr:.4g}.",
        f"Reproduces thesis Fig. 3: closed-loop poles of the {scenario.control}-mode vertical loop on unscaled "
        f"VO (λ = 1, m = {veh.mass_kg:g} kg, T_s = {veh.ctrl_dt_s:g} s, N = {n_mid} ticks: the middle of the "
        f"scenario's delay range) as the gain K grows; K_cr = {locus.k_cr:.4g} {u['K']} where a pair crosses "
        f"the unit circle (diffscale.theory).")))
    sections.append(("Settings", settings_tables(scenario, law, law_info)))
    for _, body in sections:
        if isinstance(body, Figure):
            from .io import write_bytes_atomic
            write_bytes_atomic(out / body.name, body.png)
    intro = ("<p>Monte-Carlo evaluation of the stability-based scale estimator (Seong Hun Lee, <i>Stability-based "
             "Scale Estimation of Monocular SLAM for Autonomous Quadrotor Navigation</i>, MSc thesis, TU Delft, 2017) "
             f"over {s['episodes']} test episodes drawn from the scenario distribution below. Scale error = λ̂/λ − 1; "
             "percentages are of λ. Columns of <code>episodes.csv</code> and keys of <code>summary.json</code>: "
             "README, “Output reference”.</p>")
    write_text_atomic(out / "report.html", html_report("diffscale Monte-Carlo report", sections, meta=meta,
                                                       intro=intro))
