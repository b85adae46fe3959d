"""The identification report: PNG figures and ``report.html`` (figures embedded, PNGs also beside it).

Figures (``deploy.identify`` results, :mod:`deploy.ident_fit` fits):

* ``latency_fit.png`` — the fit criterion against the latency (at the best lag; per flight dashed) and
  the (lag, latency) surface: the latency is where the band-passed model explains the VO best,
* ``response_fit.png`` — band-passed VO position against the fitted model per flight, and the residual,
* ``vo_amplitude.png`` — the fitted time-varying VO gain against the chirp frequency (the VO's amplitude
  response; the latency comes from the phase only),
* ``noise_distance.png`` — metric VO position / velocity noise against scene distance with the fitted
  power law ``σ(d) = σ_2m (d / 2 m)^β``,
* ``residuals.png`` — position residual histograms (Gaussian of the robust σ overlaid, log scale for the
  tail) and the signed velocity residual ``r_v·sign(v)`` whose mean is the over-estimation tail μ.
"""
from __future__ import annotations

import base64
import html
import io
import json
import logging
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)


def _fig_latency(res):
    import matplotlib.pyplot as plt
    fit = res["_fit"]
    fig, ax = plt.subplots(1, 2, figsize=(11, 4))
    S = fit.sse_grid
    L = fit.latency_grid * 1e3
    prof = S.min(axis=0)
    ax[0].plot(L, prof - prof.min(), "k-", lw=2, label="all flights (lag re-fitted at each L)")
    for k, (s, s2) in enumerate(zip(fit.extra["per_flight_sse"], fit.extra["per_flight_s2"])):
        p = (s / s2).min(axis=0)
        ax[0].plot(L, p - p.min(), "--", lw=1, label=f"flight {k} (d = {res['_noises'][k].distance_m:g} m)")
    lat = res["latency"]
    ax[0].axvline(lat["latency_s"] * 1e3, color="r", lw=1)
    ax[0].axvspan((lat["latency_s"] - lat["sigma_s"]) * 1e3, (lat["latency_s"] + lat["sigma_s"]) * 1e3, color="r",
                  alpha=0.15)
    ax[0].set_yscale("symlog", linthresh=1.0)
    ax[0].set_xlabel("latency L, ms")
    ax[0].set_ylabel("Δχ² (profile over the lag)")
    ax[0].set_title(f"latency {lat['latency_s'] * 1e3:.1f} ± {lat['sigma_s'] * 1e3:.1f} ms = {lat['delay_steps']} ticks")
    ax[0].legend(fontsize=7)
    T = fit.tau_grid * 1e3
    cs = ax[1].contourf(L, T, np.log10(S - S.min() + 1.0), levels=20, cmap="viridis")
    fig.colorbar(cs, ax=ax[1], label="log10(Δχ² + 1)")
    ax[1].plot(lat["latency_s"] * 1e3, res["response"]["tau_s"] * 1e3, "r+", ms=12)
    ax[1].set_xlabel("latency L, ms")
    ax[1].set_ylabel("lag τ, ms")
    ax[1].set_title("fit surface: latency and lag trade at low frequency")
    fig.tight_layout()
    return fig


