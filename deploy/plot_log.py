"""Draw a flight log: ``python -m deploy.plot_log LOGDIR [--out FILE.png]``.

Panels (the paper's Fig. 6 layout plus the flight): gain K and λ'/λ̂; detector D against D_thr;
height (true and λ̂-scaled VO when available) with the flight mode; commands. Failsafe events
are marked on every panel. Writes ``LOGDIR/flight.png`` by default.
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
    ax[0].set_ylabel("gain K")
    ax0b.set_ylabel("scale")
    ax[0].legend(loc="upper left")
    ax0b.legend(loc="upper right")
    ax[1].plot(t, L["d"], label="D")
    if summ.get("d_thr") is not None:
        ax[1].axhline(summ["d_thr"], color="r", ls="--", label="D_thr")
    ax[1].set_ylabel("detector D")
    ax[1].legend()
    if np.isfinite(L["true_z_m"]).any():
        ax[2].plot(t, L["true_z_m"], label="true z (m)")
    scale = summ.get("scale_est")
    if scale:
        ax[2].plot(t, scale * L["vo_z"] + np.nanmedian(L["true_z_m"] - scale * L["vo_z"]) if np.isfinite(
            L["true_z_m"]).any() else scale * L["vo_z"], lw=0.8, label="λ̂ · VO z (offset-aligned)")
    ax[2].set_ylabel("height")
    ax[2].legend()
    modes = L["flight_mode"]
    for i, m in enumerate(sorted(set(modes.tolist()))):
        sel = modes == m
        ax[2].fill_between(t, 0, 1, where=sel, transform=ax[2].get_xaxis_transform(), alpha=0.08, color=f"C{i}",
                           label=None)
        if sel.any():
            ax[2].text(t[sel][0], 0.02, m, transform=ax[2].get_xaxis_transform(), fontsize=7)
    ax[3].plot(t, L["cmd_u_z"], label="u_z sent")
    ax[3].plot(t, L["cmd_a_x"], lw=0.7, label="a_x sent (m/s²)")
    ax[3].plot(t, L["cmd_a_y"], lw=0.7, label="a_y sent (m/s²)")
    ax[3].set_ylabel("commands")
    ax[3].set_xlabel("t (s)")
    ax[3].legend()
    for ev in events:
        if ev["name"] in ("mode", "vo_initialized", "waypoint"):
            continue
        for a in ax:
            a.axvline(ev["t_s"], color="k", lw=0.6, ls=":")
        ax[0].text(ev["t_s"], 0.9, ev["name"], transform=ax[0].get_xaxis_transform(), rotation=90, fontsize=7)
    title = f"{log_dir.name}: λ̂ {summ.get('scale_est')}, λ {summ.get('scale_true')}, t_est {summ.get('t_est_s')} s"
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    out = Path(out) if out else log_dir / "flight.png"
    fig.savefig(out, dpi=90)
    plt.close(fig)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m deploy.plot_log", description=__doc__.split("\n\n")[0])
    ap.add_argument("logdir")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        p = plot_flight(args.logdir, args.out)
    except (OSError, ValueError) as e:
        log.error("%s", e)
        return 2
    log.info("wrote %s", p)
    return 0


if __name__ == "__main__":
    sys.exit(main())
