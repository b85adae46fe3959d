"""Several processes, one job (diffscale.distributed): flags, and 2 local CPU processes (gloo) against 1.

The 2-process runs start both processes here (``--coordinator 127.0.0.1:PORT --num-processes 2
--process-id 0|1``); each has one CPU device, so the episodes are sharded over a global mesh of 2 devices.
"""
import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from diffscale import distributed, io as dio
from diffscale.config import ConfigError

ROOT = Path(__file__).resolve().parents[1]
# short windows and 6-s episodes: estimates within a few seconds (tests/conftest.py's mc_run does the same)
SCENARIO = "[scenarios]\nduration_s = 6.0\nscale = [0.5, 3.0]\n"
LAW = ("[law]\nwindow_samples = 10\nn_windows = 2\nn_windows_stable = 2\ntimeout_s = 5.5\nmax_step_ratio = 0.3\n"
       "alpha = 10.0\n")
# per-episode outcomes that must be identical; the continuous metrics of valid estimates agree to float32
# rounding: the 2-device SPMD program is compiled differently from the 1-device one (the same last-bit
# differences appear with 2 devices in one process, tests/test_montecarlo.py; 2 processes running the 1-device
# program agree bit for bit). In a failed episode (the loop oscillating until the timeout) the last bit can
# grow: measured 3 % on one such episode's peak amplitude, so those are compared by their outcomes only.
EXACT = ("scale", "delay_steps", "scene_distance_m", "vel_sigma_mps", "over_mean_mps", "drift_per_s", "estimated",
         "crashed", "nan", "n_adapt")
RTOL, ATOL = 1e-5, 1e-6


def assert_same_episodes(one: dict, two: dict) -> None:
    """Per-episode results of 1 and 2 processes (module comment: what is exact, what to rounding)."""
    assert set(one) == set(two)
    valid = one["estimated"].astype(bool) & ~one["crashed"].astype(bool)
    for k in one:
        a, b = np.asarray(one[k], float), np.asarray(two[k], float)
        if k in EXACT:
            assert np.array_equal(a, b, equal_nan=True), k
        else:
            assert np.allclose(a[valid], b[valid], rtol=RTOL, atol=ATOL, equal_nan=True), (k, np.nanmax(np.abs(a - b)))
# summary fields that are not results (times, the job's shape)
NOT_RESULTS = ("episodes_per_s", "episodes_wall_s", "traces_wall_s", "wall_s", "processes", "devices")


