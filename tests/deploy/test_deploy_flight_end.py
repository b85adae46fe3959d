"""How a flight ends (issue 19 items 4, 8): SIGTERM is logged as SIGTERM, a second Ctrl-C cannot abort the
landing, an interrupt while arming or taking off still lands, and no flight log is ever replaced.

The flights here are a scripted stand-in vehicle (no physics, no camera): what is tested is the flight's
bookkeeping of signals and landings, in the real :class:`deploy.flight.Flight`, in-process."""
import json
import os
import signal
from pathlib import Path

import numpy as np
import pytest

from deploy import fly
from deploy.artifact import load_artifact
from deploy.flight import Flight, FlightConfig, install_interrupt_handlers
from deploy.log import FlightLog, read_events, read_log
from deploy.vehicles.base import VehicleState

ROOT = Path(__file__).resolve().parents[2]
ART = ROOT / "deploy" / "estimator_sitl_handset.json"


class ScriptedVehicle:
    """Climbs 2 cm a tick after take-off, descends 2 cm a tick in LAND; ``hooks[event](self)`` runs at
    ``arm``, ``takeoff`` and every ``tick`` (a hook sends the signals)."""
    kind, control, rate_hz, mass_kg = "scripted", "thrust", 100.0, 0.42

    def __init__(self, **hooks):
        self.hooks, self.t, self.z, self.mode = hooks, 0.0, 0.0, "pilot"
        self.armed = self.climbing = False
        self.land_calls = self.land_ticks = 0

    def state(self):
        return VehicleState(t_s=self.t, heartbeat_age_s=0.0, R_wb=np.eye(3), armed=self.armed,
                            landed=self.z <= 0.0, mode=self.mode, true_pos_m=np.array([0.0, 0.0, self.z]),
                            true_vel_mps=np.zeros(3))

    def _hook(self, name):
        if name in self.hooks:
            self.hooks[name](self)

    def arm(self):
        self.armed = True
        self._hook("arm")

    def takeoff(self):
        self.climbing = True
        self.z = 0.1
        self._hook("takeoff")

    def land(self):
        self.mode, self.land_calls = "land", self.land_calls + 1

    def tick(self, u_z=0.0, a_xy=(0.0, 0.0)):
        self.t = round(self.t + 0.01, 6)
        if self.mode == "land":
            self.z = max(0.0, self.z - 0.02)
            self.land_ticks += 1
        elif self.climbing:
            self.z = min(1.5, self.z + 0.02)
        self._hook("tick")
        return self.state()

    def pilot_sway(self, *a):
        pass

    def set_offboard(self):
        self.mode = "offboard"

    def send_vision(self, *a):
        pass


@pytest.fixture
def restore_signals():
    old = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    yield
    for s, h in old.items():
        signal.signal(s, h)


def _flight(tmp_path, veh):
    return Flight(load_artifact(ART), veh, None, None, FlightLog(tmp_path / "log"), FlightConfig(takeoff_s=60.0))


def _summary(tmp_path):
    return json.loads((tmp_path / "log" / "summary.json").read_text())


def test_sigterm_is_logged_as_sigterm_and_a_second_ctrl_c_cannot_abort_the_landing(tmp_path, restore_signals):
    def tick(v):
        if v.t == 1.0:
            os.kill(os.getpid(), signal.SIGTERM)          # a service manager stops the flight
        if v.land_ticks == 10:
            os.kill(os.getpid(), signal.SIGINT)           # the pilot presses Ctrl-C again while it lands
    veh = ScriptedVehicle(tick=tick)
    install_interrupt_handlers()                         # what fly.py installs
    with _flight(tmp_path, veh) as f:
        f.run()
    s = _summary(tmp_path)
    assert s["ended_by"] == "sigterm" and [e["name"] for e in s["failsafes"]] == ["sigterm"]
    assert s["landed"] and veh.z == 0.0
    names = [e["name"] for e in read_events(tmp_path / "log")]
    assert "interrupt_ignored" in names and "ctrl_c" not in names
    assert read_log(tmp_path / "log")["flight_mode"][-1] == "landed"


def test_second_ctrl_c_while_landing_is_ignored_with_the_default_handler(tmp_path, restore_signals):
    """Python's own SIGINT handler (KeyboardInterrupt), as a library caller of Flight has it."""
    signal.signal(signal.SIGINT, signal.default_int_handler)

    def tick(v):
        if v.t == 1.0:
            raise KeyboardInterrupt
        if v.land_ticks in (5, 20):
            os.kill(os.getpid(), signal.SIGINT)
    veh = ScriptedVehicle(tick=tick)
    with _flight(tmp_path, veh) as f:
        f.run()
    s = _summary(tmp_path)
    assert s["ended_by"] == "ctrl_c" and s["landed"] and veh.z == 0.0
    assert [e["name"] for e in read_events(tmp_path / "log")].count("interrupt_ignored") == 2


@pytest.mark.parametrize("when", ["arm", "takeoff"])
def test_an_interrupt_while_arming_or_taking_off_lands(tmp_path, restore_signals, when):
    signal.signal(signal.SIGINT, signal.default_int_handler)
    veh = ScriptedVehicle(**{when: lambda v: os.kill(os.getpid(), signal.SIGINT)})
    f = _flight(tmp_path, veh)
    with pytest.raises(KeyboardInterrupt):
        with f:
            f.run()
    assert veh.land_calls >= 1 and veh.z == 0.0 and veh.mode == "land"
    s = _summary(tmp_path)
    assert s["ended_by"] == "ctrl_c" and s["landed"] and [e["name"] for e in s["failsafes"]] == ["ctrl_c"]


def test_a_refused_flight_never_replaces_an_existing_log(tmp_path, capsys):
    log = tmp_path / "flight1"
    log.mkdir()
    (log / "flight_log.csv").write_text("t_s,k\n0.0,1.0\n")
    before = {p.name: p.read_bytes() for p in log.iterdir()}
    assert fly.main(["--log", str(log), "--artifact", str(tmp_path / "missing.json")]) == 1
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("error:")]
    assert len(err) == 1 and "holds another flight" in err[0]
    assert {p.name: p.read_bytes() for p in log.iterdir()} == before


def test_every_flight_gets_its_own_dated_folder(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    for _ in range(2):        # the default --log: a refused flight (no artifact) is logged, each in its own folder
        assert fly.main(["--artifact", str(tmp_path / "missing.json")]) == 2
    dirs = sorted((tmp_path / "runs" / "flight").iterdir())
    assert len(dirs) == 2
    for d in dirs:
        s = json.loads((d / "summary.json").read_text())
        assert s["ended_by"] == "refused" and "missing.json" in s["refused"] and s["log_dir"] == str(
            Path("runs/flight") / d.name)
