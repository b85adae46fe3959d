"""One camera-calibration reader for ``vo.evaluate --calib`` and ``deploy/fly.py --calib``.

:func:`read_camera` returns a :class:`vo.camera.PinholeCamera` (pinhole + OpenCV radial-tangential
distortion; the VO undistorts the images itself) from any of these files, told apart by content:

* KITTI ``calib.txt`` (``P0: 12 numbers`` — the ``P0`` line, else the first line; ``K = P[:, :3]``);
* JSON/YAML with ``fx, fy, cx, cy`` (+ ``width, height``, distortion as ``dist`` [k1 k2 p1 p2 k3] or
  ``k1 .. k3``) — also the ``camera.yaml`` of ``shared/data``;
* JSON with the :class:`PinholeCamera` fields ``fx_px, fy_px, cx_px, cy_px, width_px, height_px[, dist,
  readout_s]`` (``readout_s``: rolling-shutter readout time, s; the VO compensates it with the gyro)
  (the ``fly.py`` format; unknown keys are refused there, a typo must not drop the distortion);
* OpenCV ``cv2.FileStorage`` YAML/XML (``camera_matrix``, ``distortion_coefficients``,
  ``image_width``, ``image_height``), e.g. from ``cv2.calibrateCamera`` samples;
* ROS ``camera_calibration_parsers`` YAML (``camera_matrix: {data}``, ``distortion_coefficients``,
  ``image_width``) and a ROS ``sensor_msgs/CameraInfo`` dump (``K``/``k``, ``D``/``d``, ``width``,
  ``height``, ``distortion_model``);
* Kalibr camchain YAML (``cam0: {intrinsics: [fu, fv, pu, pv], distortion_coeffs, resolution}``) and
  EuRoC ``sensor.yaml`` (the same keys at top level, ``distortion_coefficients``).

Distortion models: radtan / radial-tangential / plumb_bob / rational_polynomial (OpenCV order) and
none. Fisheye (equidistant) and other projection models are refused with a reason, since the VO's
undistortion is OpenCV's pinhole model. All-zero coefficients mean "no distortion" (the VO then skips
the per-frame remap). Every failure is one :class:`vo.io.VOInputError` line naming the file and key.
"""
from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

from vo.camera import PinholeCamera
from vo.io import VOInputError, read_text

RADTAN = {"radtan", "radial-tangential", "radial_tangential", "plumb_bob", "plumb-bob", "rational_polynomial",
          "opencv", "pinhole"}
NO_DISTORTION = {"none", "", "rectified"}
NATIVE_KEYS = ("fx_px", "fy_px", "cx_px", "cy_px", "width_px", "height_px")


def read_camera(path, width_px: int | None = None, height_px: int | None = None, camera: str = "cam0") -> PinholeCamera:
    """Camera intrinsics and distortion from a calibration file (formats: module docstring).

    Args:
        path: the calibration file.
        width_px, height_px: image size used when the file does not give one (e.g. KITTI ``calib.txt``);
            without either, such a file is refused.
        camera: which camera of a Kalibr camchain (``cam0``).
    Raises:
        VOInputError: one line naming the file and the missing or bad key.
    """
    path = Path(path)
    text = read_text(path)
    where = f"calibration {path}"
    head = text.lstrip()[:200]
    if path.suffix.lower() == ".xml" or head.startswith("%YAML") or "!!opencv-matrix" in text:
        d = _read_filestorage(path, where)
    elif path.suffix.lower() not in (".json", ".yaml", ".yml") and _is_projection_text(text):
        return _from_projection_text(text, where, width_px, height_px)
    else:
        d = _parse_mapping(path, text, where)
    return camera_from_mapping(d, where, width_px, height_px, camera)


