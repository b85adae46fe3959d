"""Artifact freeze/load: round trip, checksum, schema version, types, ranges, mismatch refusals."""
import json
import subprocess
import sys
from pathlib import Path

import pytest

from deploy.artifact import ArtifactError, check_matches, load_artifact, mass_class
from deploy.freeze import freeze, provisional_tuned
from diffscale.params import write_tuned

ROOT = Path(__file__).resolve().parents[2]
DEFAULT = ROOT / "deploy" / "estimator_default.json"


@pytest.fixture()
def frozen(tmp_path):
    tp = write_tuned(tmp_path / "tuned_params.json", provisional_tuned())
    out = tmp_path / "estimator.json"
    freeze(tp, out)
    return out


def _edit(path, fn, *, rehash=True):
    from deploy.artifact import checksum
    obj = json.loads(path.read_text())
    fn(obj)
    if rehash:
        obj["sha256"] = checksum(obj)
    path.write_text(json.dumps(obj))


def test_round_trip_keeps_every_law_parameter_with_units(frozen):
    art = load_artifact(frozen)
    obj = json.loads(frozen.read_text())
    assert set(obj["law"]) == set(obj["units"])
    assert obj["units"]["d_thr"] == "m/s^2" and obj["units"]["decrease_rate_per_s"] == "1/s"
    assert art.control == "thrust" and art.rate_hz == 100.0 and art.vehicle["mass_class"] == "small"
    assert {"git_rev", "config_hash", "frozen_at"} <= set(art.provenance)
    assert art.provenance["provisional"] is True


def test_shipped_default_artifact_is_the_tuning_jobs_output(tmp_path):
    """deploy/estimator_default.json = `python -m deploy.freeze deploy/calibration/envelope_tuned_params.json`
    (the output of `make demo` on the envelope, a delay-aware tuning frozen at its nominal delay)."""
    art = load_artifact(DEFAULT)
    assert not art.provenance.get("provisional")
    am = art.provenance["alpha_model"]
    assert am["mode"] == "delay" and art.law.alpha == pytest.approx(am["alpha_by_delay_steps"][am["delay_steps"]])
    src = ROOT / "deploy" / "calibration" / "envelope_tuned_params.json"
    again = freeze(src, tmp_path / "again.json")
    assert again.law == art.law and again.control == art.control
    # another measured link delay picks another alpha from the same table
    other = freeze(src, tmp_path / "n2.json", delay_steps=2)
    assert other.law.alpha == pytest.approx(am["alpha_by_delay_steps"][2]) and other.law.alpha > art.law.alpha
    with pytest.raises(ArtifactError, match="delay_steps = 999"):
        freeze(src, tmp_path / "bad.json", delay_steps=999)


def test_corrupted_bytes_refused(frozen):
    frozen.write_text(frozen.read_text()[:-40])
    with pytest.raises(ArtifactError, match="not valid JSON"):
        load_artifact(frozen)


def test_edited_value_fails_checksum(frozen):
    _edit(frozen, lambda o: o["law"].__setitem__("alpha", 99.0), rehash=False)
    with pytest.raises(ArtifactError, match="sha256 .* does not match"):
        load_artifact(frozen)


@pytest.mark.parametrize("edit, message", [
    (lambda o: o.__setitem__("schema_version", 2), r"schema_version = 2: this runtime reads version 1"),
    (lambda o: o["law"].__setitem__("alpha", -3.0), r"law.alpha = -3.0: expected > 0"),
    (lambda o: o["law"].__setitem__("window_samples", 2.5), r"law.window_samples = 2.5: expected an integer"),
    (lambda o: o["law"].pop("p_gain"), r"law.p_gain is missing"),
    (lambda o: o["limits"].__setitem__("max_tilt_rad", 2.0), r"limits.max_tilt_rad \[rad\] = 2.0: expected <= 0.8"),
    (lambda o: o.__setitem__("control", "attitude"), r"control = 'attitude'"),
    (lambda o: o["vehicle"].__setitem__("mass_class", "large"), r"vehicle.mass_class = 'large'"),
    (lambda o: o.__setitem__("extra", 1), r"key 'extra' is unknown"),
])
def test_bad_content_refused_naming_the_key(frozen, edit, message):
    _edit(frozen, edit)
    with pytest.raises(ArtifactError, match=message):
        load_artifact(frozen)


