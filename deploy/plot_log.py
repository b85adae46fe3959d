"""Draw a flight log: ``python -m deploy.plot_log LOGDIR [--out FILE.png]``.

Panels (the paper's Fig. 6 layout plus the flight): gain K and λ'/λ̂; detector D against D_thr;
height (true and λ̂-scaled VO when available) with the flight mode; commands. Failsafe events
are marked on every panel. Writes ``LOGDIR/flight.png`` and ``LOGDIR/report.html`` (the summary, the
figure, the VO velocity error against ground truth where the log has it (thesis Fig. 9), the events),
all on one time base: the flight time ``t_s`` of ``flight_log.csv``, with the take-over stated once.
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

import numpy as np

from deploy.log import read_events, read_log

log = logging.getLogger(__name__)


def plot_flight(log_dir: str | Path, out: str | Path | None = None) -> Path:
    """Plot ``log_dir``'s flight log to ``out`` (default ``log_dir/flight.png``); returns the path."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    log_dir = Path(log_dir)
    L = read_log(log_dir)
    events = read_events(log_dir)
    summ = {}
    if (log_dir / "summary.json").exists():
        summ = json.loads((log_dir / "summary.json").read_text())
    t = L["t_s"]
    fig, ax = plt.subplots(4, 1, figsize=(10, 11), sharex=True)
    ax[0].plot(t, L["k"], label="K")
    ax0b = ax[0].twinx()
    ax0b.plot(t, L["scale"], "C1", label="λ' / λ̂ (m/VO)")
    u = _units(summ.get("control", "thrust"))
    ax[0].set_ylabel(f"gain K [{u['K']}]")
    ax0b.set_ylabel("scale [m / VO unit]")
    ax[0].legend(loc="upper left")
    ax0b.legend(loc="upper right")
    ax[1].plot(t, L["d"], label="D")
    if summ.get("d_thr") is not None:
        ax[1].axhline(summ["d_thr"], color="r", ls="--", label="D_thr")
    ax[1].set_ylabel(f"detector D [{u['D']}]")
    ax[1].legend()
    if np.isfinite(L["true_z_m"]).any():
        ax[2].plot(t, L["true_z_m"], label="true z (m)")
    scale = summ.get("scale_est")
    if scale:
        ax[2].plot(t, scale * L["vo_z"] + np.nanmedian(L["true_z_m"] - scale * L["vo_z"]) if np.isfinite(
            L["true_z_m"]).any() else scale * L["vo_z"], lw=0.8, label="λ̂ · VO z (offset-aligned)")
    ax[2].set_ylabel("height [m]")
    ax[2].legend()
    modes = L["flight_mode"]
    for i, m in enumerate(sorted(set(modes.tolist()))):
        sel = modes == m
        ax[2].fill_between(t, 0, 1, where=sel, transform=ax[2].get_xaxis_transform(), alpha=0.08, color=f"C{i}",
                           label=None)
        if sel.any():
            ax[2].text(t[sel][0], 0.02, m, transform=ax[2].get_xaxis_transform(), fontsize=7)
    ax[3].plot(t, L["cmd_u_z"], label=f"u_z sent ({u['u']})")
    ax[3].plot(t, L["cmd_a_x"], lw=0.7, label="a_x sent (m/s²)")
    ax[3].plot(t, L["cmd_a_y"], lw=0.7, label="a_y sent (m/s²)")
    ax[3].set_ylabel(f"commands [{u['u']} | m/s²]")
    ax[3].set_xlabel("flight time t [s]")
    ax[3].legend()
    for ev in events:
        if ev["name"] in ("mode", "vo_initialized", "waypoint"):
            continue
        for a in ax:
            a.axvline(ev["t_s"], color="k", lw=0.6, ls=":")
        ax[0].text(ev["t_s"], 0.9, ev["name"], transform=ax[0].get_xaxis_transform(), rotation=90, fontsize=7)
    g = lambda k, f: format(summ[k], f) if isinstance(summ.get(k), (int, float)) else "–"
    title = (f"{log_dir.name}: λ̂ {g('scale_est', '.4g')} m/VO, VO map λ {g('scale_true', '.4g')} m/VO, "
             f"t_est {g('t_est_s', '.2f')} s after the take-over")
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    out = Path(out) if out else log_dir / "flight.png"
    fig.savefig(out, dpi=90)
    plt.close(fig)
    return out


def _units(control: str) -> dict:
    from diffscale.report import units
    return units(control)


def takeover_time_s(events: list) -> float | None:
    """Flight time of the take-over (the mode change into ``adapt``): the law's times count from here."""
    for ev in events:
        if ev.get("name") == "mode" and str(ev.get("detail", "")).endswith("-> adapt"):
            return float(ev["t_s"])
    return None


def vo_velocity_errors(L: dict, scale: float) -> np.ndarray:
    """Metric vertical VO velocity error at each new frame, m/s (thesis Fig. 9): ``λ·V_z^v`` with the VO map's
    scale against ground truth, minus the true vertical velocity at the frame's capture time."""
    new = np.asarray(L["frame_new"], float) == 1
    ok = new & (np.asarray(L["vo_ok"], float) == 1) & np.isfinite(L["vo_vz"]) & np.isfinite(L["frame_t_s"])
    tv = np.isfinite(L["true_vz_mps"])
    if not ok.any() or tv.sum() < 2:
        return np.zeros(0)
    v_true = np.interp(L["frame_t_s"][ok], L["t_s"][tv], L["true_vz_mps"][tv])
    return scale * L["vo_vz"][ok] - v_true