def _is_projection_text(text: str) -> bool:
    """True when the first data line is numbers (optionally after a ``P0:``-style tag), as in KITTI."""
    line = next((ln for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")), "")
    tokens = line.split()
    if tokens and tokens[0].endswith(":"):
        tokens = tokens[1:]
    try:
        [float(t) for t in tokens]
    except ValueError:
        return False
    return len(tokens) >= 2


def _parse_mapping(path: Path, text: str, where: str) -> dict:
    try:
        if path.suffix.lower() == ".json" or text.lstrip().startswith("{"):
            d = json.loads(text)
        else:
            import yaml
            d = yaml.safe_load(text)
    except Exception as e:  # parse errors of either format
        raise VOInputError(f"{where}: cannot parse: {str(e).splitlines()[0]}") from None
    if not isinstance(d, dict):
        raise VOInputError(f"{where}: expected a mapping of calibration keys, got {type(d).__name__}")
    return d


def _read_filestorage(path: Path, where: str) -> dict:
    """The numeric nodes of an OpenCV FileStorage file as a plain dict (matrices as nested lists)."""
    import cv2
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except cv2.error as e:
        raise VOInputError(f"{where}: OpenCV FileStorage cannot parse it: {str(e).strip().splitlines()[-1]}") from None
    if not fs.isOpened():
        raise VOInputError(f"{where}: OpenCV FileStorage cannot open it")
    out = {}
    try:
        root = fs.root()
        for key in root.keys():
            node = root.getNode(key)
            if node.isMap() or node.isSeq():
                m = node.mat()
                if m is not None:
                    out[key] = m.tolist()
            elif node.isReal() or node.isInt():
                out[key] = node.real()
            elif node.isString():
                out[key] = node.string()
    finally:
        fs.release()
    return out


def _from_projection_text(text: str, where: str, width_px, height_px) -> PinholeCamera:
    lines = [ln for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        raise VOInputError(f"{where}: file is empty")
    line = next((ln for ln in lines if ln.split()[0] in ("P0:", "P_rect_00:")), lines[0])
    tokens = line.split()
    if tokens and tokens[0].endswith(":"):
        tokens = tokens[1:]
    try:
        vals = np.array([float(x) for x in tokens])
    except ValueError:
        raise VOInputError(f"{where}: line is not numeric: {line[:80]!r}") from None
    if vals.size != 12:
        raise VOInputError(f"{where}: first line has {vals.size} numbers, expected 12 (3x4 projection matrix)")
    K = vals.reshape(3, 4)[:, :3]
    if abs(K[2, 2]) < 1e-12:
        raise VOInputError(f"{where}: P[2,2] is zero, not a projection matrix")
    K = K / K[2, 2]
    w, h = _size(None, None, width_px, height_px, where, "width")
    return _camera(where, K[0, 0], K[1, 1], K[0, 2], K[1, 2], w, h, ())


# ---------------------------------------------------------------- mapping forms
def camera_from_mapping(d: dict, where: str, width_px=None, height_px=None, camera: str = "cam0") -> PinholeCamera:
    """A camera from a parsed calibration mapping (any of the module docstring's key sets)."""
    if any(k in d for k in NATIVE_KEYS):
        return _native(d, where)
    cams = sorted(k for k, v in d.items() if isinstance(v, dict) and re.fullmatch(r"cam\d+", str(k)))
    if "intrinsics" not in d and cams:
        if camera not in d:
            raise VOInputError(f"{where}: no camera {camera!r} in the camchain (has {', '.join(cams)})")
        return _kalibr(d[camera], f"{where} [{camera}]", width_px, height_px)
    if "intrinsics" in d:
        return _kalibr(d, where, width_px, height_px)
    if "camera_matrix" in d:
        return _opencv_or_ros(d, where, width_px, height_px)
    if "K" in d or "k" in d:
        return _camera_info(d, where, width_px, height_px)
    if "fx" in d or "fy" in d:
        return _plain(d, where, width_px, height_px)
    raise VOInputError(f"{where}: no intrinsics found: expected fx/fy/cx/cy, fx_px.., camera_matrix (OpenCV/ROS), "
                       f"K (ROS camera_info), intrinsics (Kalibr/EuRoC) or cam0 (Kalibr camchain); keys are "
                       f"{sorted(map(str, d))[:8]}")


def _native(d, where):
    missing = [k for k in NATIVE_KEYS if k not in d]
    if missing:
        raise VOInputError(f"{where}: key {missing[0]!r} is missing (need {', '.join(NATIVE_KEYS)})")
    extra = sorted(set(d) - set(NATIVE_KEYS) - {"dist", "readout_s"})
    if extra:
        raise VOInputError(f"{where}: key {extra[0]!r} is unknown (expected {', '.join(NATIVE_KEYS)}, dist, readout_s)")
    f = {k: _number(d, k, where) for k in NATIVE_KEYS}
    ro = _number(d, "readout_s", where) if "readout_s" in d else 0.0
    return _camera(where, f["fx_px"], f["fy_px"], f["cx_px"], f["cy_px"], f["width_px"], f["height_px"],
                   _numbers(d.get("dist", []), "dist", where), readout_s=ro)


def _plain(d, where, width_px, height_px):
    fx, fy, cx, cy = (_number(d, k, where) for k in ("fx", "fy", "cx", "cy"))
    if "dist" in d:
        dist = _numbers(d["dist"], "dist", where)
    else:
        dist = tuple(_number(d, k, where) if k in d else 0.0 for k in ("k1", "k2", "p1", "p2", "k3"))
    model = str(d.get("distortion_model", "radtan")).split()[0].lower() if d.get("distortion_model") else "radtan"
    _check_model(model, where, "distortion_model", dist)
    w, h = _size(d.get("width"), d.get("height"), width_px, height_px, where, "width")
    return _camera(where, fx, fy, cx, cy, w, h, dist)


def _opencv_or_ros(d, where, width_px, height_px):
    K = _matrix(d["camera_matrix"], 9, "camera_matrix", where)
    key = next((k for k in ("distortion_coefficients", "dist_coeffs", "distCoeffs") if k in d), None)
    dist = _matrix(d[key], None, key, where) if key else ()
    model = str(d.get("distortion_model", "plumb_bob")).lower()
    _check_model(model, where, "distortion_model", dist)
    w, h = _size(d.get("image_width"), d.get("image_height"), width_px, height_px, where, "image_width")
    return _camera(where, K[0], K[4], K[2], K[5], w, h, dist)


def _camera_info(d, where, width_px, height_px):
    K = _matrix(d["K"] if "K" in d else d["k"], 9, "K" if "K" in d else "k", where)
    dkey = "D" if "D" in d else "d"
    dist = _matrix(d.get(dkey, []), None, dkey, where)
    model = str(d.get("distortion_model", "plumb_bob")).lower()
    _check_model(model, where, "distortion_model", dist)
    w = d.get("width") or None   # CameraInfo: 0 = unset
    h = d.get("height") or None
    w, h = _size(w, h, width_px, height_px, where, "width")
    return _camera(where, K[0], K[4], K[2], K[5], w, h, dist)


def _kalibr(d, where, width_px, height_px):
    if not isinstance(d, dict):
        raise VOInputError(f"{where}: expected a mapping of camera keys")
    model = str(d.get("camera_model", "pinhole")).lower()
    if model != "pinhole":
        raise VOInputError(f"{where}: camera_model {model!r} is not supported (expected 'pinhole')")
    intr = _matrix(d["intrinsics"], 4, "intrinsics", where)
    key = next((k for k in ("distortion_coeffs", "distortion_coefficients") if k in d), None)
    dist = _matrix(d[key], None, key, where) if key else ()
    _check_model(str(d.get("distortion_model", "radtan")).lower(), where, "distortion_model", dist)
    res = d.get("resolution")
    if res is not None:
        res = _matrix(res, 2, "resolution", where)
    w, h = _size(res[0] if res is not None else None, res[1] if res is not None else None, width_px, height_px,
                 where, "resolution")
    return _camera(where, intr[0], intr[1], intr[2], intr[3], w, h, dist)


# ---------------------------------------------------------------- helpers
def _check_model(model: str, where: str, key: str, dist):
    if model in RADTAN:
        return
    if model in NO_DISTORTION:
        if any(dist):
            raise VOInputError(f"{where}: {key} is {model!r} but the coefficients are not zero")
        return
    raise VOInputError(f"{where}: {key} {model!r} is not supported (the VO undistorts with OpenCV's pinhole "
                       f"radial-tangential model: radtan, plumb_bob, rational_polynomial or none)")


def _number(d, key, where) -> float:
    if key not in d:
        raise VOInputError(f"{where}: key {key!r} is missing")
    try:
        v = float(d[key])
    except (TypeError, ValueError):
        raise VOInputError(f"{where}: key {key!r} = {d[key]!r} is not a number") from None
    return v


def _numbers(v, key, where) -> tuple:
    try:
        return tuple(float(x) for x in np.asarray(v, float).ravel())
    except (TypeError, ValueError):
        raise VOInputError(f"{where}: key {key!r} = {v!r} is not a list of numbers") from None


def _matrix(v, n, key, where) -> tuple:
    """Numbers of a list, a nested list or a ``{rows, cols, data}`` mapping; ``n`` = expected count."""
    if isinstance(v, dict):
        if "data" not in v:
            raise VOInputError(f"{where}: key {key + '.data'!r} is missing")
        v = v["data"]
    vals = _numbers(v, key, where)
    if n is not None and len(vals) != n:
        raise VOInputError(f"{where}: key {key!r} has {len(vals)} numbers, expected {n}")
    return vals


def _size(w, h, width_px, height_px, where, key):
    w = w if w is not None else width_px
    h = h if h is not None else height_px
    if w is None or h is None:
        raise VOInputError(f"{where}: key {key!r} (image size) is missing and no image size was given")
    try:
        wi, hi = int(w), int(h)
    except (TypeError, ValueError):
        raise VOInputError(f"{where}: image size {w!r}x{h!r} is not a pair of integers") from None
    if wi != float(w) or hi != float(h):
        raise VOInputError(f"{where}: image size {w!r}x{h!r} is not a pair of integers")
    return wi, hi


def _camera(where, fx, fy, cx, cy, w, h, dist, readout_s: float = 0.0) -> PinholeCamera:
    dist = tuple(float(x) for x in dist)
    if not any(dist):
        dist = ()
    elif len(dist) < 5:   # k1 k2 p1 p2 (Kalibr, EuRoC) -> OpenCV's k1 k2 p1 p2 k3: one form per camera
        dist = dist + (0.0,) * (5 - len(dist))
    try:
        return PinholeCamera(float(fx), float(fy), float(cx), float(cy), int(w), int(h), dist, float(readout_s))
    except (ValueError, TypeError) as e:
        raise VOInputError(f"{where}: {e}") from None
