"""Dataset readers (vo.datasets) on fixture folders in the native KITTI / TUM RGB-D / EuRoC layouts, built from
real frames and ground truth of ../shared/data, and on the shared folders themselves."""
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from vo.calib import read_camera
from vo.datasets import associate, detect_kind, load_dataset, load_images_and_gt, sync_ground_truth
from vo.evaluate import main
from vo.geometry import rodrigues, rot_to_quat
from vo.io import VOInputError
from test_vo_calib import EUROC_SENSOR

DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data"


def _tum_associate_reference(first, second, max_difference):
    """associate() of TUM's rgbd_benchmark_tools/associate.py (Sturm et al.), offset 0, on stamp lists."""
    first_keys, second_keys = list(first), list(second)
    potential = [(abs(a - b), a, b) for a in first_keys for b in second_keys if abs(a - b) < max_difference]
    potential.sort()
    matches = []
    for _, a, b in potential:
        if a in first_keys and b in second_keys:
            first_keys.remove(a)
            second_keys.remove(b)
            matches.append((a, b))
    matches.sort()
    return matches


def _shared(name):
    """(image paths, image stamps, gt stamps, gt rows [t x y z qx qy qz qw]) of a shared/data folder."""
    d = DATA / name
    imgs = sorted((d / "images").iterdir())
    t = np.loadtxt(d / "times.txt", ndmin=1)
    gt = np.loadtxt(d / "groundtruth_tum.txt", ndmin=2)
    return imgs, t, gt


def _quat_rot(q_xyzw):
    from vo.geometry import quat_to_rot
    return quat_to_rot(np.r_[q_xyzw[3], q_xyzw[:3]])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_associate_matches_tum_associate_py(seed):
    rng = np.random.default_rng(seed)
    t_img = np.cumsum(rng.uniform(0.025, 0.04, 60))                    # ~30 Hz camera, jittered
    t_gt = np.sort(np.r_[np.arange(0.0, 2.5, 0.01), rng.uniform(0, 2.5, 30)])   # 100 Hz + stray samples
    t_gt = t_gt[(t_gt < 0.7) | (t_gt > 0.9)]                           # a 0.2 s mocap dropout
    t_gt = np.unique(t_gt)
    ia, ib = associate(t_img, t_gt, 0.02)
    assert list(zip(t_img[ia], t_gt[ib])) == _tum_associate_reference(t_img, t_gt, 0.02)
    gap = (t_img > 0.72) & (t_img < 0.88)
    assert gap.any() and not np.isin(np.flatnonzero(gap), ia).any()         # frames in the dropout get no pose


def test_interpolation_exact_on_constant_motion():
    t_gt = np.arange(0.0, 1.0, 0.01)                                   # 100 Hz
    w = np.array([0.3, -0.2, 0.5])                                     # rad/s, constant
    pos = np.c_[t_gt, 2 * t_gt, -t_gt]
    R = np.array([rodrigues(w * t) for t in t_gt])
    t_img = np.arange(0.005, 0.99, 1 / 30)
    p_i, R_i, info = sync_ground_truth(t_img, t_gt, pos, R, 0.02, interpolate=True)
    assert info["frames_with_gt"] == len(t_img)
    np.testing.assert_allclose(p_i, np.c_[t_img, 2 * t_img, -t_img], atol=1e-12)
    np.testing.assert_allclose(R_i, [rodrigues(w * t) for t in t_img], atol=1e-12)
    p_a, _, info_a = sync_ground_truth(t_img, t_gt, pos, R, 0.02)      # association: the nearest sample
    assert 0 < np.abs(p_a - p_i).max() <= np.sqrt(6) * 0.005 + 1e-12 and info_a["max_abs_dt_s"] <= 0.005 + 1e-9


# ---------------------------------------------------------------- KITTI odometry layout
@pytest.fixture(scope="module")
def kitti_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("kitti") / "dataset"
    seq = root / "sequences" / "07"
    (seq / "image_0").mkdir(parents=True)
    imgs, t, gt = _shared("kitti_07")
    n = 10
    for i in range(n):
        cv2.imwrite(str(seq / "image_0" / f"{i:06d}.png"), cv2.imread(str(imgs[i]), cv2.IMREAD_GRAYSCALE))
    (seq / "times.txt").write_text("".join(f"{x:e}\n" for x in t[:n]))
    cam = read_camera(DATA / "kitti_07" / "camera.yaml")
    P0 = np.hstack([cam.K, np.zeros((3, 1))])
    P1 = P0.copy()
    P1[0, 3] = -3.798145e+02
    (seq / "calib.txt").write_text("".join(f"{k}: " + " ".join(f"{v:e}" for v in P.ravel()) + "\n"
                                           for k, P in (("P0", P0), ("P1", P1), ("P2", P1), ("P3", P1), ("Tr", P0))))
    (root / "poses").mkdir()
    rows = [np.hstack([_quat_rot(g[4:8]), g[1:4, None]]).ravel() for g in gt[:n]]
    (root / "poses" / "07.txt").write_text("".join(" ".join(repr(float(v)) for v in r) + "\n" for r in rows))
    return seq, t[:n], gt[:n]


