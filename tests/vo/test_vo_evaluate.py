"""The evaluation CLI on rendered sequences written to disk (KITTI and TUM), and bad input."""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from vo.camera import PinholeCamera
from vo.config import VOConfig
from vo.datasets import load_dataset
from vo.evaluate import gt_attitudes, main
from vo.geometry import quat_to_rot, rotvec
from vo.render import Renderer, corridor_scene, wall_scene
from vo.sequences import driving_trajectory, hover_trajectory
from vo.synthetic import write_sequence

REPO = Path(__file__).resolve().parents[2]
DATA = REPO.parent / "shared" / "data"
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
    def rows(f):
        return [ln for ln in (out / f).read_text().splitlines() if not ln.startswith("#")]
    lines = rows("trajectory_tum.txt")                       # the main map, the frames the metrics use
    assert len(lines) == m["main_map_frames"] == m["evaluated"]["n"] and all(len(ln.split()) == 8 for ln in lines)
    per_map = sorted(out.glob("trajectory_map*_tum.txt"))
    assert len(per_map) == m["maps"] and sum(len(rows(f.name)) for f in per_map) == m["tracked_frames"]
    assert len(rows("groundtruth_tum.txt")) == n_frames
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


def _rotation_errors_deg(out):
    """Angle between each estimated orientation and the ground truth at the same stamp (no alignment)."""
    est = np.loadtxt(out / "trajectory_tum.txt", ndmin=2)
    gt = {round(r[0], 6): r for r in np.loadtxt(out / "groundtruth_tum.txt", ndmin=2)}
    errs = []
    for r in est:
        g = gt[round(r[0], 6)]
        R_e, R_g = quat_to_rot(np.r_[r[7], r[4:7]]), quat_to_rot(np.r_[g[7], g[4:7]])
        errs.append(np.degrees(np.linalg.norm(rotvec(R_e.T @ R_g))))
    return np.array(errs)


def test_attitude_from_gt_puts_the_output_in_the_world_frame(tmp_path):
    """With the autopilot's attitude (here ground truth through R_wb = R_wc R_body_cam^T) the VO reports
    orientations in the ground-truth world frame; without it, in its first camera's frame."""
    base = ["--dataset", "folder", str(DATA / "euroc_mh01"), "--max-frames", "30"]
    assert main(base + ["--out", str(tmp_path / "plain")]) == 0
    assert main(base + ["--out", str(tmp_path / "att"), "--attitude-from-gt"]) == 0
    m = json.loads((tmp_path / "att" / "metrics.json").read_text())
    assert m["attitude_from_gt"] == dict(enabled=True, noise_deg=0.0, noise_tau_s=0.0, seed=0) and m["evaluated"]["n"] >= 20
    assert np.median(_rotation_errors_deg(tmp_path / "att")) < 2.0
    assert np.median(_rotation_errors_deg(tmp_path / "plain")) > 30.0    # EuRoC cam0 is far from level


def test_attitude_noise_is_seeded_with_the_stated_rms():
    seq = load_dataset(DATA / "tum_fr3_teddy")
    R_bc = np.asarray(VOConfig().R_body_cam, float)
    clean = gt_attitudes(seq, R_bc)
    np.testing.assert_allclose(clean[0], seq.gt_R_wc[0] @ R_bc.T)
    noisy = [gt_attitudes(seq, R_bc, 1.0, seed) for seed in range(25)]
    ang = np.degrees([np.linalg.norm(rotvec(n[i] @ clean[i].T)) for n in noisy for i in range(len(clean))])
    assert np.sqrt(np.mean(ang ** 2)) == pytest.approx(1.0, rel=0.05)      # 3000 draws
    np.testing.assert_array_equal(gt_attitudes(seq, R_bc, 1.0, 3)[5], noisy[3][5])
    assert not np.allclose(noisy[3][5], noisy[4][5])
    # correlated (autopilot-like) error: the same RMS angle, but it drifts instead of jumping every frame
    slow = [gt_attitudes(seq, R_bc, 1.0, seed, noise_tau_s=2.0) for seed in range(25)]
    ang_s = np.degrees([np.linalg.norm(rotvec(n[i] @ clean[i].T)) for n in slow for i in range(len(clean))])
    assert np.sqrt(np.mean(ang_s ** 2)) == pytest.approx(1.0, rel=0.2)

    def step_rms(runs):   # RMS frame-to-frame change of the error rotation, degrees
        return np.sqrt(np.mean([np.degrees(np.linalg.norm(rotvec((n[i] @ clean[i].T).T @ n[i + 1] @ clean[i + 1].T))) ** 2
                                for n in runs for i in range(len(clean) - 1)]))
    assert step_rms(noisy) > 1.2 and step_rms(slow) < 0.3     # white: sqrt(2) deg; tau 2 s at 30 Hz: ~0.13 deg


def test_folder_form_with_times_txt_accepts_100hz_gt(tmp_path):
    """--images DIR with times.txt beside it: 100 Hz ground truth vs 30 Hz images is associated, not refused."""
    d = DATA / "tum_fr3_teddy"
    assert main(["--images", str(d / "images"), "--calib", str(d / "camera.yaml"), "--gt", str(d / "groundtruth_tum.txt"),
                 "--gt-format", "tum", "--out", str(tmp_path / "o"), "--max-frames", "20"]) == 0
    cfg = json.loads((tmp_path / "o" / "config.json").read_text())
    assert cfg["dataset"]["gt_sync"] == "associate" and cfg["dataset"]["gt_samples"] == 401
