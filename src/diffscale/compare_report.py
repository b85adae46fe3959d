"""Summary tables, band breakdowns and the HTML report of ``sweeps/compare_estimators.py``.

A *view* is one estimator under one excitation (``"inertial_kf@maneuver"``); the headline entry of an
estimator is its natural use: the stability method under its own oscillation, the sensor-based ones under
the deliberate maneuver (:data:`HEADLINE_EXCITATION`); every view is also in ``by_excitation``.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from . import report as R
from .compare import ESTIMATORS, EXCITATIONS, summarize_estimator

HEADLINE_EXCITATION = {"stability": "oscillation", "altimeter_ml": "maneuver", "inertial_kf": "maneuver"}
BAND_KEYS = {"scene_distance_m": "scene distance, m", "pos_sigma_m": "VO position noise σ, m",
             "accel_density": "accelerometer noise density, m/s²/√Hz", "alt_sigma_m": "altimeter noise σ, m"}


def view(res: dict, name: str, excitation: str) -> dict:
    """The episodes of one excitation with the fields of ``name`` under montecarlo's names."""
    sel = res["excitation"] == EXCITATIONS.index(excitation)
    v = {k: np.asarray(res[k])[sel] for k in ("scale", "crashed", *BAND_KEYS)}
    v.update(scale_error=res[f"{name}_scale_error"][sel], estimated=res[f"{name}_estimated"][sel],
             t_est_s=res[f"{name}_t_est_s"][sel])
    return v


def views(res: dict) -> list[tuple[str, str]]:
    present = [x for x in EXCITATIONS if np.any(res["excitation"] == EXCITATIONS.index(x))]
    return [(n, x) for n in ESTIMATORS for x in present if not (n == "stability" and x != "oscillation")]


def summarize(res: dict, seed: int = 0) -> dict:
    est = {}
    for name in ESTIMATORS:
        by = {}
        for n, x in views(res):
            if n == name:
                v = view(res, n, x)
                d = {"scale": v["scale"], f"{n}_estimated": v["estimated"] & ~v["crashed"].astype(bool),
                     f"{n}_scale_error": v["scale_error"], f"{n}_t_est_s": v["t_est_s"]}
                by[x] = summarize_estimator(d, n, seed=seed)
        head = HEADLINE_EXCITATION[name]
        if head in by:
            est[name] = {**by[head], "excitation": head, "by_excitation": by}
        elif by:
            x0 = next(iter(by))
            est[name] = {**by[x0], "excitation": x0, "by_excitation": by}
    return {"estimators": est}


def band_rows(v: dict, key: str, edges) -> list[dict]:
    rows = R.bands(v, key, edges, ci=True)
    ok = v["estimated"].astype(bool) & ~v["crashed"].astype(bool) & np.isfinite(v["scale_error"])
    x = np.asarray(v[key], float)
    for i, r in enumerate(rows):
        lo, hi = r["band"]
        inb = (x >= lo) & ((x <= hi) if i == len(rows) - 1 else (x < hi)) & ok
        r["median_t_est_s"] = float(np.median(v["t_est_s"][inb])) if inb.any() else float("nan")
    return rows


def edges_for(res: dict, key: str, n_bins: int = 4) -> np.ndarray:
    x = np.asarray(res[key], float)
    if np.ptp(x) <= 1e-12:
        return np.array([x.min(), x.max()])
    return np.unique(np.quantile(x, np.linspace(0, 1, n_bins + 1)))


def breakdown(res: dict) -> dict:
    """``{band key: {view: rows}}`` for every band key with spread in the episodes."""
    out = {}
    for key in BAND_KEYS:
        e = edges_for(res, key)
        if len(e) < 2 or e[-1] <= e[0]:
            continue
        out[key] = {f"{n}@{x}": band_rows(view(res, n, x), key, e) for n, x in views(res)}
    return out


