"""Figures and the HTML report of a Monte-Carlo run. Reads saved arrays; never runs under ``jit``.

Figures follow the paper: Fig. 6 (one episode's K, D vs D_thr and height), Fig. 7 (K_cr vs λ with
the zero-intercept fit and R²), Fig. 8 (scale error against delay and scene distance) and Fig. 3
(root locus, from :mod:`diffscale.theory`).
"""
from __future__ import annotations

import base64
import html
import io
from pathlib import Path

import numpy as np

from .io import write_text_atomic


def _plt():
    import matplotlib
    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    return plt


def episode_plot(trace: dict, d_thr: float, *, title: str = ""):
    """Fig. 6: gain K, detector D against D_thr, and height over time for one episode."""
    plt = _plt()
    t = np.asarray(trace["t_s"])
    fig, ax = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
    ax[0].plot(t, trace["k"], label="K")
    ax[0].set_ylabel("gain K")
    ax[1].plot(t, trace["d"], label="D")
    ax[1].axhline(d_thr, color="r", ls="--", label="D_thr")
    ax[1].set_ylabel("D")
    ax[1].legend(loc="upper left")
    ax[2].plot(t, trace["z_m"], label="z (true)")
    ax[2].set_ylabel("height [m]")
    ax[2].set_xlabel("time [s]")
    phase = np.asarray(trace["phase"])
    for a in ax:
        for p, c in ((1, "#fde0c5"), (2, "#d5f5d5")):
            on = phase == p
            if on.any():
                a.axvspan(t[on][0], t[on][-1], color=c, alpha=0.6, lw=0)
    ax[0].set_title(title or "adaptive gain (orange: decreasing, green: RTF)")
    fig.tight_layout()
    return fig, ax


def kcr_vs_scale_plot(ep: dict, alpha: float, r2: float):
    """Fig. 7: estimated critical gain against the true scale with the zero-intercept fit."""
    plt = _plt()
    ok = ep["estimated"].astype(bool)
    fig, ax = plt.subplots(figsize=(6, 4.5))
    ax.scatter(ep["scale"][ok], ep["k_cr_est"][ok], s=6, alpha=0.5, label="episodes")
    lam = np.linspace(0, np.nanmax(ep["scale"]) * 1.05, 50)
    ax.plot(lam, alpha * lam, "r-", label=f"K = {alpha:.3g} λ  (R² = {r2:.3f})")
    ax.set_xlabel("true scale λ")
    ax.set_ylabel("estimated critical gain K_cr")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig, ax


def error_breakdown_plot(ep: dict, *, n_bins: int = 6):
    """Fig. 8: |scale error| against delay (box per delay) and against scene distance (binned)."""
    plt = _plt()
    ok = ep["estimated"].astype(bool) & np.isfinite(ep["scale_error"])
    err = 100 * np.abs(ep["scale_error"][ok])
    fig, ax = plt.subplots(1, 2, figsize=(10, 4))
    delays = ep["delay_steps"][ok].astype(int)
    ud = np.unique(delays)
    if len(ud):
        ax[0].boxplot([err[delays == d] for d in ud], positions=list(ud), widths=0.6, showfliers=False)
    ax[0].set_xlabel("delay [samples]")
    ax[0].set_ylabel("|scale error| [%]")
    dist = ep["scene_distance_m"][ok]
    if len(dist):
        edges = np.linspace(dist.min(), dist.max() + 1e-9, n_bins + 1)
        mid = 0.5 * (edges[1:] + edges[:-1])
        groups = [err[(dist >= a) & (dist < b)] for a, b in zip(edges[:-1], edges[1:])]
        med = [np.median(g) if len(g) else np.nan for g in groups]
        p90 = [np.percentile(g, 90) if len(g) else np.nan for g in groups]
        ax[1].plot(mid, med, "o-", label="median")
        ax[1].plot(mid, p90, "s--", label="90th percentile")
        ax[1].legend()
    ax[1].set_xlabel("scene distance [m]")
    ax[1].set_ylabel("|scale error| [%]")
    for a in ax:
        a.grid(alpha=0.3)
    fig.tight_layout()
    return fig, ax


