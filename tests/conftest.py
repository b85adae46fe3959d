import os

os.environ.setdefault("MPLBACKEND", "Agg")
os.environ.setdefault("JAX_PLATFORMS", "cpu")


import shutil  # noqa: E402
from pathlib import Path  # noqa: E402

import pytest  # noqa: E402


@pytest.fixture(scope="session")
def sweeps_script():
    """``sweeps_script(name)``: the module of ``sweeps/<name>.py`` (the scripts are not a package), for calling its
    ``main`` / ``parse_args`` in-process."""
    import importlib.util
    root = Path(__file__).resolve().parents[1] / "sweeps"

    def load(name: str):
        spec = importlib.util.spec_from_file_location(f"_sweeps_{name}", root / f"{name}.py")
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        return mod
    return load


@pytest.fixture(scope="session")
def browser():
    """Headless Chromium for the report tests. Missing: the tests skip, or fail where
    ``DIFFSCALE_REQUIRE_BROWSER=1`` (CI installs Chromium and sets it, so a report check never skips silently)."""
    from diffscale.report_check import find_chromium
    exe = find_chromium()
    if exe is None:
        msg = "no Chromium (apt-get install chromium, or set DIFFSCALE_CHROMIUM)"
        if os.environ.get("DIFFSCALE_REQUIRE_BROWSER") == "1":
            pytest.fail(msg + " but DIFFSCALE_REQUIRE_BROWSER=1")
        pytest.skip(msg)
    return exe


@pytest.fixture
def open_in_browser(browser, tmp_path):
    """``open_in_browser(report, name)``: the report in headless Chromium; returns the check result (see
    :func:`diffscale.report_check.check_report`) with a full-page screenshot in the test's folder
    (``name.png``; also copied to ``$DIFFSCALE_SCREENSHOT_DIR`` when set)."""
    from diffscale.report_check import check_report

    def run(report, name: str) -> dict:
        shot = tmp_path / f"{name}.png"
        res = check_report(report, screenshot=shot, chromium=browser)
        res["screenshot"] = shot
        if os.environ.get("DIFFSCALE_SCREENSHOT_DIR"):
            d = Path(os.environ["DIFFSCALE_SCREENSHOT_DIR"])
            d.mkdir(parents=True, exist_ok=True)
            shutil.copy(shot, d / shot.name)
        return res
    return run


def _assert_clean(res: dict) -> None:
    """A report as a reader sees it: every image loaded, with alt text, and no console error."""
    assert res["images"], "no images on the page"
    assert not res["broken_images"], res["broken_images"]
    assert not res["missing_alt"], res["missing_alt"]
    assert not res["console_errors"], res["console_errors"]
    assert res["screenshot"].stat().st_size > 20_000


@pytest.fixture
def assert_clean():
    """``assert_clean(result)`` of :func:`open_in_browser`: every image loaded, alt text, no console error."""
    return _assert_clean


@pytest.fixture(scope="session")
def mc_run(tmp_path_factory):
    """A small Monte-Carlo run of the paper law (calibrated α, cached) with its report: shared by the report
    tests and the browser test. Short windows so that its few episodes give a real Fig. 7."""
    from diffscale import montecarlo
    from diffscale.config import LawConfig, ScenarioConfig
    law0 = LawConfig(window_samples=10, n_windows=2, n_windows_stable=2, timeout_s=11.0, max_step_ratio=0.3)
    sc = ScenarioConfig(duration_s=12.0, scale=(0.5, 3.0))
    out = tmp_path_factory.mktemp("mc")
    # as sweeps/monte_carlo.py does: claim the folder (diffscale.outputs), then calibrate into its chunks/
    from diffscale import outputs
    from diffscale.config import to_dict
    with outputs.claim(out, "monte_carlo", {"scenarios": sc.to_dict(), "params": {"paper": True, "base": to_dict(law0),
                                                                                 "calibration_episodes": 16},
                                            "episodes": 24, "seed": 5, "chunk_size": 16}) as rf:
        law, info = montecarlo.paper_law(sc, 5, calibration_episodes=16, base=law0, cache_dir=out / "chunks",
                                         run_key=rf.run_key)
        summary = montecarlo.run_to_dir(out, sc, law, episodes=24, seed=5, chunk_size=16, law_info=info, n_traces=3,
                                        run=rf)
    return {"out": out, "law": law, "info": info, "summary": summary, "scenario": sc, "base": law0,
            "run_key": rf.run_key}


# Session fixtures that several modules share: under pytest-xdist (`make test` runs `-n auto --dist loadgroup`) the
# modules that use one run in one worker, so the fixture is built once (the SITL flights are 14 fly.py processes).
SHARED_SESSION_FIXTURES = ("flights", "mc_run")


def pytest_collection_modifyitems(config, items):
    """One xdist group per test module, or per shared session fixture for the modules that use it: a module's tests
    stay in one worker (its module fixtures are built once), and so do all users of a shared session fixture."""
    if not config.pluginmanager.hasplugin("xdist") or config.getoption("dist", "no") != "loadgroup":
        return
    uses: dict[str, str] = {}
    for item in items:
        mod = item.nodeid.split("::")[0]
        for name in SHARED_SESSION_FIXTURES:
            if name in getattr(item, "fixturenames", ()):
                uses.setdefault(mod, name)
    for item in items:
        if item.get_closest_marker("xdist_group") is None:
            mod = item.nodeid.split("::")[0]
            item.add_marker(pytest.mark.xdist_group(uses.get(mod, mod)))
