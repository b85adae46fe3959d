"""Issue 15 flights against the loopback personalities (conftest.FLIGHTS): the ArduPilot preflight refusal,
a pilot take-over mid-adaptation with a foreign camera heartbeat all flight long, and the flight logs
(utc / autopilot clock in every record, live MCAP read back with the mcap package, summary provenance)."""
import csv
import datetime as dt
import json
import subprocess
import sys

import numpy as np
import pytest

from deploy.log import read_events, read_log
from tests.deploy.conftest import ROOT


def test_ardupilot_without_thrust_option_refuses_at_preflight(flights):
    res = flights.get("ardupilot_no_thrust_option")
    assert res["returncode"] == 2, res["stderr"]
    s = res["summary"]
    assert "GUID_OPTIONS = 0: needs bit 3 set (8" in s["refused"] and s["ended_by"] == "refused"
    ap = res["autopilot"]
    assert not ap["armed"] and not ap["flown"] and ap["params_set"] == 0 and ap["params"]["GUID_OPTIONS"] == 0


def test_pilot_takeover_mid_adaptation_stops_the_law_within_one_tick(flights):
    res = flights.get("pilot_takeover")
    assert res["returncode"] == 0, res["stderr"]
    s, ap = res["summary"], res["autopilot"]
    assert s["ended_by"] == "pilot_takeover" and s["pilot_control"] and s["landed"], s
    assert [e["name"] for e in s["failsafes"]] == ["pilot_takeover"] and not s["estimated"]
    # --set-params made the ArduPilot personality flyable; the camera's heartbeats were ignored all along
    assert int(ap["params"]["GUID_OPTIONS"]) & 8 and s["autopilot"]["target"] == [1, 1]
    # the pilot flew and landed; the companion never commanded a mode after the take-over
    assert ap["land_reason"] == "pilot" and ap["mode_commands_after_takeover"] == 0 and ap["landed"]
    L = read_log(res["log"])
    adapt = np.flatnonzero(L["flight_mode"] == "adapt")
    i = adapt[-1] + 1                                         # the first tick after the adaptation
    assert L["flight_mode"][i] == "pilot" and L["ap_mode"][i] == "ALT_HOLD"
    assert (L["ap_mode"][adapt] == "GUIDED_NOGPS").all()    # no foreign heartbeat moved the mode before
    assert np.isnan(L["k"][i]) and L["cmd_u_z"][i] == 0 and L["cmd_a_x"][i] == 0
    after = L["flight_mode"][i:]
    assert set(after) <= {"pilot", "landed"} and np.all(L["cmd_u_z"][i:] == 0)
    # the log lines up with the autopilot's clock: the take-over tick is one tick after the mode change
    dt_ms = L["ap_time_boot_ms"][i] - ap["takeover_t_s"] * 1000
    assert 0 <= dt_ms <= 10.0 + 1e-6, dt_ms
    assert np.all(np.diff(L["ap_time_boot_ms"]) >= 0) and np.all(np.diff(L["utc_s"]) >= 0)
    ev = [e for e in read_events(res["log"]) if e["name"] == "pilot_takeover"]
    assert len(ev) == 1 and ev[0]["ap_time_boot_ms"] == L["ap_time_boot_ms"][i - 1]


def _read_mcap(path):
    from mcap.reader import make_reader
    with open(path, "rb") as f:
        r = make_reader(f)
        summary = r.get_summary()
        msgs = [(ch.topic, sc, json.loads(m.data), m.log_time) for sc, ch, m in r.iter_messages()]
    return summary, msgs


def _check_mcap(log_dir):
    summary, msgs = _read_mcap(log_dir / "flight.mcap")
    topics = {c.topic: c for c in summary.channels.values()}
    assert set(topics) == {"/flight/tick", "/flight/event"}
    schemas = {s.name: s for s in summary.schemas.values()}
    assert set(schemas) == {"diffscale.FlightTick", "diffscale.FlightEvent"}
    tick_schema = json.loads(schemas["diffscale.FlightTick"].data)
    assert schemas["diffscale.FlightTick"].encoding == "jsonschema"
    assert tick_schema["properties"]["cmd_u_z"]["description"].startswith("N")           # units in the schema
    assert "ms" in tick_schema["properties"]["ap_time_boot_ms"]["description"]
    with open(log_dir / "flight_log.csv") as f:
        rows = list(csv.DictReader(f))
    ticks = [m for t, _, m, _ in msgs if t == "/flight/tick"]
    assert len(ticks) == len(rows) == summary.statistics.channel_message_counts[topics["/flight/tick"].id]
    assert len([1 for t, *_ in msgs if t == "/flight/event"]) == len(read_events(log_dir))
    assert [m["flight_mode"] for m in ticks] == [r["flight_mode"] for r in rows]
    assert [m["ap_time_boot_ms"] for m in ticks[:50]] == [float(r["ap_time_boot_ms"]) for r in rows[:50]]
    return ticks, msgs


@pytest.mark.parametrize("name", ["sitl_lam2_d5.5", "mav_lam2_d5.5"])
def test_flight_mcap_reads_back(flights, name):
    res = flights.get(name)
    assert res["returncode"] == 0, res["stderr"]
    ticks, msgs = _check_mcap(res["log"])
    t = np.array([m["t_s"] for m in ticks])
    np.testing.assert_allclose(np.array([m["ap_time_boot_ms"] for m in ticks]), np.round(t * 1000), atol=0.5)
    s = res["summary"]
    assert len(s["git_revision"]) == 40 and s["git_dirty"] in (True, False)
    created, start = dt.datetime.fromisoformat(s["created_utc"]), dt.datetime.fromisoformat(s["utc_start"])
    assert created.tzinfo is not None and 0 < (created - start).total_seconds() < 900
    assert abs(ticks[0]["utc_s"] - start.timestamp()) < 60


def test_export_mcap_of_an_older_log(flights, tmp_path):
    """A log of before issue 15 (no utc_s / ap_* columns, no MCAP) gets its flight.mcap from the CSV."""
    res = flights.get("sitl_lam2_d5.5")
    old = tmp_path / "old"
    old.mkdir()
    with open(res["log"] / "flight_log.csv") as f:
        rows = list(csv.reader(f))
    drop = [rows[0].index(c) for c in ("utc_s", "ap_time_boot_ms", "ap_mode")]
    with open(old / "flight_log.csv", "w", newline="") as f:
        csv.writer(f).writerows([[x for j, x in enumerate(r) if j not in drop] for r in rows])
    (old / "events.jsonl").write_text("".join(json.dumps({k: e[k] for k in ("t_s", "name", "detail")}) + "\n"
                                              for e in read_events(res["log"])))
    p = subprocess.run([sys.executable, "-m", "deploy.export_mcap", str(old)], cwd=ROOT, capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    summary, msgs = _read_mcap(old / "flight.mcap")
    ticks = [m for t, _, m, _ in msgs if t == "/flight/tick"]
    assert len(ticks) == len(rows) - 1
    lt = np.array([lt for t, _, _, lt in msgs if t == "/flight/tick"])
    assert np.all(np.diff(lt) >= 0) and lt[0] > 1.6e18          # UTC ns from the file's time, in order
    again = subprocess.run([sys.executable, "-m", "deploy.export_mcap", str(old)], cwd=ROOT, capture_output=True,
                           text=True)
    assert again.returncode == 1 and "exists" in again.stderr    # never replaces a file