def fig_to_png(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    _plt().close(fig)
    return buf.getvalue()


def save_figure(fig, path: Path) -> bytes:
    from .io import write_bytes_atomic
    data = fig_to_png(fig)
    write_bytes_atomic(path, data)
    return data


def html_report(title: str, sections: list[tuple[str, str | bytes]], *, meta: dict | None = None) -> str:
    """A self-contained HTML page: ``sections`` are (heading, html-string or PNG bytes)."""
    parts = [f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>",
             "<style>body{font-family:sans-serif;max-width:1000px;margin:2em auto}table{border-collapse:collapse}"
             "td,th{border:1px solid #ccc;padding:3px 8px;text-align:right}img{max-width:100%}</style></head><body>",
             f"<h1>{html.escape(title)}</h1>"]
    if meta:
        parts.append(dict_table(meta))
    for head, body in sections:
        parts.append(f"<h2>{html.escape(head)}</h2>")
        if isinstance(body, bytes):
            parts.append(f"<img src='data:image/png;base64,{base64.b64encode(body).decode()}'/>")
        else:
            parts.append(body)
    parts.append("</body></html>")
    return "\n".join(parts)


def dict_table(d: dict) -> str:
    rows = "".join(f"<tr><th style='text-align:left'>{html.escape(str(k))}</th><td>{_fmt(v)}</td></tr>"
                   for k, v in d.items())
    return f"<table>{rows}</table>"


def rows_table(rows: list[dict]) -> str:
    if not rows:
        return "<p>(none)</p>"
    cols = list(rows[0])
    head = "".join(f"<th>{html.escape(c)}</th>" for c in cols)
    body = "".join("<tr>" + "".join(f"<td>{_fmt(r.get(c))}</td>" for c in cols) + "</tr>" for r in rows)
    return f"<table><tr>{head}</tr>{body}</table>"


def _fmt(v) -> str:
    if isinstance(v, float):
        return "nan" if not np.isfinite(v) else f"{v:.4g}"
    return html.escape(str(v))


def write_montecarlo_report(out: Path, ep: dict, summary: dict, trace: dict | None, law, scenario,
                            meta: dict) -> None:
    """Figures (PNG) and ``report.html`` of a Monte-Carlo run into ``out``."""
    from . import theory
    out = Path(out)
    sections = [("Summary", dict_table(summary))]
    if trace is not None:
        fig, _ = episode_plot(trace, law.d_thr, title="one episode (paper Fig. 6)")
        sections.append(("Time evolution of one episode (Fig. 6)", save_figure(fig, out / "fig6_episode.png")))
    fig, _ = kcr_vs_scale_plot(ep, summary["alpha_fit"], summary["r2_zero_intercept"])
    sections.append(("Critical gain against scale (Fig. 7)", save_figure(fig, out / "fig7_kcr_vs_scale.png")))
    fig, _ = error_breakdown_plot(ep)
    sections.append(("Scale error against delay and scene distance (Fig. 8)",
                     save_figure(fig, out / "fig8_scale_error.png")))
    veh = scenario.vehicle_config()
    n_mid = int(round(0.5 * sum(scenario.delay_steps)))
    locus = theory.root_locus_map(1.0, mass_kg=veh.mass_kg, ts_s=veh.ctrl_dt_s, delay_steps=n_mid,
                                  mode=scenario.control)
    fig, _ = theory.root_locus_plot(locus)
    sections.append((f"Root locus at N = {n_mid} (Fig. 3)", save_figure(fig, out / "fig3_root_locus.png")))
    write_text_atomic(out / "report.html", html_report("diffscale Monte-Carlo report", sections, meta=meta))
