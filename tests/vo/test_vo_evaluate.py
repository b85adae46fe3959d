"""The evaluation CLI on rendered sequences written to disk (KITTI and TUM), and bad input."""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from vo.camera import PinholeCamera
from vo.evaluate import main
from vo.render import Renderer, corridor_scene, wall_scene
from vo.sequences import driving_trajectory, hover_trajectory
from vo.synthetic import write_sequence

REPO = Path(__file__).resolve().parents[2]
CAM = PinholeCamera.default(320, 240)


@pytest.fixture(scope="module")
def hover_tum(tmp_path_factory):
    d = tmp_path_factory.mktemp("hover_tum")
    traj = hover_trajectory(5.0, 30.0, 0.1, 1.0, seed=4)
    return write_sequence(d, Renderer(CAM, wall_scene(3.0, seed=4), seed=4), traj, "tum", "yaml"), traj


@pytest.fixture(scope="module")
def drive_kitti(tmp_path_factory):
    d = tmp_path_factory.mktemp("drive_kitti")
    traj = driving_trajectory(60, 10.0, 10.0, seed=2)  # 1 m between frames at 10 Hz
    return write_sequence(d, Renderer(CAM, corridor_scene(seed=2), seed=2), traj, "kitti", "kitti"), traj


def _run(paths, fmt, out, *extra):
    return main(["--images", str(paths["images"]), "--calib", str(paths["calib"]), "--gt", str(paths["gt"]),
                 "--gt-format", fmt, "--out", str(out), *extra])


def _check_outputs(out, n_frames):
    m = json.loads((out / "metrics.json").read_text())
    for k in ("frames", "tracked_fraction", "ate_rmse_m", "scale_drift", "fps"):
        assert k in m
    assert m["frames"] == n_frames
    lines = [ln for ln in (out / "trajectory_tum.txt").read_text().splitlines() if not ln.startswith("#")]
    assert len(lines) == m["tracked_frames"] and all(len(ln.split()) == 8 for ln in lines)
    assert (out / "trajectory.png").stat().st_size > 1000
    cfg = json.loads((out / "config.json").read_text())
    assert "vo_config" in cfg and cfg["git_rev"] == (out / "git_rev.txt").read_text().strip()
    assert not list(out.glob(".*.tmp"))
    return m


def test_hover_tum_yaml(hover_tum, tmp_path):
    paths, traj = hover_tum
    assert _run(paths, "tum", tmp_path / "out") == 0
    m = _check_outputs(tmp_path / "out", len(traj))
    assert m["tracked_fraction"] > 0.9
    assert m["ate_rmse_m"] < 0.01 * 3.0


def test_driving_kitti(drive_kitti, tmp_path):
    paths, traj = drive_kitti
    assert _run(paths, "kitti", tmp_path / "out") == 0
    m = _check_outputs(tmp_path / "out", len(traj))
    path_len = np.sum(np.linalg.norm(np.diff(traj.position_m, axis=0), axis=1))
    assert m["tracked_fraction"] > 0.9
    assert m["ate_rmse_m"] < 0.05 * path_len


def test_driving_tum_json(tmp_path):
    traj = driving_trajectory(40, 10.0, 10.0, seed=5)
    paths = write_sequence(tmp_path / "seq", Renderer(CAM, corridor_scene(seed=5), seed=5), traj, "tum", "json")
    assert _run(paths, "tum", tmp_path / "out") == 0
    m = _check_outputs(tmp_path / "out", len(traj))
    assert m["tracked_fraction"] > 0.85


def _err(capsys):
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and "Traceback" not in err[0]
    return err[0]


def test_bad_inputs(hover_tum, tmp_path, capsys):
    paths, _ = hover_tum
    good = dict(paths)
    assert _run(dict(good, images=tmp_path / "nope"), "tum", tmp_path / "o1") == 2
    assert "not found" in _err(capsys)
    bad_cal = tmp_path / "calib.txt"
    bad_cal.write_text("P0: 1 0 0 0 1 0 0 0 1 0 0\n")
    assert _run(dict(good, calib=bad_cal), "tum", tmp_path / "o2") == 2
    assert "11 numbers, expected 12" in _err(capsys)
    short_gt = tmp_path / "gt.txt"
    short_gt.write_text("\n".join(paths["gt"].read_text().splitlines()[:20]) + "\n")
    assert _run(dict(good, gt=short_gt), "tum", tmp_path / "o3") == 2
    assert "poses but the image folder has" in _err(capsys)
    assert _run(good, "kitti", tmp_path / "o4") == 2       # TUM file read as KITTI: wrong column count
    assert "expected 12" in _err(capsys)
    imgs = tmp_path / "imgs"
    imgs.mkdir()
    for f in sorted(paths["images"].iterdir())[:3]:
        (imgs / f.name).write_bytes(f.read_bytes())
    (imgs / "000001.png").write_bytes(b"not a png")
    gt3 = tmp_path / "gt3.txt"
    gt3.write_text("\n".join([ln for ln in paths["gt"].read_text().splitlines() if not ln.startswith("#")][:3]) + "\n")
    assert _run(dict(good, images=imgs, gt=gt3), "tum", tmp_path / "o5") == 2
    assert "unreadable image" in _err(capsys)
    assert not (tmp_path / "o5" / "metrics.json").exists()


def test_cli_subprocess_one_line_error(tmp_path):
    r = subprocess.run([sys.executable, "-m", "vo.evaluate", "--images", str(tmp_path / "missing"), "--calib", "x",
                        "--gt", "y", "--gt-format", "kitti", "--out", str(tmp_path / "o")], cwd=REPO,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert r.stderr.strip().startswith("error: image folder not found") and "Traceback" not in r.stderr
