"""The tuned-parameters contract (diffscale.params): round trip, the shipped documents, one-line refusals
naming key and value, the α(N) = alpha_factor · α_0(N) table, and freeze carrying the camera block."""
import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from diffscale import params as P
from diffscale.config import ConfigError, LawConfig, ScenarioConfig, VONoiseTable

ROOT = Path(__file__).resolve().parents[1]
CAL = ROOT / "deploy" / "calibration"
FIXED = (30.0, 24.0, 19.5, 16.0, 13.2, 11.0, 9.4, 8.1)       # a non-increasing α_0(N) table (N*s/m)
PROV = {"git_rev": "abc123", "config_hash": "0123456789abcdef", "created": "2026-12-15T00:00:00+00:00"}


def _scenario(**kw) -> ScenarioConfig:
    base = dict(vo_rate_hz=30.0, delay_steps=(3, 5), vehicle_overrides=(("mass_kg", 0.5), ("motor_tau_s", 0.03)),
                vo_noise=VONoiseTable(distance_m=(2.0, 6.0), velocity_sigma_mps=(0.01, 0.03),
                                      overestimation_mps=(0.0, 0.01), dropout_rate_per_s=(0.0, 0.1),
                                      dropout_duration_s=(0.3, 0.3)))
    return ScenarioConfig(**(base | kw))


def _tuned(**kw) -> P.TunedParams:
    """A delay-model document the way diffscale.tune writes it."""
    sc = _scenario()
    am = P.AlphaModel.delay(1.07, FIXED, 4)
    law = LawConfig(d_thr=2.2, p_gain=0.21, alpha=am.alpha_by_delay_steps[4], k0=1.6, decrease_rate_per_s=0.11)
    base = dict(law=law, control="thrust", rate_hz=100.0, vehicle="ardrone", provenance=PROV,
                metrics={"median_abs_scale_error": 0.05, "median_abs_scale_error_ci95": (0.04, 0.06)},
                camera={"rate_hz": 30.0, "latency_s": 0.04}, alpha_model=am, scenario=sc.to_dict(),
                method="gradient", objective="see diffscale.tune", limits={"geofence_radius_m": 2.0},
                hover_thrust_norm=0.45)
    return P.TunedParams(**(base | kw))


def test_round_trip_write_read_is_equal(tmp_path):
    tp = _tuned()
    p = P.write_tuned(tmp_path / "tuned_params.json", tp)
    back = P.read_tuned(p)
    assert back == tp
    assert P.read_tuned(tp.to_json()) == tp                      # a parsed object reads the same
    doc = json.loads(p.read_text())
    assert doc["schema"] == P.SCHEMA and doc["schema_version"] == P.SCHEMA_VERSION
    assert back.scenario_config() == _scenario()                 # the vehicle profile survives
    assert back.vehicle_config().mass_kg == 0.5 and back.vehicle_config().motor_tau_s == 0.03
    assert not list(tmp_path.glob(".*.tmp"))                     # atomic: no temporary file left
    # optional keys that are None stay out of the file
    bare = P.TunedParams(law=LawConfig(), control="thrust", rate_hz=100.0, vehicle="ardrone", provenance=PROV)
    assert set(bare.to_json()) == {"schema", "schema_version", "law", "control", "rate_hz", "vehicle", "metrics",
                                   "provenance"}
    assert P.read_tuned(P.write_tuned(tmp_path / "bare.json", bare)) == bare


@pytest.mark.parametrize("name", ["tuned_params_demo.json", "default_tuned_params.json",
                                  "sitl_base_tuned_params.json", "sitl_tuned_params.json"])
