"""The Monte-Carlo report says what its own episodes say: Fig. 7's fit recomputed from episodes.csv, counts
per band, percentages, units on every axis, alt text, the calibration next to the test fit, Fig. 9's VO
error against the measurement model, and a cached calibration on resume."""
import html
import json
import re
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("jax")

from diffscale import montecarlo, report  # noqa: E402
from diffscale.config import LawConfig, ScenarioConfig  # noqa: E402
from diffscale.io import read_csv  # noqa: E402

LAW = LawConfig(window_samples=10, n_windows=2, n_windows_stable=2, timeout_s=11.0, max_step_ratio=0.3)   # = mc_run's
SC = ScenarioConfig(duration_s=12.0, scale=(0.5, 3.0))


@pytest.fixture(scope="module")
def run(mc_run):
    return mc_run["out"], mc_run["law"], mc_run["info"], mc_run["summary"]


def test_fig7_numbers_equal_a_fit_recomputed_from_episodes_csv(run):
    out, law, info, summary = run
    ep = read_csv(out / "episodes.csv")
    ok = (ep["estimated"] == 1) & (ep["crashed"] == 0) & np.isfinite(ep["scale_error"])
    assert ok.sum() >= 12, "too few estimates for a meaningful fit"
    lam, k = ep["scale"][ok], ep["k_cr_est"][ok]
    alpha = np.sum(k * lam) / np.sum(lam * lam)                                # zero-intercept least squares
    r2 = 1 - np.sum((k - alpha * lam) ** 2) / np.sum((k - k.mean()) ** 2)      # centered R²
    saved = json.loads((out / "summary.json").read_text())
    assert saved["alpha_fit"] == pytest.approx(alpha, rel=1e-9)
    assert saved["r2_zero_intercept"] == pytest.approx(r2, rel=1e-9)
    page = html.unescape((out / "report.html").read_text())
    m = re.search(r"α̂ = ([0-9.e+-]+) N·s/m, centered R² = ([0-9.e+-]+)", page)
    assert m, "Fig. 7 caption with the test fit not found"
    assert float(m.group(1)) == pytest.approx(alpha, rel=1e-5)
    assert float(m.group(2)) == pytest.approx(r2, abs=1e-6)
    # the calibration's α (another seed) is reported beside it, not instead of it
    assert saved["calibration_alpha_fit"] == pytest.approx(info["calibration_alpha_fit"])
    assert saved["calibration_alpha_fit"] != pytest.approx(alpha, rel=1e-6)
    assert saved["alpha_used"] == pytest.approx(law.alpha)
    assert f"{saved['calibration_alpha_fit']:.4g}" in page
    # n in the caption is the number of valid test episodes
    assert f"{int(ok.sum())} valid test episodes" in page


def test_report_tables_counts_percent_units_and_alt_text(run):
    out, law, info, summary = run
    page = html.unescape((out / "report.html").read_text())
    ep = read_csv(out / "episodes.csv")
    # per-band table: the counts add up to every episode; valid counts to the valid ones
    band = page[page.index("per scene-distance band (thesis table)"):]
    band = band[:band.index("</table>")]
    cells = [re.findall(r"<td>([^<]*)</td>", row) for row in band.split("<tr>")[2:]]
    assert sum(int(c[1]) for c in cells) == len(ep["scale"]) == 24
    assert sum(int(c[2]) for c in cells) == summary["valid_episodes"]
    # fractions are shown as percent (the summary JSON keeps fractions)
    row = re.search(r"<th>median \|scale error\|</th><td>([^<]+)</td><td class='unit'>%</td>", page)
    assert float(row.group(1)) == pytest.approx(100 * summary["median_abs_scale_error"], rel=1e-3)
    # every image has alt text and a caption naming the thesis figure it reproduces
    imgs = re.findall(r"<img [^>]*>", page)
    assert len(imgs) == 5                                   # Fig. 6, 7, 8, 9, 3
    for tag in imgs:
        alt = re.search(r"alt='([^']*)'", tag)
        assert alt and len(alt.group(1)) > 20, tag[:80]
    for n in (3, 6, 7, 8, 9):
        assert f"Reproduces thesis Fig. {n}" in page
    for f in ("fig3_root_locus.png", "fig6_episode.png", "fig7_kcr_vs_scale.png", "fig8_scale_error.png",
              "fig9_vo_velocity_error.png"):
        assert (out / f).stat().st_size > 1000, f
    # settings: the scenario ranges and the law's parameters, with units
    assert "<th>scene_distance_m</th><td>2, 6</td><td class='unit'>m, uniform</td>" in page
    assert f"<th>d_thr</th><td>{law.d_thr:.4g}</td><td class='unit'>m/s²</td>" in page
    assert f"<th>window_samples</th><td>{LAW.window_samples}</td>" in page
    assert summary["wall_s"] >= summary["episodes_wall_s"] > 0


