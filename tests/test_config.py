"""Bad scenario/law input is rejected with a message naming the key and the value."""
import json
import subprocess
import sys
from pathlib import Path

import pytest

from diffscale import config
from diffscale.config import ConfigError, LawConfig, ScenarioConfig, load_law, load_scenarios, scenarios_from_dict

ROOT = Path(__file__).resolve().parents[1]


def _toml(tmp_path, text):
    p = tmp_path / "s.toml"
    p.write_text(text)
    return p


def test_issue_schema_loads(tmp_path):
    p = _toml(tmp_path, """
[scenarios]
control = "thrust"
rate_hz = 100.0
scale = [0.3, 5.0]
delay_steps = [3, 5]
scene_distance_m = [2.0, 6.0]
vo_velocity_noise_mps = 0.02
""")
    sc = load_scenarios(p)
    assert sc == ScenarioConfig()          # the embedded default is exactly the issue's schema
    assert sc.delay_steps == (3, 5) and sc.scale == (0.3, 5.0)


@pytest.mark.parametrize("body, key, value", [
    ("scale_range = [1, 2]", "scale_range", "[1, 2]"),                 # unknown key
    ("rate_hz = 'fast'", "rate_hz", "'fast'"),                          # wrong type
    ("scale = [5.0, 0.3]", "scale", "[5.0, 0.3]"),                      # empty range
    ("delay_steps = [-1, 3]", "delay_steps", "-1"),                     # negative delay
    ("delay_steps = [1.5, 3]", "delay_steps", "1.5"),                   # non-integer delay
    ("control = 'position'", "control", "'position'"),
    ("scene_distance_m = [0.0, 2.0]", "scene_distance_m", "0.0"),
])
def test_bad_scenario_names_key_and_value(tmp_path, body, key, value):
    p = _toml(tmp_path, f"[scenarios]\n{body}\n")
    with pytest.raises(ConfigError) as e:
        load_scenarios(p)
    msg = str(e.value)
    assert key in msg and value in msg, msg


def test_vo_noise_table_validated():
    with pytest.raises(ConfigError, match=r"vo_noise.velocity_sigma_mps.*expected 2 values"):
        scenarios_from_dict({"vo_noise": {"distance_m": [2, 4], "velocity_sigma_mps": [0.1],
                                          "overestimation_mps": [0, 0], "dropout_rate_per_s": [0, 0],
                                          "dropout_duration_s": [0, 0]}})
    with pytest.raises(ConfigError, match="unknown table"):
        scenarios_from_dict({"scenario": {}})


def test_bad_law_json(tmp_path):
    p = tmp_path / "p.json"
    p.write_text(json.dumps({"law": {"d_thr": -1.0}}))
    with pytest.raises(ConfigError, match=r"law.d_thr = -1.0"):
        load_law(p)
    p.write_text(json.dumps({"law": {"dthr": 1.0}}))
    with pytest.raises(ConfigError, match=r"law.dthr = 1.0: unknown key"):
        load_law(p)
    p.write_text("{not json")
    with pytest.raises(ConfigError, match="not valid JSON"):
        load_law(p)
    assert load_law(_write(tmp_path, {"law": {"d_thr": 2.0}})).d_thr == 2.0
    assert LawConfig().d_thr == 1.5


def _write(tmp_path, obj):
    p = tmp_path / "ok.json"
    p.write_text(json.dumps(obj))
    return p


@pytest.mark.parametrize("args, needle", [
    (["--scenarios", "BAD"], "scenarios.delay_steps = -1"),
    (["--params", "BADJSON"], "law.alpha = 'x'"),
    (["--episodes", "0"], "--episodes = 0"),
])
def test_monte_carlo_cli_refuses_bad_input_and_writes_nothing(tmp_path, args, needle):
    bad_toml = _toml(tmp_path, "[scenarios]\ndelay_steps = [-1, 2]\n")
    bad_json = tmp_path / "bad.json"
    bad_json.write_text(json.dumps({"law": {"alpha": "x"}}))
    args = [str(bad_toml) if a == "BAD" else str(bad_json) if a == "BADJSON" else a for a in args]
    out = tmp_path / "out"
    r = subprocess.run([sys.executable, str(ROOT / "sweeps" / "monte_carlo.py"), *args, "--out", str(out)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    assert needle in r.stderr, r.stderr
    assert "Traceback" not in r.stderr
    assert not out.exists()


def test_profile_law_table(tmp_path):
    """A vehicle profile's [law] table is the tuning's base law (validated like any law file); the scenario
    loader accepts the table and leaves it to the tuning."""
    p = tmp_path / "profile.toml"
    p.write_text('[scenarios]\nvo_rate_hz = 30.0\n[vehicle]\nthrust_gain = 1.2\n[law]\nmax_step_ratio = 0.3\n')
    assert config.load_scenarios(p).vehicle_config().thrust_gain == 1.2
    assert config.load_profile_law(p).max_step_ratio == 0.3
    assert config.load_profile_law(None) is None
    p.write_text('[law]\nmax_step_ratio = -1\n')
    with pytest.raises(ConfigError, match="max_step_ratio = -1"):
        config.load_profile_law(p)
    p.write_text('[vehicle]\nthrust_gain = 0\n')
    with pytest.raises(ConfigError, match="thrust_gain = 0"):
        config.load_scenarios(p)


def test_law_step2_is_a_validated_choice_and_defaults_to_the_paper():
    from diffscale.config import ConfigError, LawConfig, law_from_dict
    assert LawConfig().step2 == "decrease"
    assert law_from_dict({"law": {"step2": "fallback"}}).step2 == "fallback"
    with pytest.raises(ConfigError, match=r"law\.step2 = 'bisect'"):
        law_from_dict({"step2": "bisect"})