def test_kitti_layout(kitti_dir):
    seq_dir, t, gt = kitti_dir
    assert detect_kind(seq_dir) == "kitti"
    seq = load_dataset(seq_dir)
    assert seq.kind == "kitti" and len(seq.images) == 10 and seq.has_gt.all()
    assert seq.camera == read_camera(DATA / "kitti_07" / "camera.yaml")
    np.testing.assert_allclose(seq.t_s, t, atol=1e-6)
    np.testing.assert_allclose(seq.gt_position_m, gt[:, 1:4], atol=1e-12)
    np.testing.assert_allclose(seq.gt_R_wc, [_quat_rot(g[4:8]) for g in gt], atol=1e-12)


def test_kitti_pose_count_mismatch(kitti_dir, tmp_path):
    seq_dir, _, _ = kitti_dir
    short = tmp_path / "07.txt"
    short.write_text("\n".join((seq_dir.parent.parent / "poses" / "07.txt").read_text().splitlines()[:7]) + "\n")
    with pytest.raises(VOInputError, match=f"KITTI ground truth {short} has 7 poses but the image folder has 10"):
        load_dataset(seq_dir, "kitti", gt=short)


# ---------------------------------------------------------------- TUM RGB-D layout
@pytest.fixture(scope="module")
def tum_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("tum") / "rgbd_dataset_freiburg3_teddy"
    (d / "rgb").mkdir(parents=True)
    imgs, t, gt = _shared("tum_fr3_teddy")
    n = 15
    lines = ["# color images", "# file: 'rgbd_dataset_freiburg3_teddy.bag'", "# timestamp filename"]
    for i in range(n):
        name = f"rgb/{t[i]:.6f}.png"
        cv2.imwrite(str(d / name), cv2.imread(str(imgs[i])))
        lines.append(f"{t[i]:.6f} {name}")
    (d / "rgb.txt").write_text("\n".join(lines) + "\n")
    keep = gt[:, 0] <= t[n - 1] + 0.05
    (d / "groundtruth.txt").write_text("# ground truth trajectory\n# file: 'rgbd_dataset_freiburg3_teddy.bag'\n"
                                       "# timestamp tx ty tz qx qy qz qw\n"
                                       + "".join(" ".join(f"{v:.4f}" for v in g)
                                                 + "\n" for g in gt[keep]))
    return d, t[:n], np.loadtxt(d / "groundtruth.txt", ndmin=2)


def test_tum_layout_associates_100hz_gt_to_30hz_images(tum_dir):
    d, t, gt = tum_dir
    assert detect_kind(d) == "tum"
    seq = load_dataset(d)
    ref = read_camera(DATA / "tum_fr3_teddy" / "camera.yaml")
    assert seq.camera == ref                                    # TUM's published freiburg3 intrinsics
    pairs = dict(_tum_associate_reference(list(t), list(gt[:, 0]), 0.02))
    assert seq.has_gt.all() and len(pairs) == len(t)
    expect = np.array([gt[gt[:, 0] == pairs[x]][0, 1:4] for x in t])
    np.testing.assert_array_equal(seq.gt_position_m, expect)
    assert seq.info["gt_rate_hz"] == pytest.approx(100, rel=0.01) and seq.info["max_abs_dt_s"] < 0.02
    tight = load_dataset(d, t_max_diff=0.003)                   # --t-max-diff: fewer frames have a pose
    nearest = np.array([np.abs(gt[:, 0] - x).min() for x in t])
    np.testing.assert_array_equal(tight.has_gt, nearest < 0.003)
    assert 0 < tight.has_gt.sum() < len(t)


