"""Twin agreement: the SITL's fixed-gain stability boundary equals the study's (realism off).

One SITL probe flight (CPU MuJoCo + rendered wall + the real VO, 30 fps camera, 50 ms latency) at a point
that no tuning used, against the study's MJX probes of the same description. The issue's bound with realism
off is 3 %; the full table (README) measured +0.6..+3.0 %.
"""
import json

import numpy as np
import pytest

from deploy.twin import ProbeController, main


def test_probe_schedule_and_kick():
    p = ProbeController([10.0, 20.0], control="thrust", dt_s=0.01, mass_kg=0.42, u_max=3.9, lam_h=2.0)
    p.reset(np.zeros(3))
    us, ks = [], []
    while not p.finished:
        c = p.step(np.zeros(3), np.zeros(3), True)
        us.append(c.u_z)
        ks.append(c.k)
    assert len(us) == p.n_ticks == 2 * (100 + 1 + 200)
    kicks = np.flatnonzero(np.abs(us) > 0)
    assert kicks.tolist() == [100, 100 + 301]                  # one tick of thrust at the end of each settle
    assert ks[0] == 5.0 and ks[101] == 10.0 and ks[402] == 20.0   # settle at half the lowest gain, then the probe
    assert max(np.abs(us)) <= 3.9


def test_sitl_boundary_matches_study(tmp_path):
    rc = main(["--scales", "1.3", "--distances", "3.1", "--sim-camera-fps", "30", "--sim-camera-latency-ms", "50",
               "--sim-realism", "off", "--jobs", "1", "--seed", "4242", "--out", str(tmp_path)])
    assert rc == 0
    doc = json.loads((tmp_path / "twin.json").read_text())
    r = doc["rows"][0]
    assert abs(r["scale_map"] / 1.3 - 1) < 0.02, r               # the VO delivered the requested map scale
    assert abs(r["rel_diff"]) <= 0.03, r
    assert doc["git_rev"] and doc["study_scenario"]["vo_velocity"] == "filter"


def test_sitl_velocity_boundary_matches_study(tmp_path):
    """Velocity mode, realism off, a near wall (2.6 m): the fitted growth agrees in sign with the envelope of
    the kicked oscillation at every probe that clearly grows or decays (a growth fit blind to the loop's 1.6 Hz
    mode read -10/s while the oscillation grew 10x), and the boundary in units of the VO's vertical scale
    during the probes is the study's within the issue's 3 %. Against λ_map (the whole flight's 3-axis scale)
    it was +6..+8 % at 2.4 m (docs/sitl/velocity_mode.md)."""
    rc = main(["--control", "velocity", "--scales", "2.2", "--distances", "2.6", "--sim-camera-fps", "30",
               "--sim-camera-latency-ms", "50", "--sim-realism", "off", "--artifact",
               "deploy/estimator_sitl_velocity.json", "--jobs", "1", "--seed", "5151", "--out", str(tmp_path)])
    assert rc == 0
    r = json.loads((tmp_path / "twin.json").read_text())["rows"][0]
    for g, e in zip(r["growth"], r["growth_envelope"]):
        if abs(e) > 0.3:
            assert g == "clamped" and e > 0 or g * e > 0, r
    assert abs(r["rel_diff_vertical"]) <= 0.03, r


def test_bad_input_is_refused(tmp_path, capsys):
    assert main(["--scales", "0,1", "--out", str(tmp_path)]) == 2
    assert "--scales" in capsys.readouterr().err