def test_every_axis_has_a_unit():
    """Figures: every labelled axis states its unit in brackets."""
    rng = np.random.default_rng(0)
    n = 40
    ep = {"scale": rng.uniform(0.5, 3, n), "delay_steps": rng.integers(3, 6, n).astype(float),
          "scene_distance_m": rng.uniform(2, 6, n), "estimated": np.ones(n), "crashed": np.zeros(n)}
    ep["k_cr_est"] = 9.0 * ep["scale"] * (1 + 0.05 * rng.normal(size=n))
    ep["scale_error"] = ep["k_cr_est"] / 9.0 / ep["scale"] - 1
    t = np.arange(300) * 0.01
    trace = {"t_s": t, "k": 1 + t, "d": np.sin(t), "z_m": 1 + 0.01 * np.sin(t), "phase": (t > 2).astype(int)}
    figs = [report.episode_plot(trace, 1.5)[0], report.kcr_vs_scale_plot(ep, 9.0, 0.95)[0],
            report.error_breakdown_plot(ep, np.linspace(2, 6, 5))[0],
            report.vo_error_plot([(2.0, rng.normal(0, 0.02, 100))])[0]]
    for fig in figs:
        for ax in fig.axes:
            for lab in (ax.get_xlabel(), ax.get_ylabel()):
                if lab:
                    assert re.search(r"\[[^\]]+\]", lab), lab
        report._plt().close(fig)
    # the phase colour key survives a title (it used to be replaced by it)
    fig, ax = report.episode_plot(trace, 1.5, title="episode 0")
    labels = [t.get_text() for t in ax[0].get_legend().get_texts()]
    assert "step 1: K rising" in labels and any("decreasing" in s for s in labels)
    report._plt().close(fig)


def test_fig9_vo_error_is_the_measurement_noise():
    """Without VO noise the error is zero (the delay alignment is right); with noise its spread is σ(d)."""
    from diffscale import rollout, scenarios
    law = LawConfig(alpha=10.0, timeout_s=4.0)
    sigma = 0.05
    sc = ScenarioConfig(duration_s=5.0, vo_velocity_noise_mps=sigma, noise_distance_exponent=0.0,
                        delay_steps=(4, 4), scale_drift_per_min=(0.5, 0.5))
    env = rollout.make_env(sc, law)
    noisy = scenarios.sample(sc, 3, 2)
    for ep, s in ((scenarios.with_overrides(noisy, vel_sigma_mps=0.0), 0.0), (noisy, sigma)):   # one compile
        _, tr = rollout.run_batch(env, ep, law, record=True)
        for i in range(2):
            e = report.vo_velocity_errors({k: np.asarray(v)[i] for k, v in tr.items()}, 4)
            assert len(e) > 400
            if s == 0:
                assert np.max(np.abs(e)) < 1e-4, np.max(np.abs(e))
            else:
                assert np.std(e) == pytest.approx(sigma, rel=0.12)
                assert abs(np.mean(e)) < 0.01


def test_resumed_run_reuses_the_calibration(run, mc_run, monkeypatch):
    out, law, info, summary = run
    assert info["calibration_wall_s"] > 0
    monkeypatch.setattr(montecarlo, "evaluate", lambda *a, **k: pytest.fail("calibration recomputed"))
    law2, info2 = montecarlo.paper_law(SC, 5, calibration_episodes=16, base=LAW, cache_dir=out / "chunks",
                                       run_key=mc_run["run_key"])
    assert law2 == law and info2["calibration_wall_s"] == 0.0
    assert info2["calibration_alpha_fit"] == info["calibration_alpha_fit"]


def test_report_in_a_browser_and_a_broken_one_fails(run, open_in_browser, assert_clean, tmp_path):
    """Headless Chromium: every figure of the report loads; the same page with one figure missing and one
    corrupt data URI is caught (the check can fail)."""
    out = run[0]
    assert_clean(open_in_browser(out / "report.html", "montecarlo_report"))
    page = (out / "report.html").read_text()
    first = re.search(r"<img src='data:image/png;base64,[^']+'", page).group(0)
    broken = page.replace(first, "<img src='fig_not_there.png'", 1)
    second = re.findall(r"data:image/png;base64,[^']+'", broken)[0]
    broken = broken.replace(second, "data:image/png;base64,iVBORw0KGgoAAAA'", 1)     # a truncated PNG
    (tmp_path / "broken").mkdir()
    (tmp_path / "broken" / "report.html").write_text(broken)
    res = open_in_browser(tmp_path / "broken" / "report.html", "broken_report")
    assert not res["ok"]
    assert len(res["broken_images"]) == 2, res["broken_images"]
    assert any("fig_not_there.png" in i["src"] for i in res["broken_images"])
    assert any("ERR_FILE_NOT_FOUND" in e for e in res["console_errors"]), res["console_errors"]
    with pytest.raises(AssertionError):
        assert_clean(res)
