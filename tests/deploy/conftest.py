"""Shared SITL flights for the deploy tests: every flight is a real `deploy/fly.py` subprocess with the
real VO in the loop. They are started together once per session (at most ``MAX_PARALLEL`` at a
time on the 2-core CI box) and each test waits for the ones it needs."""
from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

# MAVLink 2 (ODOMETRY, TIMESYNC's extensions) before any test module imports pymavlink, as deploy/vehicles/mavlink.py does
os.environ.setdefault("MAVLINK20", "1")

ROOT = Path(__file__).resolve().parents[2]
FLY = ROOT / "deploy" / "fly.py"
SITL_ARTIFACT = ROOT / "deploy" / "estimator_sitl_handset.json"       # the hand-set law, for the plumbing flights
PIPELINE_ARTIFACT = ROOT / "deploy" / "estimator_sitl.json"            # identify -> tune -> freeze (make sitl-artifact)
MAX_PARALLEL = int(os.environ.get("DEPLOY_TEST_PARALLEL", "3"))
# what the hand-set SITL artifact was made for: one camera frame per 100 Hz tick, no latency, no realism
# effects (the SITL defaults are a 30 fps / 50 ms camera with realism on: the pipeline artifact's camera)
ARTIFACT_CAMERA = ["--sim-camera-fps", "100", "--sim-camera-latency-ms", "0", "--sim-realism", "off"]


# later flags win (argparse): the pipeline flights replace the artifact and the camera
PIPELINE = ["--artifact", str(PIPELINE_ARTIFACT), "--sim-camera-fps", "30", "--sim-camera-latency-ms", "50",
            "--sim-realism", "on"]


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# the loopback PX4's offboard-loss timeout of the flights (COM_OF_LOSS_T; PX4's default is 1 s)
PX4_LOSS = ["--param", "COM_OF_LOSS_T=0.5"]
# name -> (fly.py arguments, loopback autopilot arguments or None). The estimate flights use seeds,
# scales and walls that are NOT in the α calibration set (deploy/calibration/sitl_alpha_calibration.json:
# λ 0.7/1.4/3.0, walls 2/4/6 m, seeds 101/102); they were picked before they were first flown.
FLIGHTS = {
    "sitl_lam0.5_d2.5": (["--vehicle", "sim", "--sim-scale", "0.5", "--sim-scene-distance-m", "2.5", "--seed", "21"], None),
    "sitl_lam1.1_d4.5": (["--vehicle", "sim", "--sim-scale", "1.1", "--sim-scene-distance-m", "4.5", "--seed", "23"], None),
    "sitl_lam2_d5.5": (["--vehicle", "sim", "--sim-scale", "2", "--sim-scene-distance-m", "5.5", "--seed", "22"], None),
    "mav_lam2_d5.5": (["--vehicle", "mavlink", "--lockstep", "--camera", "sim", "--sim-scale", "2",
                       "--sim-scene-distance-m", "5.5", "--seed", "22", "--send-vision", "--set-params",
                       # after the RTF hover, two waypoints move the vehicle, so the autopilot's check of the
                       # ODOMETRY displacements against its own truth measures the λ̂ scaling
                       "--waypoints", "0.5,0,0;0.5,0,0.3"], PX4_LOSS),
    # the pipeline artifact on the default SITL (30 fps, 50 ms, realism on); seeds, scales and walls not used by
    # the identification (λ 1 at 2/4/6 m) nor the evaluation table (README); picked before they were first flown
    "pipe_lam0.9_d3": (["--vehicle", "sim", "--sim-scale", "0.9", "--sim-scene-distance-m", "3.0", "--seed", "31",
                        *PIPELINE], None),
    "pipe_lam2.6_d4": (["--vehicle", "sim", "--sim-scale", "2.6", "--sim-scene-distance-m", "4.0", "--seed", "32",
                        *PIPELINE], None),
    "pipe_lam1.4_d6.5": (["--vehicle", "sim", "--sim-scale", "1.4", "--sim-scene-distance-m", "6.5", "--seed", "33",
                          *PIPELINE], None),
    "vo_lost": (["--vehicle", "sim", "--sim-scale", "1", "--sim-scene-distance-m", "4", "--seed", "13",
                 "--sim-vo-blackout", "14,100"], None),
    "link_lost": (["--vehicle", "mavlink", "--lockstep", "--camera", "sim", "--sim-scale", "1",
                   "--sim-scene-distance-m", "4", "--seed", "14", "--set-params"], PX4_LOSS + ["--drop-link-after-s", "14"]),
    # issue 15: the ArduPilot personality (parameters set by --set-params), a camera component's heartbeat all
    # flight long, and the pilot switching to ALT_HOLD mid-adaptation (the law starts at ~8 s, estimates after ~20 s)
    "pilot_takeover": (["--vehicle", "mavlink", "--lockstep", "--camera", "sim", "--sim-scale", "1",
                        "--sim-scene-distance-m", "4", "--seed", "14", "--autopilot", "ardupilot", "--set-params"],
                       ["--personality", "ardupilot", "--param", "MOT_THST_HOVER=0.5", "--foreign-heartbeat",
                        "--pilot-takeover-at-s", "13"]),
    # issue 18: the inertial estimator (VO vs accelerometer, the study's scale KF, its own vertical excitation) on
    # the default SITL (30 fps, 50 ms, realism on), and through the loopback autopilot's HIGHRES_IMU stream;
    # scales, walls and seeds not flown by the inertial evaluation table (λ 0.5/1.3/2.7, walls 2/4/6, seed 901)
    "inertial_lam1.6_d3": (["--vehicle", "sim", "--sim-scale", "1.6", "--sim-scene-distance-m", "3.0", "--seed", "41",
                            *PIPELINE, "--estimator", "inertial"], None),
    "mav_inertial_lam0.8_d5": (["--vehicle", "mavlink", "--lockstep", "--camera", "sim", "--sim-scale", "0.8",
                                "--sim-scene-distance-m", "5.0", "--seed", "42", "--set-params", "--estimator",
                                "inertial"], PX4_LOSS),
    # the inertial estimator with a 0.01 m/s² excitation and a 10 s timeout: "not enough excitation", hold, land
    "inertial_not_excited": (["--vehicle", "sim", "--sim-scale", "1.2", "--sim-scene-distance-m", "4.0", "--seed", "43",
                              *PIPELINE, "--estimator", "inertial", "--inertial-accel-mps2", "0.01",
                              "--inertial-timeout-s", "10", "--send-vision"], None),
    # refused at preflight: ArduPilot without GUID_OPTIONS bit 3 (and no --set-params)
    "ardupilot_no_thrust_option": (["--vehicle", "mavlink", "--lockstep", "--camera", "sim", "--seed", "15",
                                    "--autopilot", "ardupilot"],
                                   ["--personality", "ardupilot", "--param", "MOT_THST_HOVER=0.5",
                                    "--param", "GUID_TIMEOUT=0.5"]),
}
# only these flights (comma-separated names; default all): a targeted test run need not fly the rest
SELECTED = [n for n in os.environ.get("DEPLOY_TEST_FLIGHTS", "").split(",") if n] or list(FLIGHTS)