def test_shipped_documents_read(name):
    raw = json.loads((CAL / name).read_text())
    tp = P.read_tuned(CAL / name)
    assert tp.law.alpha == raw["law"]["alpha"] and tp.control == raw["control"] and tp.camera is None
    assert tp.metrics == raw["metrics"] and tp.provenance == raw["provenance"]
    if name == "tuned_params_demo.json":           # before the alpha_factor name: alpha_model.c is the factor
        am = tp.alpha_model
        assert am.mode == "delay" and am.alpha_factor == raw["alpha_model"]["c"]
        assert am.alpha_by_delay_steps == tuple(raw["alpha_model"]["alpha_by_delay_steps"])
        assert am.fixed_gain_alpha_by_delay_steps == ()          # an α_theory-based tuning: no fixed-gain table
        assert P.alpha_for_delay(tp, 4) == tp.law.alpha
        again = P.read_tuned(tp.to_json())
        assert again == tp and "c" not in tp.to_json()["alpha_model"]
    else:
        assert tp.alpha_model is None and P.alpha_for_delay(tp, 7) == tp.law.alpha
    if name == "sitl_tuned_params.json":
        assert tp.hover_thrust_norm == 0.5


def _set(path):
    """An edit that sets the value at a dotted path (keys; ints index lists)."""
    def edit(doc, value):
        *head, last = path
        d = doc
        for k in head:
            d = d[k]
        if value is KeyError:
            del d[last]
        else:
            d[last] = value
    return edit


@pytest.mark.parametrize("path, value, message", [
    (("law", "d_thr"), "high", r"law\.d_thr = 'high': expected a number"),
    (("law", "dthr"), 1.0, r"law\.dthr = 1\.0: unknown key"),
    (("control",), "attitude", r"control = 'attitude': expected 'thrust' or 'velocity'"),
    (("rate_hz",), -1.0, r"rate_hz = -1\.0: expected > 0"),
    (("vehicle",), "cessna", r"vehicle = 'cessna': expected one of"),
    (("extra",), 1, r"extra = 1: unknown key"),
    (("schema_version",), 2, r"schema_version = 2"),
    (("provenance", "git_rev"), KeyError, r"provenance\.git_rev is missing"),
    (("control",), KeyError, r"control is missing"),
    (("camera", "rate_hz"), 0.0, r"camera\.rate_hz = 0\.0: expected > 0"),
    (("camera", "fps"), 30.0, r"camera\.fps = 30\.0: unknown key"),
    (("alpha_model", "mode"), "linear", r"alpha_model\.mode = 'linear'"),
    (("alpha_model", "alpha_factor"), -1.0, r"alpha_model\.alpha_factor = -1\.0: expected > 0"),
    (("alpha_model", "c"), 1.07, r"alpha_model\.c = 1\.07: give alpha_factor only"),
    (("alpha_model", "alpha_by_delay_steps", 2), 99.0,
     r"alpha_model\.alpha_by_delay_steps\[2\] = 99\.0: expected alpha_factor \* fixed_gain_alpha_by_delay_steps\[2\]"),
    (("alpha_model", "fixed_gain_alpha_by_delay_steps", 1), "x",
     r"alpha_model\.fixed_gain_alpha_by_delay_steps\[1\] = 'x': expected a number"),
    (("alpha_model", "nominal_delay_steps"), 8, r"alpha_model\.nominal_delay_steps = 8: the alpha\(N\) table covers 0\.\.7"),
    (("law", "alpha"), 12.0, r"law\.alpha = 12\.0: expected alpha_model\.alpha_by_delay_steps\[nominal_delay_steps = 4\]"),
    (("scenario", "delay_steps"), [5, 3], r"scenario\.delay_steps = \[5, 3\]: empty range"),
    (("scenario", "control"), "velocity", r"scenario\.control = 'velocity': expected control = 'thrust'"),
    (("scenario", "vehicle_overrides", "mass_kg"), -0.5, r"scenario\.vehicle_overrides\[ardrone\]\.mass_kg = -0\.5"),
    (("hover_thrust_norm",), 1.5, r"hover_thrust_norm = 1\.5: expected < 1"),
    (("limits", "geofence_radius_m"), "far", r"limits\.geofence_radius_m = 'far': expected a number"),
])
def test_bad_documents_refused_in_one_line_naming_key_and_value(tmp_path, path, value, message):
    doc = _tuned().to_json()
    _set(path)(doc, value)
    p = tmp_path / "tuned_params.json"
    p.write_text(json.dumps(doc))
    with pytest.raises(ConfigError) as e:
        P.read_tuned(p)
    msg = str(e.value)
    assert msg.startswith(f"{p}: ") and "\n" not in msg, msg
    assert e.match(message)


