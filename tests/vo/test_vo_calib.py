"""One calibration reader (vo.calib) for vo.evaluate --calib and deploy/fly.py --calib: every supported file
format, written as its own tool writes it, gives the same camera; bad files give one line naming file and key."""
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from deploy.camera import load_calibration
from vo.calib import read_camera
from vo.io import VOInputError

DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data"
# EuRoC MH_01 cam0 (cam0/sensor.yaml of the dataset): pinhole + radial-tangential k1 k2 p1 p2
FX, FY, CX, CY, W, H = 458.654, 457.296, 367.215, 248.375, 752, 480
D4 = [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05]
K9 = [FX, 0.0, CX, 0.0, FY, CY, 0.0, 0.0, 1.0]

EUROC_SENSOR = f"""# General sensor definitions.
sensor_type: camera
comment: VI-Sensor cam0 (MT9M034)

# Sensor extrinsics wrt. the body-frame.
T_BS:
  cols: 4
  rows: 4
  data: [0.0148655429818, -0.999880929698, 0.00414029679422, -0.0216401454975,
         0.999557249008, 0.0149672133247, 0.025715529948, -0.064676986768,
        -0.0257744366974, 0.00375618835797, 0.999660727178, 0.00981073058949,
         0.0, 0.0, 0.0, 1.0]

# Camera specific definitions.
rate_hz: 20
resolution: [{W}, {H}]
camera_model: pinhole
intrinsics: [{FX}, {FY}, {CX}, {CY}] #fu, fv, cu, cv
distortion_model: radial-tangential
distortion_coefficients: {D4}
"""

KALIBR_CAMCHAIN = f"""cam0:
  T_cam_imu:
  - [0.0148655429818, 0.999557249008, -0.0257744366974, 0.0652229095355]
  - [-0.999880929698, 0.0149672133247, 0.00375618835797, -0.0207064238098]
  - [0.00414029679422, 0.025715529948, 0.999660727178, -0.00805460927776]
  - [0.0, 0.0, 0.0, 1.0]
  camera_model: pinhole
  distortion_coeffs: {D4}
  distortion_model: radtan
  intrinsics: [{FX}, {FY}, {CX}, {CY}]
  resolution: [{W}, {H}]
  rostopic: /cam0/image_raw
cam1:
  T_cn_cnm1:
  - [0.999997256477797, 0.002317135723275, 0.000343393120620, 0.110074137800478]
  - [-0.002312067192432, 0.999898048507103, -0.014090668452683, -0.000156612054392]
  - [-0.000376008102320, 0.014089835846691, 0.999900662638081, 0.000889382785432]
  - [0.0, 0.0, 0.0, 1.0]
  camera_model: pinhole
  distortion_coeffs: [-0.28368365, 0.07451284, -0.00010473, -3.55590700e-05]
  distortion_model: radtan
  intrinsics: [457.587, 456.134, 379.999, 255.238]
  resolution: [{W}, {H}]
  rostopic: /cam1/image_raw
"""

ROS_CALIBRATION = f"""image_width: {W}
image_height: {H}
camera_name: cam0
camera_matrix:
  rows: 3
  cols: 3
  data: {K9}
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: {D4 + [0.0]}
rectification_matrix:
  rows: 3
  cols: 3
  data: [1, 0, 0, 0, 1, 0, 0, 0, 1]
projection_matrix:
  rows: 3
  cols: 4
  data: [{FX}, 0, {CX}, 0, 0, {FY}, {CY}, 0, 0, 0, 1, 0]
"""

ROS_CAMERA_INFO = f"""header:
  seq: 12
  stamp:
    secs: 1403636579
    nsecs: 763555584
  frame_id: "cam0"
height: {H}
width: {W}
distortion_model: "plumb_bob"
D: {D4 + [0.0]}
K: {K9}
R: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
P: [{FX}, 0.0, {CX}, 0.0, 0.0, {FY}, {CY}, 0.0, 0.0, 0.0, 1.0, 0.0]
binning_x: 0
binning_y: 0
roi:
  x_offset: 0
  y_offset: 0
  height: 0
  width: 0
  do_rectify: False
"""


def _opencv(path):
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", W)
    fs.write("image_height", H)
    fs.write("camera_matrix", np.array(K9).reshape(3, 3))
    fs.write("distortion_coefficients", np.array(D4 + [0.0]).reshape(5, 1))
    fs.write("avg_reprojection_error", 0.21)
    fs.release()


WRITERS = {
    "shared_camera.yaml": lambda p: p.write_text((DATA / "euroc_mh01" / "camera.yaml").read_text()),
    "native.json": lambda p: p.write_text(json.dumps(dict(fx_px=FX, fy_px=FY, cx_px=CX, cy_px=CY, width_px=W,
                                                          height_px=H, dist=D4 + [0.0]))),
    "plain.json": lambda p: p.write_text(json.dumps(dict(fx=FX, fy=FY, cx=CX, cy=CY, width=W, height=H,
                                                         k1=D4[0], k2=D4[1], p1=D4[2], p2=D4[3]))),
    "opencv.yaml": _opencv,
    "opencv.xml": _opencv,
    "ros_calibration.yaml": lambda p: p.write_text(ROS_CALIBRATION),
    "ros_camera_info.yaml": lambda p: p.write_text(ROS_CAMERA_INFO),
    "ros2_camera_info.yaml": lambda p: p.write_text(ROS_CAMERA_INFO.replace("\nD:", "\nd:").replace("\nK:", "\nk:")
                                                    .replace("\nR:", "\nr:").replace("\nP:", "\np:")),
    "kalibr-camchain.yaml": lambda p: p.write_text(KALIBR_CAMCHAIN),
    "sensor.yaml": lambda p: p.write_text(EUROC_SENSOR),
}


