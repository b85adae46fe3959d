"""evo (PyPI, the dev extra) run on vo.evaluate's output files reproduces metrics.json to 1e-6: ATE, RPE per
frame and per metre, per map, TUM and KITTI formats. evo runs through its own command-line tools, with a
private HOME (evo writes ~/.evo/settings.json on first use) and MPLBACKEND=Agg."""
import itertools
import json
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

from vo.config import VOConfig
from vo.datasets import load_dataset
from vo.evaluate import EVO_COMMANDS, compute_metrics, main, write_outputs
from vo.geometry import rodrigues, rot_to_quat
from vo.runner import VORun

DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data"
_RUNS = itertools.count()


@pytest.fixture(scope="module")
def evo_home(tmp_path_factory):
    return tmp_path_factory.mktemp("evo_home")


def evo(cmd: str, cwd: Path, home: Path) -> dict:
    """Run one evo command line (``evo_ape tum GT EST -as`` ...) in ``cwd``; its stats.json."""
    tool, *args = cmd.split()
    exe = Path(sys.executable).parent / tool
    exe = str(exe) if exe.exists() else shutil.which(tool)
    assert exe, f"{tool} not found: install the dev extra (pip install -e '.[dev]')"
    res = cwd / f"evo_{next(_RUNS)}.zip"     # a new name: evo asks before overwriting
    r = subprocess.run([exe, *args, "--save_results", str(res), "--no_warnings"], cwd=cwd, capture_output=True,
                       text=True, timeout=120, env=dict(os.environ, HOME=str(home), MPLBACKEND="Agg"))
    assert r.returncode == 0, f"{cmd}: {r.stdout[-2000:]} {r.stderr[-2000:]}"
    with zipfile.ZipFile(res) as z:
        return json.loads(z.read("stats.json"))


@pytest.mark.parametrize("name,frames", [("kitti_07", 40), ("tum_fr3_teddy", 60)])
def test_evo_on_outputs_equals_metrics(name, frames, tmp_path, evo_home):
    out = tmp_path / "out"
    assert main(["--dataset", "folder", str(DATA / name), "--out", str(out), "--max-frames", str(frames)]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["evaluated"]["n"] >= 10 and m["evo"] == EVO_COMMANDS
    assert evo(EVO_COMMANDS["ate_rmse_m"], out, evo_home)["rmse"] == pytest.approx(m["ate_rmse_m"], abs=1e-6)
    assert evo(EVO_COMMANDS["ate_rmse_m_kitti"], out, evo_home)["rmse"] == pytest.approx(m["ate_rmse_m"], abs=1e-6)
    rpe = evo(EVO_COMMANDS["rpe_trans_frame"], out, evo_home)
    for k in ("rmse", "mean", "median", "max"):
        assert rpe[k] == pytest.approx(m["rpe_trans_frame"][k], abs=1e-6), k
    if name == "kitti_07":               # 40 KITTI frames = ~20 m; the 60 hand-held frames cover < 1 m
        assert m["rpe_trans_1m"]["n"] >= 5
        rpe_m = evo(EVO_COMMANDS["rpe_trans_1m"], out, evo_home)
        assert rpe_m["rmse"] == pytest.approx(m["rpe_trans_1m"]["rmse"], abs=1e-6)
        assert rpe_m["max"] == pytest.approx(m["rpe_trans_1m"]["max"], abs=1e-6)
    for pm in m["per_map"]:             # each map's own file gives that map's numbers
        if pm["evaluated"]["n"] >= 3:
            cmd = f"evo_ape tum groundtruth_tum.txt {pm['tracked']['file']} -as"
            assert evo(cmd, out, evo_home)["rmse"] == pytest.approx(pm["ate_rmse_m"], abs=1e-6)


def _two_map_run(seq):
    """A VO-like run on real ground truth: map 0 (frames 0-39, scale 0.5), lost 40-44, map 1 (45-99, scale 2),
    each map in its own rotated frame with 1 cm / 0.2 deg noise."""
    rng = np.random.default_rng(0)
    n = len(seq.t_s)
    ok = np.zeros(n, bool)
    pos = np.full((n, 3), np.nan)
    q = np.full((n, 4), np.nan)
    mid = np.full(n, -1)
    for k, (a, b, s) in enumerate([(0, 40, 0.5), (45, n, 2.0)]):
        R_a = rodrigues(rng.normal(0, 1.0, 3))
        c = seq.gt_position_m[a]
        for i in range(a, b):
            ok[i], mid[i] = True, k
            pos[i] = R_a.T @ (seq.gt_position_m[i] - c + rng.normal(0, 0.01, 3)) / s
            q[i] = rot_to_quat(R_a.T @ rodrigues(rng.normal(0, np.radians(0.2), 3)) @ seq.gt_R_wc[i])
    z = np.zeros(n)
    return VORun(seq.t_s.copy(), ok, pos, np.zeros((n, 3)), q, mid, z.astype(int), z + 1e-3, z + 1e-3, [])


def test_per_map_files_and_main_map_only(tmp_path, evo_home):
    """The old single trajectory_tum.txt mixed maps of unrelated scale (evo: metres where metrics.json said cm)."""
    seq = load_dataset(DATA / "kitti_07")
    run = _two_map_run(seq)
    m = compute_metrics(run, seq.gt_position_m, seq.gt_R_wc)
    (tmp_path / "trajectory_map7_tum.txt").write_text("# an earlier run's map\n")
    write_outputs(tmp_path, run, seq, m, VOConfig(), {})
    assert sorted(f.name for f in tmp_path.glob("trajectory_map*")) == ["trajectory_map0_tum.txt", "trajectory_map1_tum.txt"]
    assert m["maps"] == 2 and m["main_map_frames"] == 55
    assert m["evaluated"]["map_id"] == 1 and m["evaluated"]["frame_ranges"] == [[45, 99]]
    assert m["scale_m_per_unit"] == pytest.approx(2.0, rel=0.01) and 0.003 < m["ate_rmse_m"] < 0.03

    def stamps(f):
        return np.loadtxt(tmp_path / f, ndmin=2)[:, 0]
    s0, s1 = stamps("trajectory_map0_tum.txt"), stamps("trajectory_map1_tum.txt")
    assert len(s0) == 40 and len(s1) == 55 and not np.intersect1d(s0, s1).size
    np.testing.assert_array_equal(stamps("trajectory_tum.txt"), s1)
    np.testing.assert_allclose(np.r_[s0, s1], np.round(seq.t_s[run.ok], 6), atol=1e-9)
    assert len(stamps("groundtruth_tum.txt")) == len(seq.t_s)
    ape = evo(EVO_COMMANDS["ate_rmse_m"], tmp_path, evo_home)["rmse"]
    assert ape == pytest.approx(m["ate_rmse_m"], abs=1e-6)
    assert evo("evo_ape tum groundtruth_tum.txt trajectory_map0_tum.txt -as", tmp_path, evo_home)["rmse"] == \
        pytest.approx(m["per_map"][0]["ate_rmse_m"], abs=1e-6)
    mixed = tmp_path / "mixed_tum.txt"
    mixed.write_text((tmp_path / "trajectory_map0_tum.txt").read_text() + (tmp_path / "trajectory_map1_tum.txt").read_text())
    assert evo("evo_ape tum groundtruth_tum.txt mixed_tum.txt -as", tmp_path, evo_home)["rmse"] > 20 * ape
    kitti = np.loadtxt(tmp_path / "trajectory_kitti.txt")
    assert kitti.shape == (55, 12) and np.loadtxt(tmp_path / "groundtruth_kitti.txt").shape == (55, 12)