def test_unreadable_files_refused(tmp_path):
    with pytest.raises(ConfigError, match=r"does not exist"):
        P.read_tuned(tmp_path / "nope.json")
    (tmp_path / "t.json").write_text("{not json")
    with pytest.raises(ConfigError, match=r"t\.json: not valid JSON"):
        P.read_tuned(tmp_path / "t.json")
    (tmp_path / "t.json").write_text("[]")
    with pytest.raises(ConfigError, match=r"t\.json: document = list: expected a JSON object"):
        P.read_tuned(tmp_path / "t.json")


def test_alpha_factor_times_fixed_gain_table_is_alpha_by_delay_steps():
    tp = _tuned()
    am = tp.alpha_model
    np.testing.assert_allclose(am.alpha_by_delay_steps, 1.07 * np.array(FIXED), rtol=1e-12)
    assert am.fixed_gain_alpha_by_delay_steps == FIXED and am.nominal_delay_steps == 4
    assert tp.law.alpha == pytest.approx(1.07 * FIXED[4])
    np.testing.assert_allclose(P.alpha_for_delay(tp, np.array([0, 3, 7])), 1.07 * np.array(FIXED)[[0, 3, 7]])
    lp = P.law_params(tp, [3, 5])
    np.testing.assert_allclose(lp.alpha, 1.07 * np.array(FIXED)[[3, 5]])
    np.testing.assert_allclose(lp.d_thr, [2.2, 2.2])
    assert P.law_at_delay(tp, 2).alpha == pytest.approx(1.07 * FIXED[2]) and P.law_at_delay(tp, 2).d_thr == 2.2
    with pytest.raises(ConfigError, match=r"delay_steps = 8: the alpha\(N\) table .* covers 0\.\.7"):
        P.alpha_for_delay(tp, 8)
    with pytest.raises(ConfigError, match=r"delay_steps = -1: expected whole control ticks"):
        P.alpha_for_delay(tp, -1)
    const = _tuned(alpha_model=P.AlphaModel(mode="constant", nominal_delay_steps=4), law=LawConfig(alpha=20.0))
    assert P.alpha_for_delay(const, 40) == 20.0
    with pytest.raises(ConfigError, match=r"alpha_model\.alpha_factor = 1\.0: not used by mode 'constant'"):
        P.AlphaModel(mode="constant", alpha_factor=1.0)


def test_freeze_carries_the_camera_block_and_the_vehicle_profile(tmp_path):
    from deploy.artifact import ArtifactError, load_artifact
    from deploy.freeze import freeze
    p = P.write_tuned(tmp_path / "tuned_params.json", _tuned())
    freeze(p, tmp_path / "estimator.json")
    art = load_artifact(tmp_path / "estimator.json")
    assert art.camera == {"rate_hz": 30.0, "latency_s": 0.04}
    assert art.law.alpha == pytest.approx(1.07 * FIXED[4]) and art.vehicle["mass_kg"] == 0.5
    assert art.vehicle["hover_thrust_norm"] == 0.45 and art.limits["geofence_radius_m"] == 2.0
    am = art.provenance["alpha_model"]
    assert am["alpha_factor"] == pytest.approx(1.07) and am["delay_steps"] == 4 and "c" not in am
    # frozen for a vehicle with another measured delay: α(N) and the camera latency of N ticks
    freeze(p, tmp_path / "n6.json", delay_steps=6)
    art2 = load_artifact(tmp_path / "n6.json")
    assert art2.law.alpha == pytest.approx(1.07 * FIXED[6])
    assert art2.camera == {"rate_hz": 30.0, "latency_s": pytest.approx(0.06)}
    assert art2.provenance["camera_tuned"] == {"rate_hz": 30.0, "latency_s": 0.04}
    with pytest.raises(ArtifactError, match=r"delay_steps = 9: the alpha\(N\) table"):
        freeze(p, tmp_path / "bad.json", delay_steps=9)
    bad = _tuned().to_json()
    bad["law"]["d_thr"] = "high"
    (tmp_path / "bad_doc.json").write_text(json.dumps(bad))
    with pytest.raises(ArtifactError, match=r"bad_doc\.json: law\.d_thr = 'high'"):
        freeze(tmp_path / "bad_doc.json", tmp_path / "x.json")
    assert not (tmp_path / "x.json").exists()