@pytest.mark.parametrize("name", sorted(WRITERS))
def test_every_format_gives_the_same_camera(name, tmp_path):
    path = tmp_path / name
    WRITERS[name](path)
    cam = read_camera(path)
    assert (cam.fx_px, cam.fy_px, cam.cx_px, cam.cy_px, cam.width_px, cam.height_px) == (FX, FY, CX, CY, W, H)
    assert cam.dist == tuple(D4) + (0.0,)     # one canonical OpenCV 5-vector, whatever the file wrote
    assert load_calibration(path) == cam      # fly.py --calib reads the same files the same way


def test_kitti_calib_txt_and_camchain_camera_choice(tmp_path):
    kitti = tmp_path / "calib.txt"
    P0 = "7.070912e+02 0.000000e+00 6.018873e+02 0.000000e+00 0.000000e+00 7.070912e+02 1.831104e+02 " \
         "0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00 0.000000e+00"
    P1 = P0.replace("6.018873e+02 0.000000e+00", "6.018873e+02 -3.798145e+02", 1)
    kitti.write_text(f"P0: {P0}\nP1: {P1}\nP2: {P1}\nP3: {P1}\nTr: {P0}\n")
    cam = read_camera(kitti, 1226, 370)
    ref = read_camera(DATA / "kitti_07" / "camera.yaml")
    assert cam == ref and cam.dist == ()      # all-zero distortion in camera.yaml = none
    with pytest.raises(VOInputError, match=r"calib.txt: key 'width' \(image size\) is missing"):
        load_calibration(kitti)               # fly.py has no image to take the size from
    chain = tmp_path / "camchain.yaml"
    chain.write_text(KALIBR_CAMCHAIN)
    assert read_camera(chain, camera="cam1").fx_px == 457.587
    with pytest.raises(VOInputError, match="no camera 'cam2' in the camchain"):
        read_camera(chain, camera="cam2")


def _fs_only_width(p):
    fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", W)
    fs.release()


BAD = [
    ("missing_fy.yaml", "fx: 500\ncx: 320\ncy: 240\nwidth: 640\nheight: 480\n", "key 'fy' is missing"),
    ("fx_text.yaml", "fx: abc\nfy: 500\ncx: 320\ncy: 240\nwidth: 640\nheight: 480\n", "key 'fx' = 'abc' is not a number"),
    ("short_K.yaml", ROS_CAMERA_INFO.replace(f"K: {K9}", f"K: {K9[:8]}"), "key 'K' has 8 numbers, expected 9"),
    ("no_data.yaml", ROS_CALIBRATION.replace(f"  data: {K9}\n", ""), "key 'camera_matrix.data' is missing"),
    ("fisheye.yaml", KALIBR_CAMCHAIN.replace("radtan", "equidistant", 1), "distortion_model 'equidistant' is not supported"),
    ("omni.yaml", EUROC_SENSOR.replace("camera_model: pinhole", "camera_model: omni"), "camera_model 'omni' is not supported"),
    ("typo.json", json.dumps(dict(fx_px=FX, fy_px=FY, cx_px=CX, cy_px=CY, width_px=W, height_px=H, dist_coeffs=D4)),
     "key 'dist_coeffs' is unknown"),
    ("native_missing.json", json.dumps(dict(fx_px=FX, fy_px=FY, cx_px=CX, width_px=W, height_px=H)), "key 'cy_px' is missing"),
    ("broken.yaml", "fx: [1, 2\n", "cannot parse"),
    ("nothing.yaml", "foo: 1\nbar: 2\n", "no intrinsics found"),
    ("only_width.xml", _fs_only_width, "no intrinsics found"),
    ("negative.yaml", "fx: -5\nfy: 500\ncx: 320\ncy: 240\nwidth: 640\nheight: 480\n", "fx_px=-5.0"),
    ("kitti_short.txt", "P0: 1 0 0 0 1 0 0 0 1 0 0\n", "11 numbers, expected 12"),
]


@pytest.mark.parametrize("name,content,expect", BAD, ids=[b[0] for b in BAD])
def test_bad_file_one_line_naming_file_and_key(name, content, expect, tmp_path):
    path = tmp_path / name
    content(path) if callable(content) else path.write_text(content)
    with pytest.raises(VOInputError) as e:
        read_camera(path, 640, 480)
    msg = str(e.value)
    assert "\n" not in msg and str(path) in msg and expect in msg, msg


def test_missing_file(tmp_path):
    with pytest.raises(VOInputError, match=f"file not found: {tmp_path / 'none.yaml'}"):
        load_calibration(tmp_path / "none.yaml")


def test_evaluate_cli_reports_the_bad_key(tmp_path, capsys):
    from vo.evaluate import main
    bad = tmp_path / "cam.yaml"
    bad.write_text(ROS_CALIBRATION.replace(f"data: {K9}", f"data: {K9[:8]}"))
    d = DATA / "euroc_mh01"
    assert main(["--dataset", str(d), "--calib", str(bad), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"error: calibration {bad}: key 'camera_matrix' has 8 numbers, expected 9"]
    assert not (tmp_path / "o").exists()


def test_native_json_reads_the_rolling_shutter_readout(tmp_path):
    p = tmp_path / "cam.json"
    base = dict(fx_px=200.0, fy_px=200.0, cx_px=159.5, cy_px=119.5, width_px=320, height_px=240)
    p.write_text(json.dumps(dict(base, readout_s=0.018)))
    assert read_camera(p).readout_s == pytest.approx(0.018)
    p.write_text(json.dumps(base))
    assert read_camera(p).readout_s == 0.0
    p.write_text(json.dumps(dict(base, readout_s=-1)))
    with pytest.raises(VOInputError, match="readout_s"):
        read_camera(p)