def test_tum_gt_dropout_leaves_frames_without_pose(tum_dir, tmp_path):
    d, t, gt = tum_dir
    hole = np.abs(gt[:, 0] - t[7]) < 0.03
    f = tmp_path / "gt_hole.txt"
    np.savetxt(f, gt[~hole], fmt="%.4f")
    seq = load_dataset(d, "tum", gt=f)
    assert not seq.has_gt[7] and seq.has_gt.sum() == len(t) - 1 and np.isnan(seq.gt_position_m[7]).all()


# ---------------------------------------------------------------- EuRoC / ASL layout
@pytest.fixture(scope="module")
def euroc_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("euroc") / "MH_01_easy"
    cam = d / "mav0" / "cam0"
    (cam / "data").mkdir(parents=True)
    imgs, _, gt = _shared("euroc_mh01")
    n = 8
    ns = [int(p.stem) for p in imgs[:n]]
    for p, s in zip(imgs[:n], ns):
        cv2.imwrite(str(cam / "data" / f"{s}.png"), cv2.imread(str(p), cv2.IMREAD_GRAYSCALE))
    (cam / "data.csv").write_text("#timestamp [ns],filename\n" + "".join(f"{s},{s}.png\n" for s in ns))
    (cam / "sensor.yaml").write_text(EUROC_SENSOR)
    T_BS = np.array(json.loads(EUROC_SENSOR.split("data: ")[1].split("]")[0] + "]")).reshape(4, 4)
    # body ground truth at 200 Hz: T_WB = T_WC T_BS^-1 at the camera stamps, slerp-interpolated in between
    from vo.datasets import _slerp
    rows = []
    for i in range(n):
        R_wc, p_wc = _quat_rot(gt[i, 4:8]), gt[i, 1:4]
        R_wc1, p_wc1 = _quat_rot(gt[i + 1, 4:8]), gt[i + 1, 1:4]
        for k in range(10):
            a = k / 10
            Rc = _slerp(R_wc[None], R_wc1[None], np.array([a]))[0]
            pc = (1 - a) * p_wc + a * p_wc1
            R_wb = Rc @ T_BS[:3, :3].T
            p_wb = pc - R_wb @ T_BS[:3, 3]
            q = rot_to_quat(R_wb)
            v = np.zeros(3)
            rows.append([ns[i] + k * 5_000_000, *p_wb, *q, *v, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    gdir = d / "mav0" / "state_groundtruth_estimate0"
    gdir.mkdir()
    head = ("#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], q_RS_y [], q_RS_z [], "
            "v_RS_R_x [m s^-1], v_RS_R_y [m s^-1], v_RS_R_z [m s^-1], b_w_RS_S_x [rad s^-1], b_w_RS_S_y [rad s^-1], "
            "b_w_RS_S_z [rad s^-1], b_a_RS_S_x [m s^-2], b_a_RS_S_y [m s^-2], b_a_RS_S_z [m s^-2]\n")
    (gdir / "data.csv").write_text(head + "".join(f"{r[0]}," + ",".join(repr(float(x)) for x in r[1:]) + "\n"
                                                  for r in rows))
    return d, gt[:n]


def test_euroc_layout_applies_T_BS_and_keeps_distortion(euroc_dir):
    d, gt = euroc_dir
    assert detect_kind(d) == "euroc" and detect_kind(d / "mav0") == "euroc"
    seq = load_dataset(d)
    assert seq.camera.dist == (-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05, 0.0)   # radtan, for the VO's remap
    assert seq.info["frames_with_gt"] == 8 and seq.info["max_abs_dt_s"] < 1e-6
    np.testing.assert_allclose(seq.t_s, gt[:, 0], atol=1e-6)
    # body poses composed with T_BS give back the camera poses (T_BS moves the camera by ~7 cm and ~90 deg)
    np.testing.assert_allclose(seq.gt_position_m, gt[:, 1:4], atol=1e-9)
    np.testing.assert_allclose(seq.gt_R_wc, [_quat_rot(g[4:8]) for g in gt], atol=1e-9)


def test_euroc_cli_auto_detect_writes_gt_and_passes_distortion(euroc_dir, tmp_path):
    d, gt = euroc_dir
    assert main(["--dataset", str(d), "--out", str(tmp_path / "o")]) == 0
    cfg = json.loads((tmp_path / "o" / "config.json").read_text())
    assert cfg["dataset"]["kind"] == "euroc" and len(cfg["camera"]["dist"]) == 5
    written = np.loadtxt(tmp_path / "o" / "groundtruth_tum.txt")
    np.testing.assert_allclose(written[:, :4], gt[:, :4], atol=2e-6)


# ---------------------------------------------------------------- plain folder (shared/data layout)
def test_shared_folder_100hz_gt_vs_30hz_images():
    d = DATA / "tum_fr3_teddy"
    seq = load_dataset(d)
    assert seq.kind == "folder" and len(seq.images) == 120 and seq.info["gt_samples"] == 401
    assert seq.has_gt.all() and seq.info["max_abs_dt_s"] < 0.006
    legacy = load_images_and_gt(d / "images", d / "camera.yaml", d / "groundtruth_tum.txt", "tum")  # times.txt beside
    np.testing.assert_array_equal(legacy.gt_position_m, seq.gt_position_m)
    np.testing.assert_array_equal(legacy.t_s, seq.t_s)


def test_folder_errors_name_the_file(tmp_path):
    d = tmp_path / "f"
    (d / "images").mkdir(parents=True)
    imgs, t, gt = _shared("kitti_07")
    for p in imgs[:3]:
        (d / "images" / p.name).write_bytes(p.read_bytes())
    (d / "times.txt").write_text("0.0\n0.1\n")
    with pytest.raises(VOInputError, match=f"{d / 'times.txt'} has 2 stamps but .* has 3 images"):
        load_dataset(d)
    (d / "times.txt").write_text("100.0\n100.1\n100.2\n")
    np.savetxt(d / "groundtruth_tum.txt", gt[:5])
    with pytest.raises(VOInputError, match="no image stamp .* has ground truth within --t-max-diff 0.02 s"):
        load_dataset(d)
    with pytest.raises(VOInputError, match="layout not recognised"):
        detect_kind(d / "images")
    with pytest.raises(VOInputError, match="dataset kind 'kiti'"):
        load_dataset(d, "kiti")


@pytest.mark.parametrize("name", ["tum_fr3_teddy", "euroc_mh01"])
def test_stamps_from_image_names_without_times_txt(name, tmp_path):
    """TUM names images by seconds, EuRoC by nanoseconds: a bare image folder + TUM file needs no times.txt."""
    imgs, t, _ = _shared(name)
    d = tmp_path / "imgs"
    d.mkdir()
    for p in imgs[:12]:
        (d / p.name).write_bytes(p.read_bytes())
    src = DATA / name
    seq = load_images_and_gt(d, src / "camera.yaml", src / "groundtruth_tum.txt", "tum", t_max_diff=0.02)
    np.testing.assert_allclose(seq.t_s, t[:12], atol=1e-6)
    assert seq.info["times"] == "image file names" and seq.has_gt.all()
    interp = load_dataset(d, "folder", calib=src / "camera.yaml", gt=src / "groundtruth_tum.txt", interpolate=True)
    assert interp.info["gt_sync"] == "interpolate" and interp.has_gt.all()
    # interpolated and associated poses agree to the motion over the association gap (< 5 ms at < 1 m/s)
    assert np.abs(interp.gt_position_m - seq.gt_position_m).max() < 0.005


def test_frame_counter_names_are_not_stamps(tmp_path):
    from vo.datasets import stamps_from_names
    assert stamps_from_names([tmp_path / f"{i:06d}.png" for i in range(3)]) is None
    assert stamps_from_names([tmp_path / "1.5.png", tmp_path / "1.2.png"]) is None    # not increasing


def test_euroc_radtan_distortion_reaches_the_vo(tmp_path):
    """EuRoC cam0 is strongly barrel-distorted (k1 = -0.28): the coefficients read from camera.yaml must reach
    the VO (which undistorts every frame). Measured on 60 frames with the ground-truth attitude: ATE 0.005 m
    with them, 0.11 m when the same file has them removed."""
    src = DATA / "euroc_mh01" / "camera.yaml"
    plain = tmp_path / "no_distortion.yaml"
    plain.write_text("".join(ln + "\n" for ln in src.read_text().splitlines()
                             if ln.split(":")[0] not in ("dist", "k1", "k2", "p1", "p2", "k3", "distortion_model")))
    assert read_camera(plain).dist == () and len(read_camera(src).dist) == 5
    ate = {}
    for name, calib in (("radtan", src), ("none", plain)):
        out = tmp_path / name
        assert main(["--dataset", str(DATA / "euroc_mh01"), "--calib", str(calib), "--out", str(out),
                     "--max-frames", "60", "--attitude-from-gt"]) == 0
        ate[name] = json.loads((out / "metrics.json").read_text())["ate_rmse_m"]
    assert ate["radtan"] < 0.3 * ate["none"], ate