def write_flight_report(log_dir: str | Path, png: Path | None = None) -> Path:
    """``log_dir/report.html``: summary, the flight figure, the VO velocity error (where truth exists), events."""
    import html
    from diffscale.io import write_text_atomic
    from diffscale.report import Figure, fig_to_png, html_report, rows_table, unit_table, vo_error_plot
    log_dir = Path(log_dir)
    png = png or plot_flight(log_dir)
    L = read_log(log_dir)
    events = read_events(log_dir)
    summ = json.loads((log_dir / "summary.json").read_text()) if (log_dir / "summary.json").exists() else {}
    t_to = takeover_time_s(events)
    u = _units(summ.get("control", "thrust"))
    pct = lambda v: None if v is None else 100.0 * v
    t_est = summ.get("t_est_s")
    rows = [("scale estimate λ̂", summ.get("scale_est"), "m / VO unit"),
            ("VO map scale against ground truth", summ.get("scale_true"), "m / VO unit"),
            ("scale error λ̂ / λ − 1", pct(summ.get("scale_error")), "% (+ = λ̂ too large)"),
            ("take-over (the companion flies)", t_to, "s flight time"),
            ("estimate made", None if t_est is None or t_to is None else t_to + t_est, "s flight time"),
            ("estimation time since the take-over (t_est_s)", t_est, "s"),
            ("K_cr", summ.get("k_cr"), u["K"]), ("α", summ.get("alpha"), u["alpha"]),
            ("D_thr", summ.get("d_thr"), u["D"]), ("RTF hover RMSE", summ.get("rtf_hover_rmse_m"), "m"),
            ("peak oscillation while adapting", summ.get("peak_oscillation_m"), "m"),
            ("landed", summ.get("landed"), ""), ("ended by", summ.get("ended_by"), ""),
            ("failsafes", ", ".join(f["name"] for f in summ.get("failsafes", [])) or "none", ""),
            ("flight time", summ.get("sim_time_s"), "s"), ("wall time", summ.get("wall_time_s"), "s")]
    sections = [("Summary", unit_table(rows)),
                ("Flight (thesis Fig. 6 layout)", Figure(
                    png.read_bytes(), png.name,
                    "Four stacked time plots of the flight: gain and scale, detector against threshold, height with "
                    "the flight modes, and the commands sent.",
                    "Top: the gain K and the pseudo-scale λ' (λ̂ after the estimate); second: the detector D against "
                    "D_thr; third: true height and λ̂-scaled VO height with the flight modes shaded; bottom: the "
                    "commands sent. Dotted lines: events. Time axis: flight time."))]
    lam = summ.get("scale_true")
    if lam:
        e = vo_velocity_errors(L, float(lam))
        if len(e) > 10:
            fig, _ = vo_error_plot([(float(summ.get("scene_distance_m") or np.nan), e)])
            sections.append(("VO velocity error against ground truth (thesis Fig. 9)", Figure(
                fig_to_png(fig), "fig9_vo_velocity_error.png",
                "Histogram of the metric vertical VO velocity error of this flight.",
                f"Reproduces thesis Fig. 9 for this flight: at each of the {len(e)} new VO frames, the VO's vertical "
                f"velocity times the VO map's scale ({float(lam):.4g} m / VO unit, against ground truth) minus the "
                "true vertical velocity at the frame's capture time, m/s.")))
    ev_rows = [{"flight time [s]": e["t_s"], "event": e["name"], "detail": e.get("detail", "")} for e in events]
    sections.append(("Events", "<p>Times are flight time; the law's own times (t_est_s) count from the take-over "
                               f"at {t_to if t_to is not None else '–'} s.</p>" + rows_table(ev_rows)))
    for _, body in sections:
        if isinstance(body, Figure) and body.name != png.name:
            from diffscale.io import write_bytes_atomic
            write_bytes_atomic(log_dir / body.name, body.png)
    meta = {"log": str(log_dir), "artifact": summ.get("artifact"), "vehicle": summ.get("vehicle_kind")}
    out = log_dir / "report.html"
    write_text_atomic(out, html_report(f"diffscale flight: {html.escape(log_dir.name)}", sections, meta=meta))
    return out


def main(argv=None) -> int:
    from diffscale.cli import HelpFormatter
    ap = argparse.ArgumentParser(prog="python -m deploy.plot_log",
                                 description="Draw a flight log (LOGDIR/flight.png) and write its report "
                                             "(LOGDIR/report.html); times are flight time.",
                                 formatter_class=HelpFormatter)
    ap.add_argument("logdir", help="flight log folder (flight_log.csv, events.jsonl, summary.json)")
    ap.add_argument("--out", default=None, help="figure path (default: LOGDIR/flight.png)")
    ap.add_argument("--no-report", action="store_true", help="draw the figure only, no LOGDIR/report.html")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        p = plot_flight(args.logdir, args.out)
        log.info("wrote %s", p)
        if not args.no_report:
            log.info("wrote %s", write_flight_report(args.logdir, p))
    except (OSError, ValueError) as e:
        log.error("%s", e)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
