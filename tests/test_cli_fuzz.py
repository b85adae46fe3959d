"""Validation at the door (issue 19 items 6, 7): every CLI fed malformed and boundary input exits non-zero
with exactly one ``error:`` line and writes nothing.

The CLIs run in-process (``main(argv)``) in an empty working folder. Where a CLI would go on to compute
or write (``tune.run``, ``outputs.claim``, ``FlightLog``, ``freeze``), it is stopped by :class:`Accepted`:
an input that gets that far was accepted, which fails the test (a bad input must be refused before).
The generated cases (hypothesis) are built to be invalid for every key they touch."""
import importlib.util
import json
import math
import os
import re
import tempfile
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from diffscale import config, outputs, tune
from deploy import fly, freeze
from deploy import log as deploy_log

ROOT = Path(__file__).resolve().parents[1]
TUNED = ROOT / "deploy" / "calibration" / "sitl_pipeline_tuned_params.json"     # delay model, 15-entry α table
SETTINGS = settings(max_examples=25, deadline=None, derandomize=True,
                    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])


class Accepted(BaseException):
    """The CLI got past its validation (nothing catches a BaseException of this kind)."""


def _script(name):
    spec = importlib.util.spec_from_file_location(f"_fuzz_{name}", ROOT / "sweeps" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


TUNE, MC = _script("tune_thresholds").main, _script("monte_carlo").main
CLIS = {"tune": (TUNE, ["--jax-cache="]), "mc": (MC, []), "fly": (fly.main, []), "freeze": (freeze.main, [])}


@pytest.fixture
def stop_at_work(monkeypatch):
    def accepted(*a, **k):
        raise Accepted
    monkeypatch.setattr(tune, "run", accepted)
    monkeypatch.setattr(outputs, "claim", accepted)
    monkeypatch.setattr(deploy_log, "FlightLog", accepted)
    monkeypatch.setattr(freeze, "write_artifact", accepted)
    monkeypatch.setattr(freeze, "write_tuned", accepted)


def _tree(d: Path) -> dict:
    return {p.relative_to(d).as_posix(): (p.read_bytes() if p.is_file() else None) for p in sorted(d.rglob("*"))}


def refused(cli: str, argv: list, capsys, files: dict | None = None) -> str:
    """Run ``cli`` on ``argv`` (``{NAME}`` = the path of ``files[NAME]``) in an empty folder; assert the
    refusal (non-zero exit, one ``error:`` line, nothing written). Returns the error line."""
    main, base = CLIS[cli]
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        inp, work = tmp / "in", tmp / "work"
        inp.mkdir()
        work.mkdir()
        paths = {}
        for name, content in (files or {}).items():
            p = inp / name
            if content is DIR:
                p.mkdir()
                (p / "old_flight.csv").write_text("t_s\n0.0\n")
            elif isinstance(content, bytes):
                p.write_bytes(content)
            else:
                p.write_text(content)
            paths[Path(name).stem] = str(p)
        names = dict(paths, work=str(work))
        argv = [re.sub(r"\{(\w+)\}", lambda m: names.get(m.group(1), m.group(0)), a) for a in argv]
        before = _tree(tmp)
        cwd = os.getcwd()
        os.chdir(work)
        capsys.readouterr()
        try:
            try:
                rc = main([*base, *argv])
            except SystemExit as e:
                rc = e.code
            except Accepted:
                pytest.fail(f"{cli} {argv}: accepted")
        finally:
            os.chdir(cwd)
        err = capsys.readouterr().err
        lines = [ln for ln in err.splitlines() if ln.strip()]
        assert rc not in (0, None), (cli, argv, err)
        assert len(lines) == 1 and lines[0].startswith("error: "), (cli, argv, err)
        assert "Traceback" not in err
        assert _tree(tmp) == before, (cli, argv, "wrote something")
        return lines[0]


DIR = object()       # a files{} entry: a folder that already holds a flight
BINARY = b"\xff\xfe\x00\x81binary"
FILE = "just a file\n"


def _tuned_with(mutate) -> str:
    d = json.loads(TUNED.read_text())
    mutate(d)
    return json.dumps(d)          # NaN is written as the JSON extension NaN, which json.loads reads back


def _set_alpha(i, v):
    return lambda d: d["alpha_model"]["alpha_by_delay_steps"].__setitem__(i, v)


LATENCY = ("[vo_noise]\ndistance_m = [2.0]\nvelocity_sigma_mps = [0.01]\noverestimation_mps = [0.0]\n"
           "dropout_rate_per_s = [0.0]\ndropout_duration_s = [0.1]\nlatency_s = 100.0\n")

# ----------------------------------------------------------------------------------- the cases of issue 19
CASES = [
    # item 6: numbers that are not finite or in range, caps that must not be bypassed, α tables
    ("mc", ["--params", "{t}"], {"t.json": _tuned_with(_set_alpha(3, float("nan")))}, "alpha_by_delay_steps[3]"),
    ("mc", ["--params", "{t}"], {"t.json": _tuned_with(_set_alpha(3, -1.0))}, "alpha_by_delay_steps[3]"),
    ("mc", ["--params", "{t}", "--scenarios", "{s}"],           # table covers delays 0..14, the scenario 20
     {"t.json": TUNED.read_text(), "s.toml": "[scenarios]\ndelay_steps = [18, 20]\n"}, "reach 20"),
    ("mc", ["--scenarios", "{s}"], {"s.toml": LATENCY}, "vo_noise.latency_s = 100.0"),
    ("tune", ["--scenarios", "{s}"], {"s.toml": LATENCY}, "vo_noise.latency_s = 100.0"),
    ("fly", ["--duration-s", "nan"], None, "--duration-s = nan"),
    ("fly", ["--rate-hz", "0"], None, "--rate-hz = 0"),
    ("fly", ["--vo-rs-velocity-window-s", "2.5"], None, "--vo-rs-velocity-window-s = 2.5"),
    # item 7: files of the wrong type or shape, huge seeds, zero counts, string numbers, bad --out / URL / camera
    ("mc", ["--scenarios", "{s}"], {"s.toml": BINARY}, "s.toml"),
    ("tune", ["--scenarios", "{s}"], {"s.json": "[1, 2]"}, "s.json"),
    ("tune", ["--law", "{l}"], {"l.json": "[1, 2]"}, "l.json"),
    ("mc", ["--params", "{l}"], {"l.toml": BINARY}, "l.toml"),
    ("mc", ["--params", "{l}"], {"l.json": '"a string"'}, "l.json"),
    ("tune", ["--seed", "99999999999999999999"], None, "--seed = 99999999999999999999"),
    ("mc", ["--seed", "99999999999999999999"], None, "--seed = 99999999999999999999"),
    ("mc", ["--calibration-episodes", "0"], None, "--calibration-episodes = 0"),
    ("tune", ["--iterations", "0"], None, "--iterations = 0"),
    ("tune", ["--law", "{l}"], {"l.toml": "[law]\nalpha = '10'\n"}, "law.alpha = '10'"),
    ("freeze", ["{t}", "--out", "{work}/a.json"], {"t.json": _tuned_with(lambda d: d["law"].update(k0="1"))},
     "law.k0 = '1'"),
    ("freeze", ["{t}", "--out", "{work}/a.json", "--limits", "[1]"], {"t.json": TUNED.read_text()}, "--limits"),
    ("freeze", ["--write-provisional", "{work}/p.json", "--metrics", "{m}"], {"m.json": BINARY}, "--metrics"),
    ("freeze", ["--write-provisional", "{work}/p.json", "--rate-hz", "0"], None, "--rate-hz = 0"),
    ("freeze", ["{t}", "--out", "{work}/a.json"], {"t.json": BINARY}, "t.json"),
    ("tune", ["--out", "{f}"], {"f": FILE}, "is not a folder"),
    ("mc", ["--out", "{f}/sub"], {"f": FILE}, "is a file"),
    ("fly", ["--log", "{f}"], {"f": FILE}, "is not a folder"),
    ("fly", ["--log", "{d}"], {"d": DIR}, "holds another flight"),
    ("fly", ["--vehicle", "mavlink", "--connect", "udp:nohost"], None, "--connect = 'udp:nohost'"),
    ("fly", ["--vehicle", "mavlink", "--connect", "/dev/no-such-tty,57600"], None, "no such serial device"),
    ("fly", ["--vehicle", "mavlink", "--connect", "udpout:127.0.0.1:14560", "--camera", "missing.mp4"], None,
     "--camera = 'missing.mp4'"),
    ("fly", ["--vehicle", "mavlink", "--connect", "udpout:127.0.0.1:14560", "--camera", "0", "--calib", "{c}"],
     {"c.json": BINARY}, "c.json"),
]


@pytest.mark.parametrize("cli, argv, files, needle", CASES, ids=[f"{c[0]}-{i}" for i, c in enumerate(CASES)])
def test_issue_cases_are_refused_at_the_door(cli, argv, files, needle, capsys, stop_at_work):
    line = refused(cli, argv, capsys, files)
    assert needle in line, line


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
@pytest.mark.parametrize("cli, flag, why", [("tune", "--out", "not writable"), ("mc", "--out", "not writable"),
                                            ("fly", "--log", "cannot create")])
def test_read_only_output_folder_is_refused(tmp_path, capsys, stop_at_work, cli, flag, why):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        assert why in refused(cli, [flag, str(ro / "out")], capsys)
    finally:
        ro.chmod(0o700)


# ----------------------------------------------------------------------------------- generated cases
def _not_a_number(t: str) -> bool:
    try:
        return not math.isfinite(float(t))
    except ValueError:
        return True


NON_FINITE = st.sampled_from(["nan", "NaN", "inf", "-inf", "1e999", "", " ", "abc", "1,5", "0x10", "--"])
NOT_NUMBERS = NON_FINITE | st.text(max_size=6).filter(_not_a_number)
NEGATIVE = st.floats(max_value=-1e-6, allow_nan=False, allow_infinity=False).map(repr) | \
    st.integers(max_value=-1).map(str)
NOT_COUNTS = NOT_NUMBERS | NEGATIVE | st.just("0") | \
    st.floats(min_value=0.01, max_value=1e6).filter(lambda v: v != int(v)).map(repr)
# flags that take a count (>= 1) or a seed, and non-negative physical quantities, of each CLI
COUNT_FLAGS = [("tune", "--episodes"), ("tune", "--iterations"), ("tune", "--test-episodes"),
               ("tune", "--val-episodes"), ("mc", "--episodes"), ("mc", "--chunk-size"),
               ("mc", "--calibration-episodes")]
SEED_FLAGS = [("tune", "--seed"), ("mc", "--seed"), ("fly", "--seed")]
QUANTITY_FLAGS = [("fly", f) for f in ("--duration-s", "--rate-hz", "--rtf-hover-s", "--waypoint-hold-s",
                                       "--sim-scale", "--sim-scene-distance-m", "--sim-camera-fps",
                                       "--sim-camera-latency-ms", "--sim-gust-mps", "--vehicle-mass-kg",
                                       "--camera-fps", "--camera-latency-ms", "--sim-link-loss-at-s")] + \
    [("freeze", "--rate-hz"), ("freeze", "--hover-thrust-norm"), ("freeze", "--alpha")]


@SETTINGS
@given(case=st.sampled_from(COUNT_FLAGS), value=NOT_COUNTS)
def test_generated_counts_are_refused(case, value, capsys, stop_at_work):
    cli, flag = case
    extra = ["--write-provisional", "{work}/p.json"] if cli == "freeze" else []
    assert flag in refused(cli, [*extra, f"{flag}={value}"], capsys)


@SETTINGS
@given(case=st.sampled_from(SEED_FLAGS),
       value=NOT_COUNTS.filter(lambda v: v != "0") | st.integers(min_value=2 ** 31).map(str))
def test_generated_seeds_are_refused(case, value, capsys, stop_at_work):
    cli, flag = case
    assert flag in refused(cli, [f"{flag}={value}"], capsys)


@SETTINGS
@given(case=st.sampled_from(QUANTITY_FLAGS), value=NOT_NUMBERS | NEGATIVE)
def test_generated_quantities_are_refused(case, value, capsys, stop_at_work):
    cli, flag = case
    extra = ["--write-provisional", "{work}/p.json"] if cli == "freeze" else []
    assert flag in refused(cli, [*extra, f"{flag}={value}"], capsys)


# bad for every key of a table: not a number, not a [low, high] pair
TOML_BAD = st.sampled_from(["nan", "inf", "-inf", "'1.0'", "true", "[1, 2, 3]", "{ a = 1 }", "[]", "'x'"])
SCENARIO_KEYS = [f.name for f in config.dataclasses.fields(config.ScenarioConfig)
                 if f.name not in ("control", "vehicle", "vo_velocity", "vo_noise", "vehicle_overrides")]
LAW_KEYS = [f.name for f in config.dataclasses.fields(config.LawConfig)]
UNKNOWN = st.from_regex(r"[a-z][a-z_]{0,12}", fullmatch=True).filter(
    lambda k: k not in SCENARIO_KEYS + LAW_KEYS + ["control", "vehicle", "vo_velocity", "vo_noise"])


@SETTINGS
@given(data=st.data())
def test_generated_scenario_files_are_refused(data, capsys, stop_at_work):
    kind = data.draw(st.sampled_from(["bad value", "unknown key", "binary", "not a table"]))
    if kind == "bad value":
        key = data.draw(st.sampled_from(SCENARIO_KEYS))
        name, text = "s.toml", f"[scenarios]\n{key} = {data.draw(TOML_BAD)}\n"
    elif kind == "unknown key":
        key = data.draw(UNKNOWN)
        name, text = "s.toml", f"[scenarios]\n{key} = 1.0\n"
    elif kind == "binary":
        name, text = "s.toml", b"\xff" + data.draw(st.binary(max_size=40))
    else:
        name, text = "s.json", json.dumps(data.draw(st.lists(st.integers()) | st.integers() | st.text()))
    cli = data.draw(st.sampled_from(["tune", "mc"]))
    line = refused(cli, ["--scenarios", "{%s}" % name.split(".")[0]], capsys, {name: text})
    assert name in line, line


@SETTINGS
@given(data=st.data())
def test_generated_law_and_tuned_files_are_refused(data, capsys, stop_at_work):
    kind = data.draw(st.sampled_from(["law value", "law key", "alpha table", "tuned law"]))
    if kind == "law value":
        name, text = "l.toml", f"[law]\n{data.draw(st.sampled_from(LAW_KEYS))} = {data.draw(TOML_BAD)}\n"
    elif kind == "law key":
        name, text = "l.toml", f"[law]\n{data.draw(UNKNOWN)} = 1.0\n"
    elif kind == "alpha table":
        i = data.draw(st.integers(0, 14))
        v = data.draw(st.sampled_from([float("nan"), float("inf"), 0.0, "1.0", None, [1.0], True]) |
                      st.floats(max_value=0.0, allow_nan=False, allow_infinity=False))
        name, text = "l.json", _tuned_with(_set_alpha(i, v))
    else:
        key = data.draw(st.sampled_from(LAW_KEYS))
        v = data.draw(st.sampled_from([float("nan"), "2", None, [1], {"a": 1}]))
        name, text = "l.json", _tuned_with(lambda d: d["law"].__setitem__(key, v))
    cli = data.draw(st.sampled_from(["mc", "freeze"] if name.endswith(".json") else ["mc", "tune"]))
    argv = {"mc": ["--params", "{l}"], "tune": ["--law", "{l}"],
            "freeze": ["{l}", "--out", "{work}/a.json"]}[cli]
    line = refused(cli, argv, capsys, {name: text})
    assert name in line, line


def test_a_short_iteration_count_runs_its_schedule():
    """``--iterations 1`` / ``2`` (<= the warmup) crashed in optax after the calibration; now all warmup."""
    import dataclasses
    for n in (1, 2, 3):
        sched = tune.lr_schedule(dataclasses.replace(tune.PRESETS["cpu"], iterations=n))
        lrs = [float(sched(i)) for i in range(n)]
        assert all(math.isfinite(v) and 0 < v <= tune.PRESETS["cpu"].lr * (1 + 1e-6) for v in lrs)   # float32