def _env():
    env = dict(os.environ, JAX_PLATFORMS="cpu", MPLBACKEND="Agg")
    # these jobs are compile-bound (every process compiles the whole job for a few episodes): XLA's CPU backend at
    # optimization level 0 compiles the gradient checks of test_freebody/test_tune in 125 s instead of 227 s here.
    # Every process of a comparison gets the same flags. Not for the whole suite: level 0 rounds differently from
    # the default in places, and test_freebody asserts that two different programs agree bit for bit.
    if "xla_backend_optimization_level" not in env.get("XLA_FLAGS", ""):
        env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=0").strip()
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT / "src"), str(ROOT), env.get("PYTHONPATH", "")])
    for k in distributed.ENV.values():
        env.pop(k, None)
    return env


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _mc(args, **kw):
    return subprocess.Popen([sys.executable, str(ROOT / "sweeps" / "monte_carlo.py"), *args], env=_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


def _start(args, n: int, cmd=None) -> list:
    """Start the CLI as ``n`` processes of one job (n = 1: a plain run)."""
    cmd = cmd or [sys.executable, str(ROOT / "sweeps" / "monte_carlo.py")]
    if n == 1:
        extra = [[]]
    else:
        port = _free_port()
        extra = [["--coordinator", f"127.0.0.1:{port}", "--num-processes", str(n), "--process-id", str(i)]
                 for i in range(n)]
    return [subprocess.Popen([*cmd, *args, *x], env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                             text=True) for x in extra]


def _finish(procs, timeout: int = 900) -> list:
    """Wait for the processes; returns [(rc, stdout, stderr)] (all killed if one hangs)."""
    out = []
    try:
        for p in procs:
            o, e = p.communicate(timeout=timeout)
            out.append((p.returncode, o, e))
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    return out


def _job(args, n: int, timeout: int = 600):
    return _finish(_start(args, n), timeout)


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    d = tmp_path_factory.mktemp("dist")
    (d / "s.toml").write_text(SCENARIO)
    (d / "l.toml").write_text(LAW)
    return d


def _args(d: Path, out: str):
    return ["--scenarios", str(d / "s.toml"), "--params", str(d / "l.toml"), "--episodes", "16", "--chunk-size", "8",
            "--seed", "3", "--out", str(d / out)]


def test_two_cpu_processes_give_the_one_process_results_and_only_process_0_writes(inputs):
    d = inputs
    # the 1-process reference and the 2-process job side by side (the cores idle while one compiles)
    ref, job = _start(_args(d, "one"), 1), _start(_args(d, "two"), 2)
    (rc1, _, e1), = _finish(ref)
    (rc0, _, e0), (rcw, ow, ew) = _finish(job)
    assert rc1 == 0, e1[-3000:]
    assert rc0 == 0 and rcw == 0, (e0[-3000:], ew[-3000:])
    one, two = dio.read_csv(d / "one" / "episodes.csv"), dio.read_csv(d / "two" / "episodes.csv")
    assert len(two["scale"]) == 16
    assert_same_episodes(one, two)
    assert one["estimated"].astype(bool).sum() >= 8        # a comparison of real estimates, not of failures
    s1, s2 = (json.loads((d / f / "summary.json").read_text()) for f in ("one", "two"))
    assert (s1["processes"], s1["devices"], s2["processes"], s2["devices"]) == (1, 1, 2, 2)
    assert set(s1) == set(s2)
    for k in s1:
        if k in NOT_RESULTS:
            continue
        if isinstance(s1[k], float) and isinstance(s2[k], float):
            assert s2[k] == pytest.approx(s1[k], rel=RTOL, abs=ATOL), k
        else:
            assert s2[k] == s1[k], k
    # process 0 alone reports and writes: progress and the log on its stderr, the other process is silent
    assert "episodes:" in e0 and "report:" in e0
    quiet = lambda text: [ln for ln in text.splitlines() if ln.strip() and not ln.startswith("[Gloo]")]
    assert "episodes:" not in ew and "report:" not in ew and quiet(ow) == []
    manifest = json.loads((d / "two" / "run.json").read_text())
    assert manifest["kind"] == "monte_carlo"
    assert sorted(p.name for p in (d / "two").iterdir()) == sorted(p.name for p in (d / "one").iterdir())
    # a second 2-process run into the folder reuses process 0's chunks (read there, shared) and writes the same
    csv = (d / "two" / "episodes.csv").read_text()
    (rc0, _, e0), (rcw, _, ew) = _job(_args(d, "two"), 2)
    assert rc0 == 0 and rcw == 0, (e0[-3000:], ew[-3000:])
    s3 = json.loads((d / "two" / "summary.json").read_text())
    assert s3["episodes_per_s"] is None          # nothing recomputed
    assert (d / "two" / "episodes.csv").read_text() == csv


def test_a_refusal_on_process_0_ends_every_process_with_one_line(inputs):
    """Process 0 cannot claim --out (a file): both processes exit 2 with the same one-line error."""
    d = inputs
    (d / "afile").write_text("x")
    res = _job(_args(d, "afile"), 2, timeout=300)
    for rc, o, e in res:
        lines = [ln for ln in e.splitlines() if ln.strip() and "Gloo" not in ln and "warp" not in ln]
        assert rc == 2 and lines[-1].startswith("error: --out = "), e[-2000:]


def test_processes_with_other_arguments_are_refused_before_any_work(inputs):
    """Process 1 has another --seed: it would compute shards of another job; every process exits 2, nothing written."""
    d = inputs
    port = _free_port()
    cluster = ["--coordinator", f"127.0.0.1:{port}", "--num-processes", "2"]
    procs = [_mc([*_args(d, "mixed")[:-4], "--seed", str(3 + i), "--out", str(d / "mixed"), *cluster, "--process-id",
                  str(i)]) for i in range(2)]
    for rc, _, e in _finish(procs, 300):
        assert rc == 2 and "error: the run's inputs and code: process 1 differs from process 0" in e, e[-2000:]
    assert not (d / "mixed").exists()


@pytest.mark.parametrize("argv, environ, expect", [
    (dict(num_processes="2"), {}, "--num-processes = 2: several processes also need --coordinator"),
    (dict(coordinator="127.0.0.1:1234", num_processes="2"), {}, "also need --process-id (or $JAX_PROCESS_ID)"),
    (dict(coordinator="127.0.0.1", num_processes="2", process_id="0"), {}, "--coordinator = 127.0.0.1: expected HOST:PORT"),
    (dict(coordinator="h:70000", num_processes="2", process_id="0"), {}, "port 1..65535"),
    (dict(coordinator="h:1", num_processes="2", process_id="2"), {}, "--process-id = 2: expected 0..1"),
    (dict(coordinator="h:1", num_processes="0", process_id="0"), {}, "--num-processes = 0: expected >= 1"),
    (dict(coordinator="h:1", num_processes="two", process_id="0"), {}, "--num-processes = two: expected an integer"),
    ({}, {"JAX_NUM_PROCESSES": "2", "JAX_PROCESS_ID": "1"}, "JAX_NUM_PROCESSES = 2, JAX_PROCESS_ID = 1: several"),
])
def test_bad_or_partial_cluster_is_refused_with_the_value_named(argv, environ, expect):
    import argparse
    ns = argparse.Namespace(**{k: argv.get(k) for k in ("coordinator", "num_processes", "process_id")})
    with pytest.raises(ConfigError, match=None) as e:
        distributed.resolve(ns, environ)
    assert expect in str(e.value)


def test_cluster_from_flags_and_environment():
    import argparse
    none = argparse.Namespace(coordinator=None, num_processes=None, process_id=None)
    assert distributed.resolve(none, {}) is None
    env = {"JAX_COORDINATOR_ADDRESS": "10.0.0.1:1234", "JAX_NUM_PROCESSES": "4", "JAX_PROCESS_ID": "3"}
    assert distributed.resolve(none, env) == distributed.Cluster("10.0.0.1:1234", 4, 3)
    flags = argparse.Namespace(coordinator=None, num_processes=None, process_id="1")    # a flag wins over $VAR
    assert distributed.resolve(flags, env).process_id == 1


def test_cli_refuses_a_partial_cluster_before_any_work(tmp_path):
    (rc, o, e), = _job(["--num-processes", "2", "--out", str(tmp_path / "o")], 1, timeout=120)
    assert rc == 2 and e.strip().splitlines() == [
        "error: --num-processes = 2: several processes also need --coordinator (or $JAX_COORDINATOR_ADDRESS) and "
        "--process-id (or $JAX_PROCESS_ID)"]
    assert not (tmp_path / "o").exists()


# the tuning job through its entry point, with a tiny preset put in its place (tests/test_tune.py's sizes)
TUNE_DRIVER = """
import sys
from diffscale import tune
tune.PRESETS["cpu"] = tune.SMOKE
sys.path.insert(0, sys.argv.pop(1))
import tune_thresholds
sys.exit(tune_thresholds.main(sys.argv[1:]))
"""
TUNE_LAW = "[law]\nwindow_samples = 10\nn_windows = 2\nn_windows_stable = 2\ntimeout_s = 3.0\nalpha = 10.0\n"


TUNE_CMD = [sys.executable, "-c", TUNE_DRIVER, str(ROOT / "sweeps"), "--no-progress", "--jax-cache", ""]


def test_tuning_job_on_two_cpu_processes_matches_one_process(tmp_path):
    (tmp_path / "law.toml").write_text(TUNE_LAW)
    # the nominal distribution: on the envelope's tiny runs the gradient's and the random search's validation
    # objectives tie within the sharded sums' rounding, and which one ships is then a coin toss
    args = lambda out: ["--law", str(tmp_path / "law.toml"), "--scenarios", "nominal", "--seed", "2",
                        "--out", str(tmp_path / out)]
    ref, job = _start(args("one"), 1, TUNE_CMD), _start(args("two"), 2, TUNE_CMD)
    (rc1, o1, e1), = _finish(ref)
    (rc0, o0, e0), (rcw, ow, ew) = _finish(job)
    assert rc1 == 0, e1[-3000:]
    assert rc0 == 0 and rcw == 0, (e0[-3000:], ew[-3000:])
    one, two = (json.loads((tmp_path / f / "summary.json").read_text()) for f in ("one", "two"))
    assert set(one["methods"]) == set(two["methods"]) == {"paper", "random", "cma", "gradient"}
    for m in one["methods"]:
        a, b = one["methods"][m], two["methods"][m]
        for k in ("episodes", "valid_episodes", "failure_rate", "crash_rate"):
            assert a[k] == b[k], (m, k)
        for k in ("median_abs_scale_error", "mean_abs_scale_error", "alpha_fit", "median_t_est_s"):   # valid estimates
            if a[k] is None:                     # NaN (e.g. fewer than 2 valid estimates) is written as null
                assert b[k] is None, (m, k)
            else:
                assert b[k] == pytest.approx(a[k], rel=RTOL, abs=ATOL), (m, k)
        # the objective also averages the failed episodes' peak amplitude (see EXACT's comment)
        assert b["objective"] == pytest.approx(a["objective"], rel=1e-3), m
        assert_same_episodes(*(dio.read_csv(tmp_path / f / f"test_episodes_{m}.csv") for f in ("one", "two")))
        for k, v in a["params"].items():
            assert b["params"][k] == pytest.approx(v, rel=RTOL), (m, k)
    # the gradient runs on every process's own device: its history is the one process's bit for bit
    # (only the validation column comes from the sharded hard-law evaluation)
    h1, h2 = dio.read_csv(tmp_path / "one" / "history.csv"), dio.read_csv(tmp_path / "two" / "history.csv")
    for k in h1:
        if k in ("wall_s", "val_hard"):
            continue
        assert np.array_equal(h1[k], h2[k], equal_nan=True), k
    assert np.allclose(h1["val_hard"], h2["val_hard"], rtol=1e-3, equal_nan=True)   # an objective: see above
    t1, t2 = (json.loads((tmp_path / f / "tuned_params.json").read_text()) for f in ("one", "two"))
    assert t2["method"] == t1["method"]
    for k, v in t1["law"].items():
        assert t2["law"][k] == (v if isinstance(v, str) else pytest.approx(v, rel=RTOL)), k
    assert "tuned (" in o0 and "tuned (" not in ow           # process 0 reports, the other process is silent
    assert sorted(p.name for p in (tmp_path / "two").iterdir()) == sorted(p.name for p in (tmp_path / "one").iterdir())
