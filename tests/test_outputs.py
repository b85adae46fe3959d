"""Run folders (diffscale.outputs, issue 19 items 1-3, 8): one writer per folder, results keyed by config
and code, refusals before anything in the folder is touched, nothing deleted silently, umask honoured."""
import importlib.util
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from diffscale import config, io as dio, outputs, tune

ROOT = Path(__file__).resolve().parents[1]


def _script(name):
    spec = importlib.util.spec_from_file_location(f"_cli_{name}", ROOT / "sweeps" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def snapshot(d: Path) -> dict:
    """Every file under ``d`` (the lock file aside) with its bytes."""
    return {p.relative_to(d).as_posix(): p.read_bytes() for p in sorted(d.rglob("*"))
            if p.is_file() and p.name != outputs.LOCK}


def one_error_line(err: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    return lines[0]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """A Monte-Carlo run of a few seconds: short episodes, a law file (no α calibration)."""
    d = tmp_path_factory.mktemp("tiny")
    (d / "sc.toml").write_text("[scenarios]\nduration_s = 2.0\ndelay_steps = [3, 3]\n")
    (d / "law.toml").write_text("[law]\nalpha = 10.0\ntimeout_s = 1.8\nwindow_samples = 10\nn_windows = 2\n")
    return ["--scenarios", str(d / "sc.toml"), "--params", str(d / "law.toml"), "--episodes", "3",
            "--chunk-size", "2"]


# --------------------------------------------------------------------------- item 1: one writer

def test_two_processes_one_folder_one_wins_the_other_refuses(tmp_path, tiny):
    """Two monte_carlo.py processes into one --out: the second is refused naming the first (pid, host);
    the folder holds the first's run only (config, provenance and episodes agree)."""
    out = tmp_path / "mc"
    cmd = [sys.executable, str(ROOT / "sweeps" / "monte_carlo.py"), *tiny, "--out", str(out)]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT / "src"), str(ROOT),
                                                       os.environ.get("PYTHONPATH", "")]))
    a = subprocess.Popen(cmd + ["--seed", "3"], cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True)
    t0 = time.monotonic()
    while time.monotonic() - t0 < 120:            # A holds the folder once its lock names it
        try:
            if json.loads((out / outputs.LOCK).read_text()).get("pid") == a.pid:
                break
        except (OSError, ValueError):
            pass
        assert a.poll() is None, a.communicate()
        time.sleep(0.05)
    b = subprocess.run(cmd + ["--seed", "5"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    a_out, a_err = a.communicate(timeout=300)
    assert a.returncode == 0, a_err[-3000:]
    assert b.returncode == 2, b.stderr[-3000:]
    line = one_error_line(b.stderr)
    assert f"in use by pid {a.pid}" in line and str(out) in line
    cfg = json.loads((out / "config.json").read_text())
    prov = json.loads((out / "provenance.json").read_text())
    assert cfg["seed"] == 3 and prov["config_hash"] == dio.config_hash(cfg)
    assert len((out / "episodes.csv").read_text().splitlines()) == 1 + 3
    assert json.loads((out / "summary.json").read_text())["episodes"] == 3


def test_a_held_folder_refuses_tune_and_monte_carlo_before_writing(tmp_path, capsys):
    out = tmp_path / "held"
    with outputs.claim(out, "tune", {"some": "run"}):
        before = snapshot(out)
        for mod, args in ((_script("tune_thresholds"), ["--jax-cache", ""]), (_script("monte_carlo"), [])):
            assert mod.main([*args, "--out", str(out)]) == 2
            line = one_error_line(capsys.readouterr().err)
            assert f"pid {os.getpid()}" in line and "one run per folder" in line
            assert snapshot(out) == before
    # released: the lock file names its last owner but holds nobody
    with outputs.claim(out, "tune", {"some": "run"}, resume=True) as rf:
        assert rf.resumed


# --------------------------------------------------------------------------- item 2: code-aware reuse

def test_source_hash_sees_a_one_character_change(tmp_path):
    pkg = tmp_path / "diffscale"
    shutil.copytree(outputs.SOURCE_ROOT, pkg, ignore=shutil.ignore_patterns("__pycache__"))
    h0 = outputs.sources_sha256(pkg)
    assert h0 == outputs.sources_sha256(outputs.SOURCE_ROOT)
    p = pkg / "rollout.py"
    p.write_text(p.read_text().replace("0", "1", 1))
    h1 = outputs.sources_sha256(pkg)
    assert h1 != h0
    fp = outputs.code_fingerprint()
    assert outputs.code_key(fp) != outputs.code_key(dict(fp, sources_sha256=h1))
    assert outputs.code_key(fp) == outputs.code_key(dict(fp, git_rev="another-commit"))   # recorded, not keyed


def test_code_change_is_refused_then_reused_or_recomputed_when_asked(tmp_path, tiny, capsys, monkeypatch):
    """Results computed by other code (a different hash of one source file) are not reused silently."""
    mc = _script("monte_carlo")
    out = tmp_path / "mc"
    assert mc.main([*tiny, "--out", str(out)]) == 0
    first = snapshot(out)
    prov0 = json.loads((out / "provenance.json").read_text())
    assert prov0["code"]["sources_sha256"] == outputs.sources_sha256()
    # the code changes: one source file of the installed package differs
    pkg = tmp_path / "pkg"
    shutil.copytree(outputs.SOURCE_ROOT, pkg, ignore=shutil.ignore_patterns("__pycache__"))
    (pkg / "rollout.py").write_text((pkg / "rollout.py").read_text() + "\nCHANGED = 1\n")
    monkeypatch.setattr(outputs, "SOURCE_ROOT", pkg)
    capsys.readouterr()
    assert mc.main([*tiny, "--out", str(out)]) == 2
    line = one_error_line(capsys.readouterr().err)
    assert "other code" in line and "sources_sha256" in line and "--allow-code-change" in line
    assert snapshot(out) == first                                          # refused before touching anything
    # asked to reuse: the old chunks, and the provenance says both codes contributed
    assert mc.main([*tiny, "--out", str(out), "--allow-code-change"]) == 0
    assert json.loads((out / "summary.json").read_text())["episodes_per_s"] is None      # all chunks reused
    hist = json.loads((out / "provenance.json").read_text())["code_history"]
    assert [h["sources_sha256"] for h in hist] == [prov0["code"]["sources_sha256"], outputs.sources_sha256(pkg)]
    # asked to recompute: the old run is moved aside, not deleted
    assert mc.main([*tiny, "--out", str(out), "--overwrite"]) == 0
    assert json.loads((out / "summary.json").read_text())["episodes_per_s"] is not None  # recomputed
    prov = json.loads((out / "provenance.json").read_text())
    assert prov["code"]["sources_sha256"] == outputs.sources_sha256(pkg) and len(prov["code_history"]) == 1
    (aside,) = tmp_path.glob("mc.old-*")
    assert (aside / "episodes.csv").read_bytes() == first["episodes.csv"]


# --------------------------------------------------------------------------- item 3: refusals touch nothing

def _tune_cfg(seed: int) -> dict:
    """The inputs tune_thresholds.py resolves for its defaults and ``--seed``."""
    import dataclasses
    tc = dataclasses.replace(tune.PRESETS["cpu"], seed=seed)
    env = _script("tune_thresholds").ENVELOPE          # the default distribution and its [law]
    return {"scenarios": config.load_scenarios(env).to_dict(), "law_base": config.to_dict(config.load_profile_law(env)),
            "tune": tc.to_dict()}


@pytest.fixture
def tune_folder(tmp_path):
    """A folder holding an interrupted tuning run (seed 3): its config, provenance and a checkpoint."""
    out = tmp_path / "tune"
    cfg = _tune_cfg(3)
    with outputs.claim(out, "tune", cfg) as rf:
        dio.write_resolved_config(out, cfg, ["tune_thresholds.py", "--seed", "3"], run=rf)
        dio.write_bytes_atomic(out / "state" / "gradient_ckpt.pkl", b"checkpoint of iteration 12")
    return out


def test_refused_resume_with_other_arguments_touches_nothing(tune_folder, capsys):
    before = snapshot(tune_folder)
    assert _script("tune_thresholds").main(["--jax-cache", "", "--out", str(tune_folder), "--resume",
                                            "--seed", "5"]) == 2
    line = one_error_line(capsys.readouterr().err)
    assert "config_hash" in line and str(tune_folder) in line
    assert snapshot(tune_folder) == before         # config.json and provenance.json are still seed 3's


def test_fresh_start_in_a_used_folder_keeps_its_checkpoints(tune_folder, capsys):
    before = snapshot(tune_folder)
    assert _script("tune_thresholds").main(["--jax-cache", "", "--out", str(tune_folder), "--seed", "3"]) == 2
    line = one_error_line(capsys.readouterr().err)
    assert "--resume continues it" in line and "--overwrite" in line
    assert snapshot(tune_folder) == before and (tune_folder / "state" / "gradient_ckpt.pkl").exists()


def test_resume_after_a_code_change_is_refused(tune_folder, capsys, monkeypatch):
    before = snapshot(tune_folder)
    monkeypatch.setattr(outputs, "sources_sha256", lambda root=None: "0" * 64)
    assert _script("tune_thresholds").main(["--jax-cache", "", "--out", str(tune_folder), "--resume",
                                            "--seed", "3"]) == 2
    assert "sources_sha256" in one_error_line(capsys.readouterr().err)
    assert snapshot(tune_folder) == before


def test_overwrite_moves_an_unknown_folder_aside(tmp_path):
    out = tmp_path / "old"
    out.mkdir()
    (out / "notes.txt").write_text("someone's results")
    with pytest.raises(outputs.OutputError, match="no known run"):
        outputs.claim(out, "monte_carlo", {"a": 1})
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]     # not even a lock file left behind
    with outputs.claim(out, "monte_carlo", {"a": 1}, overwrite=True) as rf:
        assert (rf.moved_aside / "notes.txt").read_text() == "someone's results"
        assert sorted(p.name for p in out.iterdir()) == [outputs.LOCK, outputs.MANIFEST]


@pytest.mark.parametrize("make, why", [(lambda p: p.write_text("x"), "is not a folder"),
                                       (lambda p: (p.parent / "f").write_text("x"), "is a file")])
def test_an_out_that_cannot_be_a_folder_is_refused(tmp_path, make, why):
    p = tmp_path / "out"
    make(p)
    target = p if why == "is not a folder" else tmp_path / "f" / "out"
    with pytest.raises(outputs.OutputError, match=why):
        outputs.check_writable(target)


# --------------------------------------------------------------------------- item 8: umask

@pytest.mark.parametrize("umask, mode", [(0o022, 0o644), (0o002, 0o664), (0o077, 0o600)])
def test_atomic_writes_honour_the_umask(tmp_path, umask, mode):
    old = os.umask(umask)
    try:
        dio.write_json_atomic(tmp_path / "a.json", {"x": 1})
    finally:
        os.umask(old)
    assert (tmp_path / "a.json").stat().st_mode & 0o777 == mode