def test_monte_carlo_refuses_a_document_of_another_control_mode(tmp_path):
    from diffscale.montecarlo import resolve_law
    p = P.write_tuned(tmp_path / "tuned_params.json", _tuned())
    law, info = resolve_law(str(p), _scenario(), 0)
    assert law == _tuned().law and info["alpha_by_delay"] == list(_tuned().alpha_model.alpha_by_delay_steps)
    with pytest.raises(ConfigError, match=r"control = 'thrust' but the scenario has control = 'velocity'"):
        resolve_law(str(p), dataclasses.replace(_scenario(), control="velocity"), 0)


def test_params_runs_without_jax():
    """deploy/ imports diffscale.params on the drone (numpy only)."""
    r = subprocess.run([sys.executable, "-c", "import sys, diffscale.params, deploy.freeze, deploy.calibrate_alpha; "
                        "sys.exit('jax' in sys.modules or 'mujoco' in sys.modules)"],
                       cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr


def test_calibrate_alpha_writes_a_document_that_freezes(tmp_path, monkeypatch):
    """deploy.calibrate_alpha (flights stubbed: K_cr = 44 λ) writes the contract with one constant α and the base
    artifact's camera; it freezes again."""
    import deploy.calibrate_alpha as ca
    from deploy.artifact import load_artifact
    from deploy.freeze import freeze
    base = P.write_tuned(tmp_path / "base_tuned.json", _tuned())
    freeze(base, tmp_path / "base.json")

    def fake_flight(artifact, scale, distance, seed, out, extra=(), reuse=False):
        return {"k_cr": 44.0 * scale * (1.0 + 0.01 * distance), "scale_true": scale, "estimated": True,
                "failsafes": []}
    monkeypatch.setattr(ca, "run_flight", fake_flight)
    assert ca.main(["--artifact", str(tmp_path / "base.json"), "--scales", "0.7,1.4", "--distances", "2,4",
                    "--jobs", "1", "--out", str(tmp_path / "cal")]) == 0
    tp = P.read_tuned(tmp_path / "cal" / "tuned_params.json")
    assert tp.alpha_model == P.AlphaModel(mode="constant") and tp.camera == {"rate_hz": 30.0, "latency_s": 0.04}
    assert tp.law.alpha == pytest.approx(44.0 * 1.03) and tp.law.d_thr == 2.2 and tp.hover_thrust_norm == 0.45
    assert tp.metrics["calibration_flights"] == 4 and tp.method == "sitl_alpha_calibration"
    freeze(tmp_path / "cal" / "tuned_params.json", tmp_path / "cal.json")
    assert load_artifact(tmp_path / "cal.json").camera == tp.camera


def test_load_law_reads_tuned_documents_through_the_contract(tmp_path):
    from diffscale.config import load_law
    tp = _tuned()
    p = P.write_tuned(tmp_path / "tuned_params.json", tp)
    assert load_law(p) == tp.law
    bad = tp.to_json()
    bad["alpha_model"]["alpha_factor"] = -1.0
    p.write_text(json.dumps(bad))
    with pytest.raises(ConfigError, match=r"tuned_params\.json: alpha_model\.alpha_factor = -1\.0"):
        load_law(p)
    (tmp_path / "law.json").write_text(json.dumps({"law": {"d_thr": 2.0}}))       # a bare law file still loads
    assert load_law(tmp_path / "law.json") == LawConfig(d_thr=2.0)
