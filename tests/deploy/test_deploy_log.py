"""Flight log durability: SIGKILL mid-flight leaves a readable log; Ctrl-C lands; the plot command works."""
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from deploy.log import COLUMNS, FlightLog, read_events, read_log

ROOT = Path(__file__).resolve().parents[2]
FLY = ROOT / "deploy" / "fly.py"


def _start(log_dir, seed, sigint_ignored=False):
    args = [str(FLY), "--vehicle", "sim", "--sim-scale", "1", "--seed", str(seed), "--log", str(log_dir)]
    if sigint_ignored:   # as a background job of a non-interactive shell starts it: SIGINT ignored across exec
        args = ["-c", "import os, signal, sys; signal.signal(signal.SIGINT, signal.SIG_IGN); "
                      "os.execv(sys.executable, [sys.executable] + sys.argv[1:])"] + args
    return subprocess.Popen([sys.executable, *args], cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def _wait_for_adapt(log_dir, proc, t_min_s, timeout_s=240):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        assert proc.poll() is None, proc.stderr.read().decode()[-3000:]
        try:
            L = read_log(log_dir)
            if len(L["t_s"]) and (L["flight_mode"] == "adapt").any() and L["t_s"][-1] > t_min_s:
                return L
        except (OSError, ValueError):
            pass
        time.sleep(0.2)
    raise AssertionError("flight did not reach the adaptation")


def test_sigkill_mid_flight_leaves_readable_log(tmp_path):
    log_dir = tmp_path / "killed"
    p = _start(log_dir, 21)
    before = _wait_for_adapt(log_dir, p, 10.0)
    p.send_signal(signal.SIGKILL)
    p.wait(timeout=30)
    L = read_log(log_dir)
    n = len(L["t_s"])
    assert n >= len(before["t_s"]) and n > 900
    assert np.all(np.diff(L["t_s"]) > 0)                          # one complete row per tick, in order
    assert np.isfinite(L["k"][L["flight_mode"] == "adapt"]).all()
    assert not (log_dir / "summary.json").exists()
    assert any(e["name"] == "mode" for e in read_events(log_dir))
    r = subprocess.run([sys.executable, "-m", "deploy.plot_log", str(log_dir)], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert (log_dir / "flight.png").stat().st_size > 10_000


@pytest.mark.parametrize("sigint_ignored", [False, True], ids=["foreground", "background-job"])
def test_ctrl_c_lands(tmp_path, sigint_ignored):
    log_dir = tmp_path / "ctrlc"
    p = _start(log_dir, 22, sigint_ignored)
    _wait_for_adapt(log_dir, p, 9.0)
    p.send_signal(signal.SIGINT)
    rc = p.wait(timeout=120)
    assert rc == 0, p.stderr.read().decode()[-3000:]
    s = json.loads((log_dir / "summary.json").read_text())
    assert [e["name"] for e in s["failsafes"]] == ["ctrl_c"] and s["landed"] and s["ended_by"] == "ctrl_c"
    L = read_log(log_dir)
    assert L["flight_mode"][-1] == "landed" and L["true_z_m"][-1] == 0.0


def test_truncated_last_line_is_dropped(tmp_path):
    with FlightLog(tmp_path) as fl:
        fl.row(t_s=0.0, flight_mode="adapt", k=1.0)
        fl.row(t_s=0.01, flight_mode="adapt", k=2.0)
    p = tmp_path / "flight_log.csv"
    p.write_text(p.read_text() + "0.02,0.1,ad")                # a row cut off mid-write
    L = read_log(tmp_path)
    assert L["k"].tolist() == [1.0, 2.0] and set(L) == set(COLUMNS)
