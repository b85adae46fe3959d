"""The flight report (``python -m deploy.plot_log LOGDIR``) as a reader sees it, and one time base in a
flight's log, events and messages: flight time, with the take-over stated once."""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from deploy.log import read_events, read_log

ROOT = Path(__file__).resolve().parents[2]


def test_flight_report_in_a_browser(flights, open_in_browser, assert_clean):
    res = flights.get("sitl_lam1.1_d4.5")
    log_dir = res["log"]
    r = subprocess.run([sys.executable, "-m", "deploy.plot_log", str(log_dir)], cwd=ROOT, capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    check = open_in_browser(log_dir / "report.html", "flight_report")
    assert_clean(check)
    assert len(check["images"]) == 2          # the flight and its VO velocity error (truth exists in SITL)
    page = (log_dir / "report.html").read_text()
    assert "Reproduces thesis Fig. 9" in page and "flight time" in page


def test_one_time_base_flight_time_with_the_take_over_stated_once(flights):
    res = flights.get("sitl_lam1.1_d4.5")
    log_dir, s = res["log"], res["summary"]
    events = read_events(log_dir)
    takeover = [e for e in events if e["name"] == "mode" and e["detail"].endswith("-> adapt")]
    assert len(takeover) == 1 and s["t_takeover_s"] == pytest.approx(takeover[0]["t_s"], abs=1e-3)
    est = [e for e in events if e["name"] == "estimate"]
    assert len(est) == 1
    # the estimate event sits at flight time = take-over + the law's t_est_s (within a tick)
    assert est[0]["t_s"] == pytest.approx(s["t_takeover_s"] + s["t_est_s"], abs=0.011)
    assert "t = " not in est[0]["detail"]                     # a duration since the take-over, said so
    assert "after the take-over" in est[0]["detail"]
    L = read_log(log_dir)
    assert L["t_s"][0] < s["t_takeover_s"] < L["t_s"][-1] and np.all(np.diff(L["t_s"]) > 0)
    # messages: every "t = " is flight time; the take-over is named once
    stamps = [float(x.split("t = ")[1].split(" s")[0]) for x in res["stderr"].splitlines() if "t = " in x]
    assert stamps and max(stamps) <= L["t_s"][-1] + 0.02
    assert sum("take-over at t = " in x for x in res["stderr"].splitlines()) == 1
    assert json.loads((log_dir / "summary.json").read_text())["t_takeover_s"] == s["t_takeover_s"]


def test_flight_summary_keys_are_documented(flights):
    """Every key a SITL flight's summary.json holds is in the README's output reference."""
    import importlib.util
    spec = importlib.util.spec_from_file_location("_outref", ROOT / "tests" / "test_output_reference.py")
    ref = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(ref)
    documented = set(ref.readme_names("flight summary.json"))
    for name in ("sitl_lam1.1_d4.5", "mav_lam2_d5.5", "inertial_lam1.6_d3"):
        keys = set(flights.get(name)["summary"])
        assert keys <= documented, sorted(keys - documented)