class FlightRunner:
    def __init__(self, base: Path):
        self.base = base
        self.done: dict[str, threading.Event] = {k: threading.Event() for k in FLIGHTS}
        self.results: dict[str, dict] = {}
        self.sem = threading.Semaphore(MAX_PARALLEL)
        self.threads = [threading.Thread(target=self._run, args=(k,), daemon=True) for k in SELECTED]
        for t in self.threads:
            t.start()

    def _run(self, name: str) -> None:
        args, ap_args = FLIGHTS[name]
        out = self.base / name
        res = {"log": out}
        with self.sem:
            t0 = time.monotonic()
            ap = None
            try:
                cmd = [sys.executable, str(FLY), "--artifact", str(SITL_ARTIFACT), "--rtf-hover-s", "6",
                       "--log", str(out), *ARTIFACT_CAMERA, *args]
                if ap_args is not None:
                    port = free_udp_port()
                    state = self.base / f"{name}_autopilot.json"
                    ap = subprocess.Popen([sys.executable, "-m", "deploy.vehicles.loopback_autopilot", "--port", str(port),
                                           "--state-out", str(state), "--seed", args[args.index("--seed") + 1],
                                           "--max-wall-s", "400", "--lockstep", *ap_args], cwd=ROOT,
                                          stdout=subprocess.DEVNULL, stderr=open(self.base / f"{name}_autopilot.err", "w"))
                    cmd += ["--connect", f"udpout:127.0.0.1:{port}"]
                    res["autopilot_state"] = state
                    time.sleep(0.5)
                p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=400)
                res["returncode"] = p.returncode
                res["stderr"] = p.stderr[-6000:]
                if ap is not None:
                    try:
                        ap.wait(timeout=30)
                    except subprocess.TimeoutExpired:
                        ap.kill()
                s = out / "summary.json"
                res["summary"] = json.loads(s.read_text()) if s.exists() else None
                if ap is not None and res["autopilot_state"].exists():
                    res["autopilot"] = json.loads(res["autopilot_state"].read_text())
            except Exception as e:          # reported by the test that needs this flight
                res["error"] = repr(e)
            finally:
                if ap is not None and ap.poll() is None:
                    ap.kill()
                res["wall_s"] = time.monotonic() - t0
                self.results[name] = res
                self.done[name].set()

    def get(self, name: str) -> dict:
        if name not in SELECTED:
            pytest.skip(f"flight {name} not in DEPLOY_TEST_FLIGHTS")
        self.done[name].wait(timeout=900)
        res = self.results[name]
        if "error" in res:
            raise AssertionError(f"flight {name} failed to run: {res['error']}")
        return res


@pytest.fixture(scope="session")
def flights(tmp_path_factory):
    return FlightRunner(tmp_path_factory.mktemp("flights"))
