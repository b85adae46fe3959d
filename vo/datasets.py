"""Image sequences with ground truth from the common dataset layouts (read by :mod:`vo.evaluate`).

Layouts (``DIR`` is the folder given to ``vo.evaluate --dataset [KIND] DIR``):

* ``kitti`` — KITTI odometry sequence folder (``.../sequences/07``): ``image_0/*.png``, ``times.txt``,
  ``calib.txt`` (``P0``); ground truth ``poses/07.txt`` found as ``DIR/../../poses/<DIR name>.txt``,
  ``DIR/poses.txt`` or ``--gt``: camera-0-to-world ``[R|t]`` rows, one per image.
* ``tum`` — TUM RGB-D sequence folder: ``rgb.txt`` (``t path`` rows), ``groundtruth.txt`` (TUM, 100 Hz);
  camera from ``--calib``, ``DIR/camera.yaml``, or TUM's published intrinsics of freiburg1/2/3 when the
  folder name says which (``rgbd_dataset_freiburg3_teddy``).
* ``euroc`` — ASL/EuRoC folder (holding ``mav0/`` or being it): ``cam0/data.csv`` (``t_ns,file``),
  ``cam0/data/*.png``, ``cam0/sensor.yaml`` (pinhole intrinsics, radial-tangential distortion, ``T_BS``),
  ``state_groundtruth_estimate0/data.csv`` (body pose ``p_RS_R``, ``q_RS`` w x y z at 200 Hz). Camera
  poses are ``T_WC = T_WB · T_BS``. The images stay distorted: the camera carries the coefficients and
  :class:`vo.odometry.MonocularVO` undistorts every frame with ``cv2.remap`` before tracking.
* ``folder`` — ``DIR/images/`` (sorted names = time order), ``DIR/times.txt`` (one stamp a line, or TUM
  monoVO ``id t exposure`` rows; without it, image names that are stamps in s or ns), a TUM ground-truth file at any rate (``groundtruth_tum.txt``,
  ``groundtruth.txt`` or ``--gt``), a camera file (``camera.yaml`` .., or ``--calib``): the layout of
  ``shared/data``.

Ground truth is brought to the image stamps by TUM ``associate.py``'s rule (greedy one-to-one pairs by
smallest ``|dt|``, kept when ``|dt| < t_max_diff``, default 0.02 s) or, with ``interpolate``, by linear
position / slerp rotation between the two samples around the stamp when both are within ``t_max_diff``
(a sample within 1 µs of the stamp is taken as it is).
Every image stays in the sequence (the VO needs them all); frames without ground truth carry NaN and
are left out of the metrics. Errors: :class:`vo.io.VOInputError`, one line naming file and value.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from vo.calib import camera_from_mapping, read_camera
from vo.camera import PinholeCamera
from vo.geometry import quat_to_rot
from vo.io import VOInputError, list_images, read_gt_kitti, read_gt_tum, read_text

KINDS = ("kitti", "tum", "euroc", "folder")
EXACT_S = 1e-6     # stamps this close are the same instant (TUM files carry µs)
CAMERA_FILES = ("camera.yaml", "camera.yml", "camera.json", "calib.yaml", "calib.yml", "calib.json", "calib.txt")
# TUM RGB-D colour cameras as published by TUM (file_formats, "intrinsic camera calibration"); d0..d4 = OpenCV order
TUM_CAMERAS = {"freiburg1": (517.3, 516.5, 318.6, 255.3, (0.2624, -0.9531, -0.0054, 0.0026, 1.1633)),
               "freiburg2": (520.9, 521.0, 325.1, 249.7, (0.2312, -0.7849, -0.0033, -0.0001, 0.9172)),
               "freiburg3": (535.4, 539.2, 320.1, 247.6, ())}


@dataclass
class Sequence:
    """Images, their stamps, the camera and ground truth at the image stamps (NaN where none).

    Attributes:
        images: image paths in time order (N).
        t_s: image stamps, seconds (N,).
        camera: intrinsics (None when the layout has no calibration: pass ``--calib``).
        gt_position_m: camera centre in the ground-truth world frame (N, 3).
        gt_R_wc: camera-to-world rotation (N, 3, 3).
        info: where each part came from and the association statistics (saved in config.json).
    """

    name: str
    kind: str
    images: list
    t_s: np.ndarray
    camera: PinholeCamera | None
    gt_position_m: np.ndarray
    gt_R_wc: np.ndarray
    info: dict = field(default_factory=dict)

    @property
    def has_gt(self) -> np.ndarray:
        return np.isfinite(self.gt_position_m).all(1) & np.isfinite(self.gt_R_wc).all((1, 2))

    def head(self, n: int | None) -> "Sequence":
        """The first ``n`` frames (all when ``n`` is None or 0)."""
        if not n:
            return self
        return replace(self, images=self.images[:n], t_s=self.t_s[:n], gt_position_m=self.gt_position_m[:n],
                       gt_R_wc=self.gt_R_wc[:n])


def no_ground_truth(n: int):
    return np.full((n, 3), np.nan), np.full((n, 3, 3), np.nan)


# ---------------------------------------------------------------- time association
def associate(t_a: np.ndarray, t_b: np.ndarray, t_max_diff: float):
    """Index pairs ``(ia, ib)`` matching stamps as TUM's ``associate.py`` does.

    All pairs with ``|t_a - t_b| < t_max_diff`` are sorted by ``|dt|`` and taken greedily, each stamp
    at most once; the result is sorted by ``ia``. ``t_b`` must be sorted.
    """
    t_a, t_b = np.asarray(t_a, float), np.asarray(t_b, float)
    lo = np.searchsorted(t_b, t_a - t_max_diff, side="left")
    hi = np.searchsorted(t_b, t_a + t_max_diff, side="right")
    ia = np.repeat(np.arange(len(t_a)), hi - lo)
    ib = np.concatenate([np.arange(a, b) for a, b in zip(lo, hi)]) if len(t_a) else np.zeros(0, int)
    ib = ib.astype(int)
    d = np.abs(t_a[ia] - t_b[ib])
    keep = d < t_max_diff
    ia, ib, d = ia[keep], ib[keep], d[keep]
    order = np.lexsort((ib, ia, d))
    used_a, used_b, pairs = set(), set(), []
    for k in order:
        a, b = int(ia[k]), int(ib[k])
        if a not in used_a and b not in used_b:
            used_a.add(a)
            used_b.add(b)
            pairs.append((a, b))
    pairs.sort()
    out = np.array(pairs, int).reshape(-1, 2)
    return out[:, 0], out[:, 1]


def _slerp(R0: np.ndarray, R1: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation
    r0 = Rotation.from_matrix(R0)
    rel = (r0.inv() * Rotation.from_matrix(R1)).as_rotvec()
    return (r0 * Rotation.from_rotvec(alpha[:, None] * rel)).as_matrix()


def sync_ground_truth(t_img, t_gt, pos, R, t_max_diff: float = 0.02, interpolate: bool = False):
    """Ground truth at the image stamps: ``(position (N,3), R_wc (N,3,3), info)``, NaN where none."""
    if not t_max_diff > 0:
        raise VOInputError(f"--t-max-diff {t_max_diff}: expected > 0 seconds")
    t_img = np.asarray(t_img, float)
    n = len(t_img)
    p_out, R_out = no_ground_truth(n)
    if interpolate:
        k = np.clip(np.searchsorted(t_gt, t_img, side="right") - 1, 0, len(t_gt) - 1)
        k1 = np.minimum(k + 1, len(t_gt) - 1)
        near = np.where(np.abs(t_gt[k1] - t_img) < np.abs(t_gt[k] - t_img), k1, k)
        exact = np.abs(t_gt[near] - t_img) <= EXACT_S       # same stamp up to the µs of a TUM file
        ok = exact | ((t_gt[k] <= t_img) & (t_img - t_gt[k] < t_max_diff) & (t_gt[k1] - t_img < t_max_diff)
                      & (k1 > k))
        idx = np.flatnonzero(ok)
        k, k1 = np.where(exact, near, k)[idx], np.where(exact, near, k1)[idx]
        a = np.where(exact[idx], 0.0, (t_img[idx] - t_gt[k]) / np.maximum(t_gt[k1] - t_gt[k], 1e-12))
        p_out[idx] = (1 - a[:, None]) * pos[k] + a[:, None] * pos[k1]
        if len(idx):
            R_out[idx] = _slerp(R[k], R[k1], a)
        dt = np.minimum(np.abs(t_img[idx] - t_gt[k]), np.abs(t_gt[k1] - t_img[idx]))
        mode = "interpolate"
    else:
        idx, ib = associate(t_img, t_gt, t_max_diff)
        p_out[idx], R_out[idx] = pos[ib], R[ib]
        dt = np.abs(t_img[idx] - t_gt[ib])
        mode = "associate"
    info = dict(gt_sync=mode, t_max_diff_s=float(t_max_diff), frames_with_gt=int(len(idx)),
                frames_without_gt=int(n - len(idx)), max_abs_dt_s=float(dt.max()) if len(dt) else float("nan"),
                gt_samples=int(len(t_gt)),
                gt_rate_hz=float((len(t_gt) - 1) / (t_gt[-1] - t_gt[0])) if len(t_gt) > 1 and t_gt[-1] > t_gt[0]
                else float("nan"))
    if not len(idx):
        raise VOInputError(f"no image stamp ({t_img[0]:.6f} .. {t_img[-1]:.6f} s) has ground truth within "
                           f"--t-max-diff {t_max_diff} s (ground truth {t_gt[0]:.6f} .. {t_gt[-1]:.6f} s)")
    return p_out, R_out, info


# ---------------------------------------------------------------- small readers
def read_times(path) -> np.ndarray:
    """Image stamps (s): one number a line, or TUM monoVO rows ``id t exposure`` (the second column)."""
    rows = []
    for i, ln in enumerate(read_text(path).splitlines(), 1):
        s = ln.split("#", 1)[0].replace(",", " ").split()
        if not s:
            continue
        if len(s) not in (1, 3):
            raise VOInputError(f"times {path}: line {i} has {len(s)} columns, expected 1 (t) or 3 (id t exposure)")
        try:
            rows.append(float(s[0] if len(s) == 1 else s[1]))
        except ValueError:
            raise VOInputError(f"times {path}: line {i} is not numeric: {ln.strip()[:60]!r}") from None
    t = np.array(rows)
    if not len(t):
        raise VOInputError(f"times {path}: no stamps")
    _check_increasing(t, f"times {path}")
    return t


def stamps_from_names(images) -> np.ndarray | None:
    """Stamps from file names that are stamps (TUM ``1341841873.441849.png``: s, with a decimal point;
    EuRoC ``1403636592763555584.png``: ns, >= 16 digits), or None when any name is not one (``000000.png``)."""
    stems = [Path(p).stem for p in images]
    if not all((s.isdigit() and len(s) >= 16) or ("." in s) for s in stems):
        return None     # frame counters (000000.png) are not stamps
    try:
        t = np.array([int(s) * 1e-9 if s.isdigit() else float(s) for s in stems])
    except ValueError:
        return None
    if len(t) < 1 or np.any(np.diff(t) <= 0) or not np.all(np.isfinite(t)):
        return None
    return t


def _check_increasing(t, what):
    bad = np.flatnonzero(np.diff(t) <= 0)
    if len(bad):
        raise VOInputError(f"{what}: stamps not strictly increasing at row {bad[0] + 2} ({t[bad[0]]} then {t[bad[0] + 1]})")


def read_tum_poses(path):
    """TUM file -> ``(t_s, position (N,3), R_wc (N,3,3))``."""
    t, pos, q = read_gt_tum(path)
    return t, pos, np.array([quat_to_rot(x / np.linalg.norm(x)) for x in q])


def _csv_rows(path, min_cols: int, what: str):
    rows = []
    for i, ln in enumerate(read_text(path).splitlines(), 1):
        s = ln.strip()
        if not s or s.startswith("#"):
            continue
        parts = [x.strip() for x in s.split(",")]
        if len(parts) < min_cols:
            raise VOInputError(f"{what} {path}: line {i} has {len(parts)} columns, expected >= {min_cols}")
        rows.append(parts)
    if not rows:
        raise VOInputError(f"{what} {path}: no rows")
    return rows


def _first_existing(*paths):
    return next((Path(p) for p in paths if p is not None and Path(p).exists()), None)


def _camera_or_none(folder: Path, calib, first_image):
    """The camera of ``--calib`` or of a camera file in ``folder`` (image size from the first image if absent)."""
    f = Path(calib) if calib else _first_existing(*(folder / n for n in CAMERA_FILES))
    return (read_camera(f, *_image_size(first_image)), str(f)) if f else (None, None)


def _with_gt(name, kind, images, t, camera, gt_file, t_max_diff, interpolate, info):
    """Attach TUM-format ground truth (any rate) to images at stamps ``t``."""
    if gt_file is None:
        p, R = no_ground_truth(len(images))
        info.update(gt=None)
    else:
        tg, pg, Rg = read_tum_poses(gt_file)
        p, R, sync = sync_ground_truth(t, tg, pg, Rg, t_max_diff, interpolate)
        info.update(gt=str(gt_file), **sync)
    return Sequence(name, kind, images, t, camera, p, R, info)


# ---------------------------------------------------------------- layouts
def read_kitti(folder, calib=None, gt=None, **_) -> Sequence:
    """KITTI odometry sequence folder (see module docstring); ground truth one pose per image."""
    d = Path(folder)
    images = list_images(d / "image_0")
    t = read_times(d / "times.txt")
    if len(t) != len(images):
        raise VOInputError(f"KITTI {d}: times.txt has {len(t)} stamps but image_0/ has {len(images)} images")
    cam_file = Path(calib) if calib else d / "calib.txt"
    w, h = _image_size(images[0])
    camera = read_camera(cam_file, w, h)
    gt_file = _first_existing(gt, d / "poses.txt", d.parent.parent / "poses" / f"{d.name}.txt")
    info = dict(images=str(d / "image_0"), times=str(d / "times.txt"), calib=str(cam_file))
    if gt_file is None:
        p, R = no_ground_truth(len(images))
        info.update(gt=None)
    else:
        P = read_gt_kitti(gt_file)
        if len(P) != len(images):
            raise VOInputError(f"KITTI ground truth {gt_file} has {len(P)} poses but the image folder has "
                               f"{len(images)} images")
        p, R = P[:, :, 3].copy(), P[:, :, :3].copy()
        info.update(gt=str(gt_file), gt_sync="one pose per image", frames_with_gt=len(P))
    return Sequence(d.name, "kitti", images, t, camera, p, R, info)


def read_tum(folder, calib=None, gt=None, t_max_diff=0.02, interpolate=False) -> Sequence:
    """TUM RGB-D sequence folder (rgb.txt + groundtruth.txt), see module docstring."""
    d = Path(folder)
    rgb = d / "rgb.txt"
    t, images = [], []
    for i, ln in enumerate(read_text(rgb).splitlines(), 1):
        s = ln.split("#", 1)[0].split()
        if not s:
            continue
        if len(s) != 2:
            raise VOInputError(f"TUM {rgb}: line {i} has {len(s)} columns, expected 2 (timestamp filename)")
        try:
            t.append(float(s[0]))
        except ValueError:
            raise VOInputError(f"TUM {rgb}: line {i}: timestamp {s[0]!r} is not a number") from None
        images.append(d / s[1])
    if not images:
        raise VOInputError(f"TUM {rgb}: no images listed")
    missing = next((p for p in images if not p.is_file()), None)
    if missing is not None:
        raise VOInputError(f"TUM {rgb}: listed image not found: {missing}")
    t = np.array(t)
    _check_increasing(t, f"TUM {rgb}")
    camera, cam_src = _camera_or_none(d, calib, images[0])
    if camera is None:
        fr = next((k for k in TUM_CAMERAS if k in d.name.lower()), None)
        if fr is not None:
            fx, fy, cx, cy, dist = TUM_CAMERAS[fr]
            w, h = _image_size(images[0])
            camera, cam_src = PinholeCamera(fx, fy, cx, cy, w, h, dist), f"TUM published intrinsics ({fr})"
    gt_file = _first_existing(gt, d / "groundtruth.txt")
    return _with_gt(d.name, "tum", images, t, camera, gt_file, t_max_diff, interpolate,
                    dict(images=str(rgb), calib=cam_src))


def read_euroc(folder, calib=None, gt=None, t_max_diff=0.02, interpolate=False) -> Sequence:
    """EuRoC/ASL ``mav0`` folder: cam0 images, sensor.yaml (radtan, T_BS), body ground truth -> camera poses.

    ``--gt FILE`` replaces the body ground truth with a TUM file of *camera* poses (no T_BS applied).
    """
    d = Path(folder)
    root = d / "mav0" if (d / "mav0").is_dir() else d
    cam = root / "cam0"
    rows = _csv_rows(cam / "data.csv", 2, "EuRoC")
    try:
        t_ns = np.array([int(r[0]) for r in rows], dtype=np.int64)
    except ValueError:
        raise VOInputError(f"EuRoC {cam / 'data.csv'}: timestamp column is not integer nanoseconds") from None
    images = [cam / "data" / r[1] for r in rows]
    missing = next((p for p in images if not p.is_file()), None)
    if missing is not None:
        raise VOInputError(f"EuRoC {cam / 'data.csv'}: listed image not found: {missing}")
    t = t_ns.astype(float) * 1e-9
    _check_increasing(t, f"EuRoC {cam / 'data.csv'}")
    sensor = cam / "sensor.yaml"
    import yaml
    try:
        sd = yaml.safe_load(read_text(sensor))
    except yaml.YAMLError as e:
        raise VOInputError(f"EuRoC {sensor}: cannot parse: {str(e).splitlines()[0]}") from None
    if not isinstance(sd, dict):
        raise VOInputError(f"EuRoC {sensor}: expected a mapping")
    camera = read_camera(calib, *_image_size(images[0])) if calib else camera_from_mapping(sd, f"calibration {sensor}")
    T_BS = euroc_matrix(sd, "T_BS", sensor)
    info = dict(images=str(cam / "data.csv"), calib=str(calib or sensor), T_BS=T_BS.tolist())
    if gt is not None:
        return _with_gt(d.name, "euroc", images, t, camera, Path(gt), t_max_diff, interpolate, info)
    gt_csv = root / "state_groundtruth_estimate0" / "data.csv"
    if not gt_csv.is_file():
        p, R = no_ground_truth(len(images))
        info.update(gt=None)
        return Sequence(d.name, "euroc", images, t, camera, p, R, info)
    g = _csv_rows(gt_csv, 8, "EuRoC ground truth")
    try:
        tg = np.array([int(r[0]) for r in g], dtype=np.int64).astype(float) * 1e-9
        a = np.array([[float(x) for x in r[1:8]] for r in g])
    except ValueError:
        raise VOInputError(f"EuRoC ground truth {gt_csv}: non-numeric row") from None
    _check_increasing(tg, f"EuRoC ground truth {gt_csv}")
    R_wb = np.array([quat_to_rot(q / np.linalg.norm(q)) for q in a[:, 3:7]])   # q_RS: w, x, y, z
    R_wc = R_wb @ T_BS[:3, :3]
    p_wc = a[:, :3] + R_wb @ T_BS[:3, 3]
    p, R, sync = sync_ground_truth(t, tg, p_wc, R_wc, t_max_diff, interpolate)
    info.update(gt=str(gt_csv), gt_frame="body (T_WB) composed with cam0 T_BS", **sync)
    return Sequence(d.name, "euroc", images, t, camera, p, R, info)


def euroc_matrix(d: dict, key: str, path) -> np.ndarray:
    """A 4x4 ``{rows, cols, data}`` entry of an EuRoC sensor.yaml (e.g. ``T_BS``)."""
    m = d.get(key)
    if not isinstance(m, dict) or "data" not in m:
        raise VOInputError(f"EuRoC {path}: key {key!r} (rows, cols, data) is missing")
    try:
        T = np.asarray(m["data"], float).reshape(int(m.get("rows", 4)), int(m.get("cols", 4)))
    except (TypeError, ValueError):
        raise VOInputError(f"EuRoC {path}: key {key!r} is not a 4x4 matrix") from None
    if T.shape != (4, 4) or not np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-4):
        raise VOInputError(f"EuRoC {path}: key {key!r} is not a 4x4 rigid transform")
    return T


def read_folder(folder, calib=None, gt=None, t_max_diff=0.02, interpolate=False, images_dir=None) -> Sequence:
    """Plain folder: images/ + times.txt + TUM ground truth (any rate) + camera file (module docstring)."""
    d = Path(folder)
    img_dir = Path(images_dir) if images_dir else (d / "images" if (d / "images").is_dir() else d)
    images = list_images(img_dir)
    times = _first_existing(d / "times.txt", img_dir / "times.txt", img_dir.parent / "times.txt")
    t = read_times(times) if times is not None else stamps_from_names(images)
    if t is None:
        raise VOInputError(f"folder {d}: no times.txt (one image stamp a line) beside the images, and the image "
                           f"names ({images[0].name} ..) are not stamps")
    if times is not None and len(t) != len(images):
        raise VOInputError(f"folder {d}: {times} has {len(t)} stamps but {img_dir} has {len(images)} images")
    camera, cam_src = _camera_or_none(d, calib, images[0])
    gt_file = _first_existing(gt, d / "groundtruth_tum.txt", d / "groundtruth.txt")
    return _with_gt(d.name, "folder", images, t, camera, gt_file, t_max_diff, interpolate,
                    dict(images=str(img_dir), times=str(times) if times else "image file names", calib=cam_src))


READERS = dict(kitti=read_kitti, tum=read_tum, euroc=read_euroc, folder=read_folder)


def detect_kind(folder) -> str:
    """The layout of ``folder`` (see module docstring); VOInputError listing what was looked for."""
    d = Path(folder)
    if not d.is_dir():
        raise VOInputError(f"dataset folder not found: {d}")
    if (d / "mav0" / "cam0" / "data.csv").is_file() or (d / "cam0" / "data.csv").is_file():
        return "euroc"
    if (d / "image_0").is_dir() and (d / "times.txt").is_file():
        return "kitti"
    if (d / "rgb.txt").is_file():
        return "tum"
    if (d / "times.txt").is_file() or (d / "images").is_dir():
        return "folder"
    raise VOInputError(f"dataset {d}: layout not recognised (looked for mav0/cam0/data.csv, image_0/ + times.txt, "
                       f"rgb.txt, images/ + times.txt); name it: --dataset kitti|tum|euroc|folder DIR")


def load_dataset(folder, kind: str = "auto", calib=None, gt=None, t_max_diff: float = 0.02,
                 interpolate: bool = False) -> Sequence:
    """Read a dataset folder of layout ``kind`` ('auto' detects it); ``calib``/``gt`` override its files."""
    if kind == "auto":
        kind = detect_kind(folder)
    if kind not in READERS:
        raise VOInputError(f"dataset kind {kind!r}: expected one of {', '.join(KINDS)} or auto")
    if not Path(folder).is_dir():
        raise VOInputError(f"dataset folder not found: {folder}")
    seq = READERS[kind](folder, calib=calib, gt=gt, t_max_diff=t_max_diff, interpolate=interpolate)
    seq.info.update(kind=kind, dir=str(folder))
    return seq


def load_images_and_gt(images_dir, calib, gt, gt_format: str, rate_hz: float = 10.0, t_max_diff: float = 0.02,
                       interpolate: bool = False) -> Sequence:
    """The ``--images --calib --gt --gt-format`` form.

    Stamps come from ``times.txt`` beside (or in) the image folder when there is one, else from the
    file names when they are stamps (:func:`stamps_from_names`); then TUM ground truth at any rate is
    associated to them. Without either a TUM file must hold one pose per image (its stamps are used)
    and KITTI stamps are ``index / rate_hz``.
    """
    images = list_images(images_dir)
    img_dir = Path(images_dir)
    times = _first_existing(img_dir / "times.txt", img_dir.parent / "times.txt")
    if not rate_hz > 0:
        raise VOInputError(f"--rate-hz {rate_hz}: expected > 0")
    w, h = _image_size(images[0])
    camera = read_camera(calib, w, h)
    t = read_times(times) if times is not None else stamps_from_names(images)
    if times is not None and len(t) != len(images):
        raise VOInputError(f"{times} has {len(t)} stamps but the image folder {img_dir} has {len(images)} images")
    info = dict(images=str(img_dir), times=str(times) if times else ("image file names" if t is not None else None),
                calib=str(calib), gt=str(gt),
                gt_format=gt_format)
    if gt_format == "kitti":
        P = read_gt_kitti(gt)
        if len(P) != len(images):
            raise VOInputError(f"ground truth {gt} has {len(P)} poses but the image folder has {len(images)} images")
        t = t if t is not None else np.arange(len(P)) / rate_hz
        info.update(gt_sync="one pose per image", frames_with_gt=len(P))
        return Sequence(img_dir.name, "kitti", images, t, camera, P[:, :, 3].copy(), P[:, :, :3].copy(), info)
    if gt_format != "tum":
        raise VOInputError(f"--gt-format {gt_format!r}: expected 'kitti' or 'tum'")
    tg, pg, Rg = read_tum_poses(gt)
    if t is None:
        if len(tg) != len(images):
            raise VOInputError(f"ground truth {gt} has {len(tg)} poses but the image folder has {len(images)} images "
                               f"(put the image stamps in times.txt beside the folder to associate by time)")
        info.update(gt_sync="one pose per image (image stamps = ground-truth stamps)", frames_with_gt=len(tg))
        return Sequence(img_dir.name, "tum", images, tg, camera, pg, Rg, info)
    p, R, sync = sync_ground_truth(t, tg, pg, Rg, t_max_diff, interpolate)
    info.update(sync)
    return Sequence(img_dir.name, "tum", images, t, camera, p, R, info)


def _image_size(path) -> tuple[int, int]:
    import cv2
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise VOInputError(f"unreadable image: {path}")
    return img.shape[1], img.shape[0]