def band_figure(bd: dict, metric: str, ylabel: str):
    plt = R._plt()
    keys = list(bd)
    fig, axes = plt.subplots(1, max(1, len(keys)), figsize=(4.2 * max(1, len(keys)), 3.6), squeeze=False)
    for ax, key in zip(axes[0], keys):
        for name, rows in bd[key].items():
            mid = [0.5 * (r["band"][0] + r["band"][1]) for r in rows]
            y = [r[metric] for r in rows]
            if not np.any(np.isfinite(y)):
                continue
            if metric == "median_abs_scale_error":
                ci = np.array([r["median_abs_scale_error_ci95"] for r in rows], float)
                lo = np.clip(np.nan_to_num(np.array(y) - ci[:, 0], posinf=0.0), 0, None)
                hi = np.clip(np.nan_to_num(ci[:, 1] - np.array(y), posinf=0.0), 0, None)
                ax.errorbar(mid, y, yerr=[lo, hi], marker="o", capsize=3, label=name)
            else:
                ax.plot(mid, y, marker="o", label=name)
        ax.set_xlabel(BAND_KEYS[key])
        ax.set_ylabel(ylabel)
        if key == "accel_density":
            ax.set_xscale("log")
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    return fig


def excitation_figure(summary: dict):
    plt = R._plt()
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.6))
    labels, err, fail, t = [], [], [], []
    for name, e in summary["estimators"].items():
        for x, s in e["by_excitation"].items():
            labels.append(f"{name}\n{x}")
            err.append(s["median_abs_scale_error"])
            fail.append(s["failure_rate"])
            t.append(s["median_t_est_s"])
    pos = np.arange(len(labels))
    for ax, y, yl in zip(axes, (err, fail, t), ("median |scale error|", "failure rate", "median t_est, s")):
        ax.bar(pos, np.nan_to_num(y))
        ax.set_xticks(pos)
        ax.set_xticklabels(labels, fontsize=6, rotation=60)
        ax.set_ylabel(yl)
    fig.tight_layout()
    return fig


def write_report(out: Path, res: dict, summary: dict, *, meta: dict, settings: dict) -> None:
    from .io import write_text_atomic
    bd = breakdown(res)
    rows = []
    for name, e in summary["estimators"].items():
        for x, s in e["by_excitation"].items():
            rows.append({"estimator": name, "excitation": x, "episodes": s["episodes"],
                         "failure_rate": s["failure_rate"], "median_abs_scale_error": s["median_abs_scale_error"],
                         "ci95": s["median_abs_scale_error_ci95"], "p90_abs_scale_error": s["p90_abs_scale_error"],
                         "median_scale_error": s["median_scale_error"], "median_t_est_s": s["median_t_est_s"]})
    sections = [("Side by side (same episodes)", R.rows_table(rows)),
                ("By excitation", R.Figure(R.save_figure(excitation_figure(summary), out / "fig_excitation.png"),
                                           "fig_excitation.png", "error, failures and time by excitation",
                                           "Median |scale error| (valid estimates), failure rate and median time to "
                                           "estimate per estimator and excitation."))]
    if bd:
        sections.append(("Error by scene distance, VO noise, IMU grade, altimeter", R.Figure(
            R.save_figure(band_figure(bd, "median_abs_scale_error", "median |scale error|"), out / "fig_error_bands.png"),
            "fig_error_bands.png", "error by band", "Median |scale error| per band with 95 % bootstrap intervals "
            "(failures counted as infinite: an open bar means the band's median is a failure).")))
        sections.append(("Time to estimate by band", R.Figure(
            R.save_figure(band_figure(bd, "median_t_est_s", "median t_est, s"), out / "fig_time_bands.png"),
            "fig_time_bands.png", "time to estimate by band", "Median time to estimate of the valid estimates.")))
        sections.append(("Failure rate by band", R.Figure(
            R.save_figure(band_figure(bd, "failure_rate", "failure rate"), out / "fig_failure_bands.png"),
            "fig_failure_bands.png", "failure rate by band", "Fraction of episodes without an estimate.")))
    sections.append(("Settings", R.dict_table(settings)))
    intro = ("<p>Every estimator on the same episodes (same seed, same VO noise draws). A sensor-based "
             "estimator is <em>estimated</em> when its relative standard deviation (ML: the Cramér-Rao bound "
             "at λ̂; KF: its posterior) falls below tol; its estimate is the value at that time. The stability "
             "method flies its own oscillation; <em>hover</em> freezes its gain (no excitation), "
             "<em>maneuver</em> adds a deliberate open-loop vertical thrust sinusoid.</p>")
    write_text_atomic(out / "report.html", R.html_report("Scale estimators head to head", sections, meta=meta,
                                                         intro=intro))