def _fig_amplitude(res):
    """The VO's amplitude response against the chirp frequency (g(t) / g at low frequency)."""
    import matplotlib.pyplot as plt
    exc = next((i["ident"]["excitation"] for i in res["_infos"] if i.get("ident")), None)
    fig, ax = plt.subplots(figsize=(6, 3.5))
    for k, c in enumerate(res["response"]["vo_amplitude_response"]):
        t = np.asarray(c["t_s"]) - c["t_s"][0]
        g = np.asarray(c["gain"])
        if exc:
            tc = t - exc["settle_s"]
            ok = (tc > exc["taper_s"]) & (tc < exc["duration_s"] - exc["taper_s"])
            f = exc["f0_hz"] * (exc["f1_hz"] / exc["f0_hz"]) ** (tc[ok] / exc["duration_s"])
            ax.semilogx(f, g[ok], label=f"d = {res['_noises'][k].distance_m:g} m")
            ax.set_xlabel("chirp frequency, Hz")
        else:
            ax.plot(t, g, label=f"flight {k}")
            ax.set_xlabel("t, s")
    ax.axhline(1.0, color="k", lw=0.5)
    ax.set_ylabel("VO amplitude / low-frequency amplitude")
    ax.set_title("VO amplitude response (the fitted g(t)); the phase alone sets L", fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


def _fig_response(res):
    import matplotlib.pyplot as plt
    ns = res["_noises"]
    fig, axes = plt.subplots(len(ns), 2, figsize=(12, 2.6 * len(ns)), squeeze=False,
                             gridspec_kw=dict(width_ratios=[3, 1]))
    for k, n in enumerate(ns):
        t = n.t_frames_s - n.t_frames_s[0]
        a = axes[k, 0]
        a.plot(t, n.y_pos_vo * n.scale * 1e3, "k.", ms=2, label="VO (high-passed) × λ̂")
        a.plot(t, n.model_pos_vo * n.scale * 1e3, "r-", lw=0.8, label="model from the commands")
        a.plot(t, n.residual_pos_m * 1e3 - 0.0, "b-", lw=0.5, alpha=0.6, label="residual")
        a.set_ylabel("z, mm")
        a.set_title(f"d = {n.distance_m:g} m, λ̂ = {n.scale:.4g} m/VO", fontsize=9)
        if k == 0:
            a.legend(fontsize=7, loc="upper right")
        b = axes[k, 1]
        seg = (t > 14.0) & (t < 14.6)
        b.plot(t[seg], n.y_pos_vo[seg] * n.scale * 1e3, "k.-", ms=3, lw=0.5)
        b.plot(t[seg], n.model_pos_vo[seg] * n.scale * 1e3, "r-", lw=1)
        b.set_title("zoom (high frequencies)", fontsize=9)
    axes[-1, 0].set_xlabel("t from the take-over, s")
    fig.tight_layout()
    return fig


def _fig_noise(res):
    import matplotlib.pyplot as plt
    ns = res["_noises"]
    d = np.array([n.distance_m for n in ns])
    fig, ax = plt.subplots(1, 2, figsize=(11, 4))
    for a, key, law, lab, unit in ((ax[0], "position_sigma_m", res["noise_law"]["position"], "position σ_p", "mm"),
                                   (ax[1], "velocity_std_mps", res["noise_law"]["velocity"], "velocity σ_v", "mm/s")):
        y = np.array([getattr(n, key) for n in ns]) * 1e3
        a.plot(d, y, "ko", label=lab)
        if key == "velocity_std_mps":
            a.plot(d, np.array([n.velocity_from_position_mps for n in ns]) * 1e3, "bs", mfc="none",
                   label="VO filter of white σ_p")
            a.plot(d, np.array([n.velocity_extra_sigma_mps for n in ns]) * 1e3, "g^", mfc="none", label="extra")
        if key == "position_sigma_m":
            a.plot(d, np.array([n.position_sigma_hover_m for n in ns]) * 1e3, "bx", label="plain hover only")
        if np.isfinite(law.get("exponent", np.nan)):
            dd = np.linspace(max(d.min() * 0.8, 0.5), d.max() * 1.2, 50)
            a.plot(dd, law["sigma_2m"] * (dd / 2.0) ** law["exponent"] * 1e3, "r-",
                   label=f"σ_2m {law['sigma_2m'] * 1e3:.3g} {unit} · (d/2)^{law['exponent']:.2f}")
        a.set_xlabel("scene distance, m")
        a.set_ylabel(f"{lab}, {unit}")
        a.legend(fontsize=7)
        a.set_ylim(bottom=0)
    fig.tight_layout()
    return fig


def _fig_residuals(res):
    import matplotlib.pyplot as plt
    ns = res["_noises"]
    fig, ax = plt.subplots(1, 2, figsize=(11, 4))
    for n in ns:
        r = n.residual_pos_m * 1e3
        s = n.position_sigma_m * 1e3
        h, e = np.histogram(r / s, bins=np.linspace(-8, 8, 81), density=True)
        ax[0].step(0.5 * (e[1:] + e[:-1]), h, where="mid", label=f"d = {n.distance_m:g} m (σ_p {s:.3g} mm)")
        rv = n.residual_vel_signed_mps * 1e3
        if rv.size:
            sv = max(np.std(rv), 1e-9)
            h, e = np.histogram(rv / sv, bins=np.linspace(-6, 6, 61), density=True)
            ax[1].step(0.5 * (e[1:] + e[:-1]), h, where="mid",
                       label=f"d = {n.distance_m:g} m: μ {n.overestimation_raw_mps * 1e3:.2f} ± "
                             f"{n.overestimation_se_mps * 1e3:.2f} mm/s")
    x = np.linspace(-8, 8, 300)
    for a in ax:
        a.plot(x, np.exp(-0.5 * x * x) / np.sqrt(2 * np.pi), "k:", label="N(0, 1)")
        a.set_yscale("log")
        a.set_ylim(1e-4, 1)
        a.legend(fontsize=7)
    ax[0].set_xlabel("position residual / σ_p")
    ax[0].set_title("position residual (tail: log scale)")
    ax[1].set_xlabel("r_v · sign(v) / std")
    ax[1].set_title("velocity residual, signed by the motion (one-sided tail → μ > 0)")
    fig.tight_layout()
    return fig


FIGURES = (("latency_fit.png", _fig_latency, "Latency fit"), ("response_fit.png", _fig_response, "Response fit"),
           ("vo_amplitude.png", _fig_amplitude, "VO amplitude response against frequency"),
           ("noise_distance.png", _fig_noise, "VO noise against scene distance"),
           ("residuals.png", _fig_residuals, "Residual histograms and the tail"))


def write_report(res: dict, out, *, provenance: dict, config: dict | None = None) -> Path:
    """Write the PNGs and ``report.html`` into ``out`` (atomically); returns the report path."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from diffscale.io import write_bytes_atomic, write_text_atomic
    out = Path(out)
    parts = []
    for name, fn, title in FIGURES:
        try:
            fig = fn(res)
        except Exception as e:            # a figure must not cost the profile; say so in the report
            log.warning("figure %s failed: %s", name, e)
            parts.append(f"<h2>{html.escape(title)}</h2><p>figure failed: {html.escape(str(e))}</p>")
            continue
        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=90)
        plt.close(fig)
        write_bytes_atomic(out / name, buf.getvalue())
        b64 = base64.b64encode(buf.getvalue()).decode()
        parts.append(f"<h2>{html.escape(title)}</h2><img src=\"data:image/png;base64,{b64}\" alt=\"{name}\">")
    lat, r = res["latency"], res["response"]
    def _row(p):
        n, fit = p["noise"], p["fit"]
        return (f"<tr><td>{p['scene_distance_m']:g}</td><td>{fit.get('latency_s', float('nan')) * 1e3:.1f} ± "
                f"{fit.get('latency_sigma_s', float('nan')) * 1e3:.1f}</td><td>{fit.get('tau_s', float('nan')) * 1e3:.1f}</td>"
                f"<td>{n['scale']:.4g}</td><td>{p['camera']['rate_hz']:.2f}</td>"
                f"<td>{n['position_sigma_m'] * 1e3:.3g} / {n['position_sigma_hover_m'] * 1e3:.3g}</td>"
                f"<td>{n['velocity_std_mps'] * 1e3:.3g} / {n['velocity_std_hover_mps'] * 1e3:.3g}</td>"
                f"<td>{n['velocity_from_position_mps'] * 1e3:.3g}</td><td>{n['position_sigma_velocity_equiv_m'] * 1e3:.3g}</td>"
                f"<td>{n['velocity_extra_sigma_mps'] * 1e3:.3g}</td><td>{n['overestimation_raw_mps'] * 1e3:.3g}"
                f" ± {n['overestimation_se_mps'] * 1e3:.2g}</td><td>{n['dropout_rate_per_s']:.3g}</td>"
                f"<td>{html.escape(str(p['ended_by']))}</td></tr>")
    rows = "".join(_row(p) for p in res["per_flight"])
    hov = "; ".join(f"{h.get('thrust_offset_n', h.get('velocity_offset_mps', float('nan'))):+.4g}" for h in res["hover"])
    doc = f"""<!doctype html><html><head><meta charset="utf-8"><title>vehicle identification</title>
<style>body{{font-family:sans-serif;max-width:1200px;margin:auto}} td,th{{padding:2px 8px;text-align:right}}
img{{max-width:100%}} pre{{background:#f4f4f4;padding:8px}}</style></head><body>
<h1>Vehicle identification</h1>
<p>git {html.escape(provenance['git_rev'])}, {html.escape(provenance['created'])}; control {res['control']},
{res['rate_hz']:g} Hz, mass {res['mass_kg']:.3g} kg (preset {res['vehicle_preset']}).</p>
<ul>
<li><b>camera</b>: {res['camera']['rate_hz']:.2f} frames/s</li>
<li><b>camera latency</b> (capture to the companion): {lat['latency_s'] * 1e3:.1f} ± {lat['sigma_s'] * 1e3:.1f} ms
 = <b>{lat['delay_steps']} ticks</b> (profile delay_steps {lat['delay_steps_range']}; fit σ {lat['sigma_fit_s'] * 1e3:.1f} ms,
 spread over flights {lat['spread_across_flights_s'] * 1e3:.1f} ms; band {lat['band_hz'][0]:.2g}–{lat['band_hz'][1]:.3g} Hz)</li>
<li><b>{html.escape(r['lag'])}</b>: {r['tau_s'] * 1e3:.1f} ± {r['sigma_s'] * 1e3:.1f} ms
 (study motor_tau_s {r['study_motor_tau_s']})</li>
<li><b>hover offset</b> per flight (N, or m/s): {hov}</li>
<li><b>thrust slope at hover</b>: {r.get('thrust_slope', float('nan')):.3f} (from the u² term: {html.escape(str(r.get('thrust_slope_model', '')))})</li>
<li>camera latency = effective {lat['effective_latency_s'] * 1e3:.1f} ms − mean wait for the tick {lat['tick_wait_s'] * 1e3:.1f} ms</li>
</ul>
<table><tr><th>d, m</th><th>L eff., ms</th><th>τ, ms</th><th>λ̂</th><th>fps</th><th>σ_p all / hover, mm</th>
<th>σ_v all / hover, mm/s</th><th>filter of white σ_p, mm/s</th><th>σ_p white-equivalent, mm</th>
<th>extra σ_v</th><th>μ, mm/s</th><th>dropouts/s</th><th>ended by</th></tr>{rows}</table>
<p>Per flight: its own fit (L is the effective latency, with the wait for the tick). σ_v is the VO velocity against
the VO's own filter run on the fitted model; "filter of white σ_p" is what that filter makes of white position
noise of σ_p, and the white-equivalent σ_p the white position noise that would give the measured σ_v: the VO's
position noise is correlated from frame to frame when σ_v is below the filter's value.</p>
{''.join(parts)}
<h2>vehicle_profile.toml</h2><pre>{html.escape((out / 'vehicle_profile.toml').read_text()
                                              if (out / 'vehicle_profile.toml').exists() else '')}</pre>
<h2>provenance and resolved config</h2><pre>{html.escape(json.dumps(dict(provenance=provenance, config=config), indent=1, default=str))}</pre>
</body></html>"""
    p = out / "report.html"
    write_text_atomic(p, doc)
    return p