def test_mismatch_refused(frozen):
    art = load_artifact(frozen)
    with pytest.raises(ArtifactError, match="control = 'thrust' but the vehicle flies control = 'velocity'"):
        check_matches(art, control="velocity", rate_hz=100.0)
    with pytest.raises(ArtifactError, match="rate_hz = 100.0 but the control loop runs at 50.0 Hz"):
        check_matches(art, control="thrust", rate_hz=50.0)
    with pytest.raises(ArtifactError, match="mass_class = 'small' but this vehicle .* is 'medium'"):
        check_matches(art, control="thrust", rate_hz=100.0, mass_kg=1.5)
    assert mass_class(0.42) == "small"


def test_freeze_cli(tmp_path):
    tp = tmp_path / "tuned_params.json"
    r = subprocess.run([sys.executable, "-m", "deploy.freeze", "--write-provisional", str(tp)], cwd=ROOT,
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    out = tmp_path / "estimator.json"
    r = subprocess.run([sys.executable, "-m", "deploy.freeze", str(tp), "--out", str(out)], cwd=ROOT,
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    load_artifact(out)
    bad = json.loads(tp.read_text())
    bad["law"]["d_thr"] = "high"
    tp.write_text(json.dumps(bad))
    r = subprocess.run([sys.executable, "-m", "deploy.freeze", str(tp), "--out", str(tmp_path / "x.json")], cwd=ROOT,
                       capture_output=True, text=True)
    assert r.returncode == 2 and "law.d_thr = 'high'" in r.stderr
    assert not (tmp_path / "x.json").exists()


@pytest.mark.parametrize("case", ["corrupted", "mismatched_rate", "mismatched_mode"])
def test_fly_refuses_to_arm(tmp_path, frozen, case):
    args = ["--artifact", str(frozen)]
    if case != "corrupted":      # the preflight against a vehicle: the SITL one needs MuJoCo ([sim], not [deploy])
        pytest.importorskip("mujoco")
    if case == "corrupted":
        _edit(frozen, lambda o: o["law"].__setitem__("k0", 3.0), rehash=False)
        expect = "does not match the content"
    elif case == "mismatched_rate":
        args += ["--rate-hz", "50"]
        expect = "rate_hz = 100.0 but the control loop runs at 50.0 Hz"
    else:
        args += ["--vehicle-control", "velocity"]
        expect = "control = 'thrust' but the vehicle flies control = 'velocity'"
    log = tmp_path / "log"
    r = subprocess.run([sys.executable, str(ROOT / "deploy" / "fly.py"), "--vehicle", "sim", *args, "--log", str(log)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stderr[-2000:]
    assert expect in r.stderr
    s = json.loads((log / "summary.json").read_text())
    assert expect in s["refused"]
    events = [json.loads(x)["name"] for x in (log / "events.jsonl").read_text().splitlines()]
    assert "refused_to_arm" in events and "mode" not in events     # never armed, never took off


def test_k_up_weight_round_trips_and_older_artifacts_keep_the_midpoint(tmp_path):
    import dataclasses
    from deploy.artifact import write_artifact
    old = load_artifact(ROOT / "deploy" / "estimator_sitl_handset.json")     # frozen before k_up_weight existed
    assert "k_up_weight" not in json.loads((ROOT / "deploy" / "estimator_sitl_handset.json").read_text())["law"]
    assert old.law.k_up_weight == 0.5 and old.to_json_obj()["sha256"] == old.sha256
    new = dataclasses.replace(old, law=dataclasses.replace(old.law, k_up_weight=0.0), sha256="", path=None)
    p = tmp_path / "a.json"
    write_artifact(dataclasses.replace(new, sha256=new.to_json_obj()["sha256"]), p)
    back = load_artifact(p)
    assert back.law.k_up_weight == 0.0 and json.loads(p.read_text())["units"]["k_up_weight"] == "1"
    from deploy.runtime import law_static
    assert law_static(back).k_up_weight == 0.0 and law_static(old).k_up_weight == 0.5


def test_step2_fallback_round_trips_and_older_artifacts_keep_the_decrease(tmp_path):
    """``step2`` is a name: a fallback law freezes and flies with the fall back; every artifact frozen before the key
    existed (the shipped ones) keeps the paper's slow decrease and its checksum; an unknown name is refused."""
    from deploy.runtime import law_static
    from diffscale import law as L
    for f in ("estimator_sitl_handset.json", "estimator_sitl.json", "estimator_default.json"):
        old = load_artifact(ROOT / "deploy" / f)
        assert "step2" not in json.loads((ROOT / "deploy" / f).read_text())["law"]
        assert old.law.step2 == "decrease" and law_static(old).step2 == L.DECREASE
        assert old.to_json_obj()["sha256"] == old.sha256, f
    _law_choice_round_trips(tmp_path, old, "step2", "fallback", L.FALLBACK, "bisect")


def test_rms_detector_round_trips_and_a_bad_name_is_refused(tmp_path):
    """``detector`` is a name, not a number: an RMS (covariance) law freezes and flies with its detector; an artifact
    without the key (frozen before it existed) keeps the paper's mean |u|; an unknown name is refused."""
    from deploy.runtime import law_static
    from diffscale import law as L
    old = load_artifact(ROOT / "deploy" / "estimator_sitl_handset.json")
    assert "detector" not in json.loads((ROOT / "deploy" / "estimator_sitl_handset.json").read_text())["law"]
    assert old.law.detector == "mean_abs" and law_static(old).detector == L.MEAN_ABS
    _law_choice_round_trips(tmp_path, old, "detector", "rms", L.RMS, "power")
    _law_choice_round_trips(tmp_path, old, "detector", "covariance", L.COVARIANCE, "power")


def _law_choice_round_trips(tmp_path, old, key: str, value: str, static_value: int, bad: str):
    """Artifact ``old`` with law choice ``key`` = ``value`` freezes, loads back with it (LawStatic ``static_value``,
    unit "-"), and the same file with ``key`` = ``bad`` is refused naming the key."""
    import dataclasses
    from deploy.artifact import write_artifact
    from deploy.runtime import law_static
    new = dataclasses.replace(old, law=dataclasses.replace(old.law, **{key: value}), sha256="", path=None)
    p = tmp_path / "a.json"
    write_artifact(dataclasses.replace(new, sha256=new.to_json_obj()["sha256"]), p)
    back = load_artifact(p)
    assert getattr(back.law, key) == value and getattr(law_static(back), key) == static_value
    assert json.loads(p.read_text())["units"][key] == "-"
    _edit(p, lambda o: o["law"].__setitem__(key, bad))
    with pytest.raises(ArtifactError, match=key):
        load_artifact(p)


def test_quad_alpha_noise_term_freezes_and_older_artifacts_keep_one_quad(tmp_path):
    """``noise_bias_quad_alpha_gain`` (β₂α): a law calibrated with it freezes with its unit and the flight law's params
    carry it; every artifact frozen before the key existed keeps β₂α = 0 and its checksum."""
    from diffscale import law as L
    src = ROOT / "docs" / "detector" / "envelope_sliding_recal_tail_quad_alpha_tuned_params.json"
    want = json.loads(src.read_text())["law"]["noise_bias_quad_alpha_gain"]
    assert want != 0.0
    art = freeze(src, tmp_path / "e.json")
    obj = json.loads((tmp_path / "e.json").read_text())
    assert obj["law"]["noise_bias_quad_alpha_gain"] == pytest.approx(want) and obj["units"]["noise_bias_quad_alpha_gain"] == "1"
    assert load_artifact(tmp_path / "e.json").law.noise_bias_quad_alpha_gain == pytest.approx(want)
    assert L.params_from_config(art.law).noise_bias_quad_alpha_gain == pytest.approx(want)
    for f in ("estimator_sitl_handset.json", "estimator_sitl.json", "estimator_sitl_velocity.json"):
        old = load_artifact(ROOT / "deploy" / f)
        law_keys = json.loads((ROOT / "deploy" / f).read_text())["law"]
        assert "noise_bias_quad_alpha_gain" not in law_keys and "noise_ratio_max" not in law_keys
        assert old.law.noise_bias_quad_alpha_gain == 0.0 and old.law.noise_ratio_max == 0.0
        assert old.to_json_obj()["sha256"] == old.sha256, f
    # the shipped envelope law was recalibrated with the term and the ρ clamp: both reach the flight law
    shipped = load_artifact(ROOT / "deploy" / "estimator_default.json")
    lp = L.params_from_config(shipped.law)
    assert lp.noise_bias_quad_alpha_gain != 0.0 and lp.noise_ratio_max > 0.0
    assert json.loads((ROOT / "deploy" / "estimator_default.json").read_text())["units"]["noise_ratio_max"] == "1"
